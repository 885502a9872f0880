"""A dependency-free progress line for long fits (stage bar, loss, elapsed time, ETA)."""
from __future__ import annotations

import sys
import time


class Progress:
    """Prints one updating line to stderr (or nothing when ``enabled`` is False).

    ``total`` is the planned amount of work (e.g. inner solves); ETA is extrapolated from it.
    """

    def __init__(self, total: int, enabled: bool = True, stream=None, width: int = 24):
        self.total = max(int(total), 1)
        self.done = 0
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.width = width
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._tty = getattr(self.stream, "isatty", lambda: False)()

    def update(self, done: int | None = None, stage: str = "", loss: float | None = None,
               best: float | None = None, force: bool = False) -> None:
        if done is not None:
            self.done = min(int(done), self.total)
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < (0.2 if self._tty else 5.0):
            return
        self._last = now
        elapsed = now - self.t0
        frac = self.done / self.total
        eta = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        n = int(round(self.width * frac))
        bar = "#" * n + "-" * (self.width - n)
        parts = [f"[{bar}] {stage}"]
        if loss is not None:
            parts.append(f"loss {loss:.5f}")
        if best is not None:
            parts.append(f"best {best:.5f}")
        parts.append(f"{elapsed:5.1f}s")
        if eta == eta:
            parts.append(f"ETA {eta:4.0f}s")
        line = " | ".join(parts)
        if self._tty:
            self.stream.write("\r" + line[:160].ljust(100))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self, message: str = "") -> None:
        if not self.enabled:
            return
        if self._tty:
            self.stream.write("\n")
        if message:
            self.stream.write(message + "\n")
        self.stream.flush()
