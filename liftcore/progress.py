"""Progress bars of the commands that run longer than a few seconds (study, warmup, multi-file
upload, demo), from tqdm, on stderr (stdout stays the command's result, e.g. its ``--json``); and the
stages of long work deep inside a call (a new lift's estimator tuning, the first trip of its type),
reported to whoever asked with :func:`reporting` (a CLI's bar, a service job's progress).

On a terminal the bar redraws in place; elsewhere (a log file, CI) tqdm writes a line at most every
:data:`PIPE_INTERVAL_S`, so a long study leaves a readable trace without flooding the log.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Callable, Iterator, TextIO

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


#: ``(stage, done, total)``: where the long work of the current call stands
StageReporter = Callable[[str, int, int], None]
_REPORTER: ContextVar[StageReporter | None] = ContextVar("liftcore_stage_reporter", default=None)


@contextmanager
def reporting(reporter: StageReporter) -> Iterator[None]:
    """Within the block (this thread, this context), :func:`report` calls ``reporter``."""
    token = _REPORTER.set(reporter)
    try:
        yield
    finally:
        _REPORTER.reset(token)


def report(stage: str, done: int, total: int) -> None:
    """Say where a long stage stands to the reporter of the current :func:`reporting` block, if any."""
    reporter = _REPORTER.get()
    if reporter is not None:
        reporter(stage, done, total)


@contextmanager
def stage_bars(stream: TextIO | None = None) -> Iterator[None]:
    """Within the block, every reported stage draws a progress bar on stderr (one bar per stage)."""
    bars: dict[str, tqdm] = {}

    def draw(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = progress_bar(total, stage, unit="step", stream=stream)
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    try:
        with reporting(draw):
            yield
    finally:
        for bar in bars.values():
            bar.close()
