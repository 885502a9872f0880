"""Errors raised for bad user input.

Every problem with a file the user gave us is reported as one :class:`InputError` that names
the file and says what is wrong, so the CLI can print a single line and exit non-zero.
"""
from __future__ import annotations

import contextlib
import json
import os
import stat
import warnings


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


class InputWarning(UserWarning):
    """Something in a user-supplied file is accepted but not (fully) used, e.g. a camera key
    that md_classic does not model. Shown as one line ``md-classic: warning: <path>: <problem>``."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


def warn_input(path, problem: str) -> None:
    """Emit an :class:`InputWarning` (one line on the terminal, see :func:`_format_warning`)."""
    warnings.warn(InputWarning(path, problem), stacklevel=2)


_default_formatwarning = warnings.formatwarning


def _format_warning(message, category, filename, lineno, line=None):
    # InputWarnings describe the user's file, not our source: no source location or line
    if isinstance(category, type) and issubclass(category, InputWarning):
        return f"md-classic: warning: {message}\n"
    return _default_formatwarning(message, category, filename, lineno, line)


warnings.formatwarning = _format_warning


def _data_errors() -> tuple:
    """What a reader may raise on bad binary data besides ValueError (evaluated only when an
    exception reaches :func:`reading`, so that importing this module stays light)."""
    import pickle
    import struct
    import zipfile

    return (zipfile.BadZipFile, zipfile.LargeZipFile, pickle.UnpicklingError, struct.error, EOFError,
            OverflowError)


@contextlib.contextmanager
def reading(path: str | os.PathLike | None, what: str = "file", malformed: tuple = ()):
    """Context manager: any way reading the user's file ``path`` can fail becomes one
    :class:`InputError` naming it (InputErrors raised inside pass through unchanged).

    Converted: OSError (missing, a directory, unreadable), RecursionError (absurdly nested
    JSON), MemoryError, UnicodeDecodeError, JSON errors, LinAlgError, other ValueErrors and the
    binary readers' failures (zipfile.BadZipFile/LargeZipFile, pickle.UnpicklingError,
    struct.error, EOFError, OverflowError). ``malformed``: further exception types that mean
    "the content has the wrong structure" for this reader (e.g. KeyError, TypeError for a JSON
    schema walked by hand); they take precedence over the binary failures. ``what`` names the
    kind of file in messages ("camera file", "glTF file", ".npy file").
    """
    try:
        yield
    except InputError:
        raise
    except RecursionError:
        raise InputError(path, f"{what} is nested too deeply to read (corrupt or hostile)") from None
    except MemoryError:
        raise InputError(path, f"{what} is too large to read into memory (corrupt?)") from None
    except IsADirectoryError:
        raise InputError(path, f"is a directory, expected a {what}") from None
    except FileNotFoundError:
        raise InputError(path, f"{what} not found") from None
    except OSError as e:
        raise InputError(path, f"cannot read {what}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise InputError(path, f"{what} is not {e.encoding.upper()} text (bad byte at offset {e.start})") from None
    except json.JSONDecodeError as e:
        raise InputError(path, f"{what} is not valid JSON ({e})") from None
    except malformed as e:
        raise InputError(path, f"malformed {what} ({type(e).__name__}: {e})") from None
    except (ValueError,) + _data_errors() as e:
        # numpy.linalg.LinAlgError is a ValueError; numpy is not imported here so that the CLI's
        # start-up (which imports this module first) stays light and interruptible
        if type(e).__name__ == "LinAlgError":
            raise InputError(path, f"{what} holds a singular or invalid matrix ({e})") from None
        detail = str(e).splitlines()[0][:200] if str(e) else ""
        raise InputError(path, f"corrupt or unreadable {what} ({type(e).__name__}"
                               f"{': ' + detail if detail else ''})") from None


def require_regular_file(path: str | os.PathLike) -> int:
    """Refuse anything but a regular file (a device such as /dev/zero, a pipe) -> its size.

    Readers that read a whole file would otherwise read a device without end.
    """
    try:
        st = os.stat(path)
    except OSError as e:
        raise InputError(path, f"cannot read file: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(path, "is not a regular file (a device, pipe or socket?)")
    return st.st_size


def json_depth_exceeds(obj, limit: int) -> bool:
    """True if the parsed JSON value ``obj`` nests lists/objects more than ``limit`` deep.

    Iterative, so a deep document cannot exhaust the stack here; anything that later walks
    the document recursively (copy.deepcopy, json.dumps) stays far below Python's limit.
    """
    stack = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if d > limit:
            return True
        children = o.values() if isinstance(o, dict) else o
        stack.extend((c, d + 1) for c in children if isinstance(c, (dict, list)))
    return False


def parse_json(path, data: bytes, what: str, max_depth: int):
    """UTF-8 JSON bytes -> value; InputError naming ``path`` for bad text, bad JSON or nesting
    deeper than ``max_depth`` (including the 100 000-deep documents that exhaust the parser)."""
    with reading(path, what):
        obj = json.loads(data.decode("utf-8"))
    if json_depth_exceeds(obj, max_depth):
        raise InputError(path, f"{what} nests JSON more than {max_depth} levels deep")
    return obj
