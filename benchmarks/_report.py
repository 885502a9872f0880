"""Benchmark result pages: a markdown table with the date, the commit and the command.

Each benchmark script keeps writing its JSON into benchmarks/results/ (not tracked) and also
calls :func:`write_markdown`, which writes ``docs/results/<name>.md`` (tracked), so the tables
in the documentation are the ones a script printed, never edited by hand.
"""
from __future__ import annotations

import datetime
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS_RESULTS = ROOT / "docs" / "results"


def git_commit(root: Path = ROOT) -> str:
    """Short hash of HEAD, with ``+uncommitted changes`` when tracked files differ from it;
    ``unknown`` outside a git checkout."""
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + (" +uncommitted changes" if dirty else "")


def markdown_table(header: list[str], rows: list[list]) -> str:
    """A GitHub markdown table; cells are written with ``str``."""
    lines = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(lines)


def write_markdown(name: str, body: str, *, title: str | None = None, note: str = "",
                   out_dir: str | os.PathLike | None = None) -> Path:
    """Write ``<out_dir>/<name>.md`` (default docs/results/): a title, one line saying when, at
    which commit, on what machine and by which command it was measured, ``note`` and ``body``
    (a markdown table or any markdown). Returns the path."""
    out = Path(out_dir) if out_dir is not None else DOCS_RESULTS
    out.mkdir(parents=True, exist_ok=True)
    script = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "?"
    command = shlex.join(["python", f"benchmarks/{script}", *sys.argv[1:]])
    try:
        load = f", load average {os.getloadavg()[0]:.1f}"
    except OSError:
        load = ""
    stamp = (f"Measured {datetime.date.today().isoformat()} at commit {git_commit()} by `{command}` "
             f"({platform.machine()}, {os.cpu_count()} CPUs{load}; one run).")
    text = f"# {title or name}\n\n{stamp}\n\n" + (f"{note.strip()}\n\n" if note.strip() else "") + body.rstrip() + "\n"
    from md_classic.io.atomic import atomic_write_text  # a fresh temporary beside the page, renamed over it

    return atomic_write_text(out / f"{name}.md", text)


def ours_or_absent(path: Path, md_title: str, json_start: bytes) -> bool:
    """Whether a benchmark may (over)write ``path``: it does not exist, or it is a page or JSON
    that script wrote: a ``.md`` starting with ``# md_title``, any other file whose first bytes
    (after whitespace) are ``json_start`` (its top-level keys as that script dumps them)."""
    path = Path(path)
    if not path.exists():
        return True
    if not path.is_file():
        return False
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if path.suffix == ".md":
        return head.startswith(f"# {md_title}".encode())
    return head.lstrip().startswith(json_start)
