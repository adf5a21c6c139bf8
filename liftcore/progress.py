"""A small terminal progress bar for long CLI work (study, demo uploads)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """``done/total`` with elapsed time and ETA on one line (``\\r`` on a terminal, else every 10 %)."""

    def __init__(self, total: int, label: str, stream: TextIO | None = None):
        self.total = max(total, 0)
        self.label = label
        self.done = 0
        self.stream = stream or sys.stderr
        self.start = time.monotonic()
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_decile = -1
        self._draw()

    def advance(self, n: int = 1, note: str = "") -> None:
        self.done = min(self.total, self.done + n)
        self._draw(note)

    def close(self) -> None:
        if self._tty:
            self.stream.write("\n")
            self.stream.flush()

    @staticmethod
    def _clock(seconds: float) -> str:
        m, s = divmod(int(seconds), 60)
        return f"{m}m{s:02d}s"

    def _draw(self, note: str = "") -> None:
        elapsed = time.monotonic() - self.start
        frac = self.done / self.total if self.total else 1.0
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        bar = "#" * int(30 * frac)
        line = (f"{self.label} [{bar:<30}] {self.done}/{self.total} "
                f"{self._clock(elapsed)} elapsed" + (f", ETA {self._clock(eta)}" if frac > 0 and frac < 1 else "")
                + (f"  {note}" if note else ""))
        if self._tty:
            self.stream.write("\r" + line[:160].ljust(160))
            self.stream.flush()
        else:
            decile = int(frac * 10)
            if decile != self._last_decile or self.done == self.total:
                self._last_decile = decile
                self.stream.write(line + "\n")
                self.stream.flush()
