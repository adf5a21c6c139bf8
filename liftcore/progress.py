"""Progress bars of the commands that run longer than a few seconds (study, warmup, multi-file
upload, demo), from tqdm, on stderr (stdout stays the command's result, e.g. its ``--json``).

On a terminal the bar redraws in place; elsewhere (a log file, CI) tqdm writes a line at most every
:data:`PIPE_INTERVAL_S`, so a long study leaves a readable trace without flooding the log.
"""

from __future__ import annotations

import sys
from typing import TextIO

from tqdm import tqdm

PIPE_INTERVAL_S = 30.0


class _Lines:
    """A stream for tqdm off a terminal: each redraw (``\\r`` + status) becomes one line of its own."""

    def __init__(self, stream: TextIO):
        self.stream = stream

    def write(self, text: str) -> None:
        text = text.replace("\r", "").rstrip("\n")
        if text.strip():
            self.stream.write(text + "\n")

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(total: int, desc: str, *, unit: str = "it", stream: TextIO | None = None,
                 disable: bool = False) -> tqdm:
    """A tqdm bar of ``total`` steps; ``bar.update(n)``, ``bar.set_postfix_str(note)``, ``bar.close()``."""
    stream = stream or sys.stderr
    tty = hasattr(stream, "isatty") and stream.isatty()
    return tqdm(total=total, desc=desc, unit=unit, file=stream if tty else _Lines(stream), dynamic_ncols=tty,
                disable=disable, mininterval=0.1 if tty else PIPE_INTERVAL_S, ascii=not tty)


def study_progress(desc: str = "study", **kwargs):
    """A ``progress(done, total, note)`` callback for :func:`liftcore.study.run.run_study` and the bar
    it draws (close it when the study ends)."""
    state: dict = {}

    def progress(done: int, total: int, note: str) -> None:
        bar = state.get("bar")
        if bar is None:
            bar = state["bar"] = progress_bar(total, desc, unit="pair", **kwargs)
        bar.update(done - bar.n)
        if note:
            bar.set_postfix_str(note, refresh=False)

    def close() -> None:
        if "bar" in state:
            state["bar"].close()

    return progress, close
