"""Write outputs so that a crash or Ctrl-C never leaves a half-written result in place.

Everything is first written under a temporary name in the destination's own directory (so
the final rename stays on one filesystem and is atomic), then renamed over the target.
Temporary file names start with a dot and contain ``.tmp-``, so a leftover is easy to spot;
output folders are handled by :mod:`md_classic.io.output_dir`.
"""
from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import Callable

import numpy as np

from md_classic.io.output_dir import _fsync_dir  # makes a rename durable


def _sibling_name(target: Path, tag: str) -> Path:
    return target.parent / f".{target.name}.{tag}-{secrets.token_hex(4)}"


def make_unique(target: Path, tag: str, make: Callable[[Path], object]):
    """Create a fresh sibling of ``target`` with ``make``; retry on the rare name clash.

    Created with the ordinary os calls (not tempfile's 0600/0700 ones) so the result gets the
    same permissions under the user's umask as a directly written output would.
    """
    for _ in range(100):
        candidate = _sibling_name(target, tag)
        try:
            return candidate, make(candidate)
        except FileExistsError:
            continue
    raise FileExistsError(f"could not create a temporary name next to {target}")


def atomic_output_dir(final_dir: str | os.PathLike, *, force: bool = False, inputs=()):
    """Yield a temporary sibling directory that replaces ``final_dir`` in one step on success.

    ``final_dir`` may be replaced only if md_classic wrote it or it is empty (``force``: any
    folder but a protected one; ``inputs``: paths whose folders are never replaced); see
    :mod:`md_classic.io.output_dir` for the rules, the atomic exchange and the locking. On any
    exception (KeyboardInterrupt included) the temporary directory is removed and
    ``final_dir`` is left untouched.
    """
    from .output_dir import output_dir

    return output_dir(final_dir, force=force, inputs=inputs)


def _open_exclusive(path: Path) -> int:
    return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)


def _atomic_write(path: str | os.PathLike, write: Callable[[object], None]) -> Path:
    """Create a temp file next to ``path``, ``write(fileobj)`` into it, fsync, rename over."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp, fd = make_unique(target, "tmp", _open_exclusive)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(target.parent)
    return target


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    return _atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (no newline translation); returns the path."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_save_npz(path: str | os.PathLike, **arrays: np.ndarray) -> Path:
    """``np.savez(path, **arrays)`` atomically; returns the path.

    The file is written exactly at ``path``: unlike ``np.savez`` given a name, no ``.npz`` is
    appended (numpy writes to our open temp file, so it never sees a name to extend).
    """
    return _atomic_write(path, lambda fh: np.savez(fh, **arrays))
