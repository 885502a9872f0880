"""Errors raised for bad user input.

Every problem with a file the user gave us is reported as one :class:`InputError` that names
the file and says what is wrong, so the CLI can print a single line and exit non-zero.
"""
from __future__ import annotations

import os


class InputError(ValueError):
    """A user-supplied file or argument is unusable.

    ``path`` is the offending file (or ``None`` for a plain argument), ``problem`` a short
    human-readable reason.
    """

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


def require_file(path, what: str, extensions) -> tuple[str, str]:
    """Check that ``path`` is an existing file with a supported extension -> (path, ext).

    what: the kind of file for messages ("features", "mesh"); extensions: lower-case suffixes.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if not os.path.exists(path):
        raise InputError(path, "file not found")
    if os.path.isdir(path):
        raise InputError(path, f"is a directory, expected a {what} file")
    if ext not in extensions:
        raise InputError(path, f"unsupported {what} file extension {ext or '(none)'!r} "
                               f"(supported: {', '.join(extensions)})")
    return path, ext
