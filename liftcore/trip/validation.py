"""What a trip log must be, beyond its structure: required channels, finiteness, time base,
sampling rate, gaps and plausible units (:func:`validate`, every problem at once), within the
reader's size :class:`Limits`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from liftcore.trip.channels import EST_PREFIX, REQUIRED_CHANNELS, TRUE_PREFIX, channel_spec
from liftcore.trip.triplog import Problem, TripLog, TripLogError

# ----------------------------------------------------------------------------------------------
# Limits
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Limits:
    """Bounds on what a reader accepts, checked before the data is materialised.

    The Parquet reader checks them from the file's footer (row count, columns, their types and
    declared uncompressed sizes) before it decodes a page; the CSV reader checks them row by row
    while it streams; the JSON reader counts separators before parsing. So the memory a read takes
    is bounded by a small multiple of ``max_cells * 8`` bytes (the float64 table it returns),
    whatever the input claims or contains.

    Parameters
    ----------
    max_rows : int
        Samples of one trip.
    max_columns : int
        Columns of one trip.
    max_cells : int
        ``rows * columns``: the float64 table of an accepted trip is at most ``8 * max_cells`` bytes.
    max_cell_chars : int
        Characters of one CSV cell (a float64 needs at most 24; the rest is slack for whitespace).
    max_line_chars : int
        Characters of one CSV line other than the metadata line.
    max_meta_chars : int
        Characters of the metadata (the CSV meta line, the Parquet schema metadata).
    max_depth : int
        Nesting of JSON objects and arrays (the trip body needs 3; ``meta.extra`` may nest further).
    max_json_bytes : int
        Size of a JSON trip log. Parsed JSON costs about 32 bytes per number (a Python float and
        its list slot) besides the text, four times what Parquet or CSV cost, so JSON is held to
        less; large trips travel as Parquet.
    max_duration_s : float
        ``rows / rate_hz``: a lift trip lasts minutes. A content limit, checked by :func:`validate`
        (the readers bound memory by rows and values alone).
    """

    max_rows: int = 1_000_000
    max_columns: int = 64
    max_cells: int = 4_000_000
    max_cell_chars: int = 64
    max_line_chars: int = 8192
    max_meta_chars: int = 65536
    max_depth: int = 32
    max_json_bytes: int = 16 * 1024 * 1024
    max_duration_s: float = 3600.0

    def check_shape(self, n_rows: int, n_columns: int) -> None:
        """Raise :class:`TripLogError` when a table of this shape exceeds a limit."""
        if n_columns > self.max_columns:
            raise TripLogError(f"trip log has {n_columns} columns; at most {self.max_columns} are accepted")
        if n_rows > self.max_rows:
            raise TripLogError(f"trip log has {n_rows} rows; at most {self.max_rows} are accepted")
        if n_rows * n_columns > self.max_cells:
            raise TripLogError(f"trip log has {n_rows} rows x {n_columns} columns = {n_rows * n_columns} values; "
                               f"at most {self.max_cells} are accepted")

    def max_rows_for(self, n_columns: int) -> int:
        """The most rows a table of ``n_columns`` may have."""
        return min(self.max_rows, self.max_cells // max(n_columns, 1))


#: The limits the readers apply unless given others.
DEFAULT_LIMITS = Limits()


# ----------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------

#: Relative tolerance of the median sampling interval against 1 / rate_hz.
RATE_RTOL = 0.01
#: A time step longer than this many nominal sampling intervals is a gap.
GAP_FACTOR = 1.5


def _first(mask: np.ndarray) -> int | None:
    return int(np.argmax(mask)) if mask.any() else None


def _fmt(x: float) -> str:
    return repr(round(float(x), 3)) if abs(x) >= 1e-3 else f"{x:.3g}"


def validate(log: TripLog, limits: Limits = DEFAULT_LIMITS) -> None:
    """Check a trip log against the schema and its metadata; raise on any problem.

    Checks, each reported once per channel at its first offending row:

    * every required channel is present and no column is unknown (see :func:`channel_spec`);
    * at least 2 rows;
    * all values finite (NaN and infinities are reported separately);
    * values inside the channel's plausible range (catches unit mistakes such as mm for m);
    * ``t`` strictly increasing;
    * the median time step matches ``1 / meta.rate_hz`` within 1 %;
    * no gaps: a step longer than ``1.5 / rate_hz`` is one. Gaps are not reported when the rate
      already mismatches, since then every step would be one;
    * the trip lasts at most ``limits.max_duration_s`` (rows / rate_hz, and the span of ``t``).

    Raises
    ------
    TripLogError
        Listing every problem found.
    """
    problems: list[Problem] = []
    for name in REQUIRED_CHANNELS:
        if name not in log.columns:
            problems.append(Problem(name, None, f"missing required channel '{name}'"))
    for name in log.columns:
        if channel_spec(name) is None:
            problems.append(Problem(name, None, f"unknown channel '{name}' (allowed: the schema "
                                    f"channels, '{TRUE_PREFIX}*' and '{EST_PREFIX}*')"))
    n = log.n_rows
    if n < 2:
        problems.append(Problem("", None, f"trip log has {n} row{'s' if n != 1 else ''}; at least 2 are needed"))

    for name, values in log.columns.items():
        spec = channel_spec(name)
        if len(values) and np.isfinite(values).all():  # the common case, in three passes
            if spec is None or (spec.plausible[0] <= values.min() and values.max() <= spec.plausible[1]):
                continue
        k = _first(np.isnan(values))
        if k is not None:
            problems.append(Problem(name, k, "value is NaN"))
        for sign, label in ((1, "inf"), (-1, "-inf")):
            k = _first(values == sign * np.inf)
            if k is not None:
                problems.append(Problem(name, k, f"value is {label}"))
        if spec is not None:
            lo, hi = spec.plausible
            k = _first(np.isfinite(values) & ((values < lo) | (values > hi)))
            if k is not None:
                problems.append(Problem(name, k, (
                    f"value {float(values[k])!r} {spec.unit} is outside the plausible range "
                    f"[{lo:g}, {hi:g}] {spec.unit}; check units: {spec.hint}")))

    if "t" in log.columns and n >= 2 and np.isfinite(log["t"]).all():
        problems.extend(_time_problems(log["t"], log.meta.rate_hz))
        span = float(log["t"][-1] - log["t"][0])
    else:
        span = 0.0
    duration = max(n / log.meta.rate_hz, span)
    if duration > limits.max_duration_s:
        problems.append(Problem("t", None, f"trip lasts {duration:.6g} s ({n} rows at rate_hz "
                                           f"{_fmt(log.meta.rate_hz)}); at most {limits.max_duration_s:g} s "
                                           "are accepted"))
    if problems:
        raise TripLogError(problems)


def _time_problems(t: np.ndarray, rate_hz: float) -> list[Problem]:
    out = []
    dt = np.diff(t)
    k = _first(dt <= 0)
    if k is not None:
        out.append(Problem("t", k + 1, f"time is not strictly increasing: t[{k + 1}] = {float(t[k + 1])!r} s "
                                       f"<= t[{k}] = {float(t[k])!r} s"))
    median_dt = float(np.median(dt))
    nominal = 1.0 / rate_hz
    rate_ok = median_dt > 0 and abs(median_dt * rate_hz - 1.0) <= RATE_RTOL
    if not rate_ok:
        measured = f"{_fmt(1.0 / median_dt)} Hz" if median_dt > 0 else "undefined (median step <= 0)"
        out.append(Problem("t", None, f"sampling rate {measured} does not match metadata rate_hz "
                                      f"{_fmt(rate_hz)} (median time step {median_dt:.6g} s)"))
    else:
        k = _first(dt > GAP_FACTOR * nominal)
        if k is not None:
            out.append(Problem("t", k + 1, f"gap of {dt[k]:.6g} s before this row (expected "
                                           f"{nominal:.6g} s at rate_hz {_fmt(rate_hz)})"))
    return out
