"""Trip logs: the upload format, defined once.

One trip of one lift is one table, one row per sample, in SI units (DESIGN.md section 4), plus
metadata (:class:`TripMeta`). This module is the single source of truth for the schema
(:data:`CHANNELS`); the HTTP API, the CLI and the docs read it from here instead of repeating it.

The table travels as Parquet (preferred), CSV or JSON:

* **Parquet**: one float64 column per channel; the metadata is JSON in the Arrow schema metadata
  under the key ``liftmon.meta`` and each field carries its unit as field metadata ``unit``.
* **CSV**: first line ``# liftmon.meta: {json}``, then a header row, then one row per sample.
  Values are written with Python's shortest round-trip ``repr``, so float64 survives bit-exactly.
  A CSV without the meta line (e.g. exported by a device) is read with ``read_csv(path, meta=...)``.
* **JSON**: ``{"meta": {...}, "columns": {"t": [...], ...}}`` (the body of the HTTP API).

Reading and validating are separate steps on purpose. The readers (:func:`read_trip` and friends)
check only *structure*: the file parses, the metadata is valid, every column is a 1-D numeric
column of the same length; otherwise they raise :class:`TripLogError`. :func:`validate` checks
*content* (required channels, finiteness, time base, sampling rate, gaps, plausible units) and
reports every problem at once. Keeping them apart lets the service and the CLI load a bad upload,
tell the user everything that is wrong with it, and lets tools inspect or repair logs that would
not pass. :func:`load_trip` is the one-call "read and validate" for normal use.

Writers are atomic: they write to a temporary file in the target directory, flush and fsync it and
``os.replace`` it over the target, so a reader never sees a half-written trip and a failed write
leaves nothing behind (the previous file, if any, is untouched).

Row numbers in messages are 0-based sample indices (the first data row is row 0, whatever the
file format; in a CSV written by :func:`write_csv` row ``k`` is on line ``k + 3``).
"""

from __future__ import annotations

import array
import csv
import io as _io
import json
import math
import os
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import IO, Annotated, Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from liftcore.files import atomic_write
from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    JsonValue,
    StringConstraints,
    ValidationError,
    field_validator,
)

__all__ = [
    "CHANNELS",
    "REQUIRED_CHANNELS",
    "TRUE_PREFIX",
    "EST_PREFIX",
    "META_KEY",
    "Channel",
    "Problem",
    "TripLogError",
    "TripMeta",
    "TripLog",
    "Format",
    "Limits",
    "DEFAULT_LIMITS",
    "detect_format",
    "channel_spec",
    "schema_markdown",
    "validate",
    "load_trip",
    "read_trip",
    "read_trip_bytes",
    "write_trip",
    "write_trip_bytes",
    "read_parquet",
    "write_parquet",
    "read_csv",
    "write_csv",
    "read_json",
    "write_json",
]

#: Key of the metadata JSON in the Arrow schema metadata of a Parquet trip log.
META_KEY = "liftmon.meta"
#: First-line prefix of a CSV trip log that carries its metadata.
CSV_META_PREFIX = "# liftmon.meta:"
#: Prefix of ground-truth columns in synthetic logs (twin outputs that a real lift cannot measure).
TRUE_PREFIX = "true_"
#: Prefix of estimator-output columns (allowed in a log, e.g. when a processed trip is exported).
EST_PREFIX = "est_"

Format = Literal["parquet", "csv", "json"]

# ----------------------------------------------------------------------------------------------
# Schema
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Channel:
    """One column of a trip log.

    Parameters
    ----------
    name : str
        Column name as it appears in files.
    unit : str
        SI unit of the values ("" if unknown, e.g. an unlisted ``true_*`` column).
    doc : str
        What the channel is, one sentence (used for the API and CLI docs).
    required : bool
        Whether every trip log must contain it.
    plausible : tuple of float
        ``(lo, hi)``: generous bounds a real value in this unit never leaves. They exist to catch
        unit mistakes such as mm instead of m or mA instead of A, i.e. mistakes that make numbers
        much *larger*; a mistake that makes numbers smaller (kN instead of N) cannot be caught by a
        range and is not. Values outside are rejected by :func:`validate`.
    hint : str
        The likely unit mistake behind an out-of-range value (shown in the error message).
    kind : {"measured", "commissioning", "truth", "estimate"}
        Group of the channel: always-available drive signals, extra commissioning sensors,
        ground truth of synthetic logs, estimator outputs.
    """

    name: str
    unit: str
    doc: str
    required: bool
    plausible: tuple[float, float] = (-math.inf, math.inf)
    hint: str = ""
    kind: Literal["measured", "commissioning", "truth", "estimate"] = "measured"

    def __post_init__(self) -> None:
        lo, hi = self.plausible
        if not lo < hi:
            raise ValueError(f"Channel {self.name!r}: plausible range needs lo < hi, got {self.plausible}")


def _sym(bound: float) -> tuple[float, float]:
    return (-bound, bound)


_FORCE = _sym(1e7)
_FORCE_HINT = "forces are in N; a value this large suggests mN instead of N"
_HEIGHT = (-10.0, 1000.0)
_HEIGHT_HINT = "heights are in m above the bottom landing; a value this large suggests mm instead of m"

_CHANNEL_LIST: tuple[Channel, ...] = (
    # -- required: the drive's own signals, available on every lift ------------------------------
    Channel("t", "s", "Sample time since the trip's start_time.", True, _sym(86_400.0),
            "t is seconds since the trip's start_time (a trip lasts minutes); a value this large "
            "suggests an epoch timestamp, ms or us"),
    Channel("w_ref", "rad/s", "Sheave (pulley) speed reference given to the drive.", True, _sym(200.0),
            "a value this large suggests mrad/s or rpm instead of rad/s"),
    Channel("phi", "rad", "Encoder angle of the sheave, unwrapped (cumulative).", True, _sym(1e5),
            "angles are in rad, unwrapped; a value this large suggests raw encoder counts or degrees"),
    Channel("alpha", "rad/s^2", "Rotor angular acceleration from the encoder.", True, _sym(1e5),
            "a value this large suggests mrad/s^2 or encoder counts instead of rad/s^2"),
    Channel("i_q", "A", "Motor quadrature-axis current (torque-producing).", True, _sym(5000.0),
            "a value this large suggests mA instead of A"),
    Channel("i_d", "A", "Motor direct-axis current (field; ~0 under field-oriented control).", True,
            _sym(5000.0), "a value this large suggests mA instead of A"),
    Channel("v_q", "V", "Motor quadrature-axis voltage command.", True, _sym(5000.0),
            "a value this large suggests mV instead of V"),
    Channel("v_d", "V", "Motor direct-axis voltage command.", True, _sym(5000.0),
            "a value this large suggests mV instead of V"),
    # -- optional: extra sensors fitted for commissioning trips -----------------------------------
    Channel("a_cabin", "m/s^2", "Vertical cabin acceleration (accelerometer).", False, _sym(100.0),
            "a value this large suggests mm/s^2 instead of m/s^2", "commissioning"),
    Channel("z_cabin", "m", "Cabin height above the bottom landing.", False, _HEIGHT, _HEIGHT_HINT,
            "commissioning"),
    Channel("f_rope_cabin", "N", "Rope tension on the cabin side.", False, _FORCE, _FORCE_HINT,
            "commissioning"),
    Channel("f_support", "N", "Support force of the machine set.", False, _FORCE, _FORCE_HINT,
            "commissioning"),
    # -- ground truth of synthetic logs (the twin's internal signals) -----------------------------
    Channel("true_f_fric_cabin", "N", "Guide friction force on the cabin (ground truth).", False,
            _FORCE, _FORCE_HINT, "truth"),
    Channel("true_f_fric_cw", "N", "Guide friction force on the counterweight (ground truth).", False,
            _FORCE, _FORCE_HINT, "truth"),
    Channel("true_f_rope_cabin", "N", "Rope tension on the cabin side (ground truth).", False,
            _FORCE, _FORCE_HINT, "truth"),
    Channel("true_f_rope_cw", "N", "Rope tension on the counterweight side (ground truth).", False,
            _FORCE, _FORCE_HINT, "truth"),
    Channel("true_z_cabin", "m", "Cabin height above the bottom landing (ground truth).", False,
            _HEIGHT, _HEIGHT_HINT, "truth"),
    Channel("true_v_cabin", "m/s", "Vertical cabin velocity (ground truth).", False, _sym(20.0),
            "the fastest lifts run at about 20 m/s; a value this large suggests mm/s instead of m/s", "truth"),
    Channel("true_z_cw", "m", "Counterweight height above the bottom landing (ground truth).", False,
            _HEIGHT, _HEIGHT_HINT, "truth"),
)

#: The trip-log schema: channel name -> :class:`Channel`, in documentation order (read-only).
#: Besides these, any ``true_*`` column (ground truth) and any ``est_*`` column (estimator output)
#: is allowed; see :func:`channel_spec`.
CHANNELS: Mapping[str, Channel] = MappingProxyType({c.name: c for c in _CHANNEL_LIST})

#: Names of the channels every trip log must contain, in schema order.
REQUIRED_CHANNELS: tuple[str, ...] = tuple(c.name for c in _CHANNEL_LIST if c.required)


def channel_spec(name: str) -> Channel | None:
    """Return the schema entry for a column name, or None if the name is not allowed.

    Listed channels come from :data:`CHANNELS`. Unlisted ``true_*`` and ``est_*`` columns are
    allowed (synthetic ground truth and estimator outputs evolve faster than the schema); they get
    a generic entry with unknown unit and no range check, only finiteness.
    """
    spec = CHANNELS.get(name)
    if spec is not None:
        return spec
    for prefix, kind, what in ((TRUE_PREFIX, "truth", "Ground truth"), (EST_PREFIX, "estimate", "Estimate")):
        if name.startswith(prefix) and len(name) > len(prefix):
            return Channel(name, "", f"{what} column (not in the schema; unit unknown).", False, kind=kind)
    return None


def schema_markdown() -> str:
    """Render :data:`CHANNELS` as a Markdown table for the docs and ``--help`` texts."""
    lines = ["| channel | unit | required | plausible range | description |",
             "|---|---|---|---|---|"]
    for c in CHANNELS.values():
        lo, hi = c.plausible
        lines.append(f"| `{c.name}` | {c.unit} | {'yes' if c.required else 'no'} | "
                     f"[{lo:g}, {hi:g}] | {c.doc} |")
    lines.append(f"| `{TRUE_PREFIX}*` | | no | | Any other ground-truth column of a synthetic log. |")
    lines.append(f"| `{EST_PREFIX}*` | | no | | Estimator output. |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a trip log.

    Parameters
    ----------
    channel : str
        The offending column, or "" for problems of the log as a whole (too few rows, metadata,
        an unreadable file).
    row : int or None
        0-based sample index of the first offending row, when the problem has one.
    message : str
        What is wrong, for a human.
    """

    channel: str
    row: int | None
    message: str

    def __str__(self) -> str:
        if not self.channel:
            return self.message if self.row is None else f"row {self.row}: {self.message}"
        if self.row is not None:
            return f"channel '{self.channel}' row {self.row}: {self.message}"
        # Messages such as "missing required channel 'alpha'" already name the channel once.
        if f"'{self.channel}'" in self.message:
            return self.message
        return f"channel '{self.channel}': {self.message}"


class TripLogError(ValueError):
    """A trip log cannot be read or is not valid.

    ``problems`` lists every problem found (one per channel and kind, at its first row), so a user
    can fix an upload in one go; ``str(err)`` lists them one per line.
    """

    def __init__(self, problems: Sequence[Problem] | str) -> None:
        if isinstance(problems, str):
            problems = [Problem("", None, problems)]
        self.problems: tuple[Problem, ...] = tuple(problems)
        super().__init__("\n".join(str(p) for p in self.problems) or "invalid trip log")

    @classmethod
    def single(cls, channel: str, message: str, row: int | None = None) -> TripLogError:
        """Build an error holding one :class:`Problem`."""
        return cls([Problem(channel, row, message)])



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
# Metadata
# ----------------------------------------------------------------------------------------------

TripId = Annotated[str, StringConstraints(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._:-]+$")]


class TripMeta(BaseModel):
    """Metadata of one trip (immutable).

    ``trip_id`` is restricted to ``[A-Za-z0-9._:-]`` (at most 128 characters) because it becomes
    part of file names and URLs. ``start_time`` must be timezone-aware: fleets span time zones and
    a naive time is ambiguous. Direct construction raises pydantic's ``ValidationError`` (a
    ``ValueError``); the readers turn it into a :class:`TripLogError`.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    trip_id: TripId
    start_time: AwareDatetime
    rate_hz: float = Field(gt=0, allow_inf_nan=False, description="Sampling rate of the rows in Hz.")
    mode: Literal["service", "commissioning"]
    load_kg: float | None = Field(default=None, ge=0, allow_inf_nan=False,
                                  description="Cabin load in kg if known.")
    installation: str | None = None
    preset: str | None = Field(default=None, description="Lift parameter preset, e.g. 'test-bench'.")
    source: Literal["device", "synthetic"] = "device"
    extra: dict[str, JsonValue] = Field(
        default_factory=dict,
        description="Free-form JSON; synthetic logs record faults, load offset and seed here.")

    @field_validator("extra", mode="before")
    @classmethod
    def _plain_json(cls, value: Any) -> Any:
        """Accept what producers naturally pass (tuples, numpy scalars/arrays) as plain JSON.

        Non-finite floats are rejected: JSON cannot hold them, so they would silently come back
        as ``null`` from a file.
        """
        return _to_json_value(value, "extra")


def _to_json_value(value: Any, where: str) -> Any:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{where} is {value!r}, which JSON cannot represent")
    if isinstance(value, (list, tuple)):
        return [_to_json_value(v, f"{where}[{k}]") for k, v in enumerate(value)]
    if isinstance(value, Mapping):
        return {k: _to_json_value(v, f"{where}.{k}") for k, v in value.items()}
    return value


def _meta_problems(err: ValidationError) -> list[Problem]:
    out = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "meta"
        out.append(Problem("", None, f"metadata field '{loc}': {e['msg']}"))
    return out


def _coerce_meta(meta: TripMeta | Mapping[str, Any] | str | bytes) -> TripMeta:
    """Turn a TripMeta, a mapping or a JSON text into a TripMeta, raising TripLogError."""
    if isinstance(meta, TripMeta):
        return meta
    try:
        if isinstance(meta, (str, bytes)):
            return TripMeta.model_validate_json(meta)
        if isinstance(meta, Mapping):
            return TripMeta.model_validate(dict(meta))
    except ValidationError as e:
        raise TripLogError(_meta_problems(e)) from None
    raise TripLogError(f"metadata must be a JSON object, got {type(meta).__name__}")


# ----------------------------------------------------------------------------------------------
# The log
# ----------------------------------------------------------------------------------------------


def _as_column(name: str, values: Any) -> np.ndarray:
    """Convert one column to a read-only 1-D float64 array, or raise TripLogError naming it.

    Integers are widened to float64; ``None`` (JSON ``null``) becomes NaN so that :func:`validate`
    reports it like any missing value. Strings and booleans are rejected rather than coerced:
    a string column almost always means a broken export, and ``"1.5"`` silently becoming 1.5 would
    hide it.
    """
    if not isinstance(name, str) or not name:
        raise TripLogError(f"column names must be non-empty strings, got {name!r}")
    if isinstance(values, np.ndarray) and values.dtype.kind == "O":
        values = values.tolist()
    if isinstance(values, (list, tuple)):
        for k, v in enumerate(values):
            if v is None or type(v) is float or type(v) is int:  # fast path for parsed JSON
                continue
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise TripLogError.single(name, f"value {v!r} is not a number", row=k)
        try:
            arr = np.array([np.nan if v is None else v for v in values], dtype=np.float64)
        except OverflowError:
            raise TripLogError.single(name, "integer value too large for float64") from None
    else:
        arr = np.asarray(values)
    if arr.ndim != 1:
        raise TripLogError.single(name, f"column must be 1-D, got shape {arr.shape}")
    kind = arr.dtype.kind
    if kind not in "fiu":
        what = {"U": "string", "S": "bytes", "b": "boolean"}.get(kind, str(arr.dtype))
        first = f"; first is {arr[0]!r}" if len(arr) else ""
        raise TripLogError.single(name, f"column has {what} values, expected numbers (float64){first}")
    out = arr.astype(np.float64, copy=True)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class TripLog:
    """One trip: metadata plus equal-length float64 columns.

    Parameters
    ----------
    meta : TripMeta
        Trip metadata.
    columns : mapping of str to array_like
        One 1-D numeric column per channel. Columns are copied to read-only float64 arrays so a
        log cannot change after it has been validated. Column order is kept.

    Raises
    ------
    TripLogError
        If a column is not 1-D numeric or the lengths differ. Content is checked by
        :func:`validate`, not here.

    Notes
    -----
    Equality is bit-exact: same metadata, same column names and identical float64 bits (NaN equal
    to the same NaN), which is what a round trip through a file must preserve.
    """

    meta: TripMeta
    columns: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.meta, TripMeta):
            object.__setattr__(self, "meta", _coerce_meta(self.meta))
        if not isinstance(self.columns, Mapping):
            raise TripLogError(f"columns must be a mapping of name to values, got {type(self.columns).__name__}")
        cols = {name: _as_column(name, v) for name, v in self.columns.items()}
        lengths = {name: len(a) for name, a in cols.items()}
        if len(set(lengths.values())) > 1:
            ref_name, ref_len = next(iter(lengths.items()))
            raise TripLogError([Problem(n, None, f"column has {ln} rows but '{ref_name}' has {ref_len}")
                                for n, ln in lengths.items() if ln != ref_len])
        object.__setattr__(self, "columns", MappingProxyType(cols))

    @classmethod
    def _adopt(cls, meta: TripMeta, columns: dict[str, np.ndarray]) -> TripLog:
        """Build a log from float64 arrays a reader has just made and nobody else holds: they are
        made read-only in place instead of copied (a copy would double a large upload's memory)."""
        cols = {}
        for name, a in columns.items():
            if not (isinstance(name, str) and name and isinstance(a, np.ndarray) and a.dtype == np.float64
                    and a.ndim == 1 and a.flags.c_contiguous and a.flags.owndata):
                return cls(meta, columns)
            a.flags.writeable = False
            cols[name] = a
        lengths = {len(a) for a in cols.values()}
        if len(lengths) > 1:
            return cls(meta, columns)  # raises, naming the columns
        log = object.__new__(cls)
        object.__setattr__(log, "meta", meta)
        object.__setattr__(log, "columns", MappingProxyType(cols))
        return log

    @property
    def n_rows(self) -> int:
        """Number of samples (0 for a log without columns)."""
        return len(next(iter(self.columns.values()))) if self.columns else 0

    @property
    def names(self) -> tuple[str, ...]:
        """Column names in order."""
        return tuple(self.columns)

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.columns[name]
        except KeyError:
            raise KeyError(f"trip log has no channel {name!r}") from None

    def has(self, name: str) -> bool:
        """Whether the log contains the column ``name``."""
        return name in self.columns

    def __contains__(self, name: object) -> bool:
        return name in self.columns

    def with_columns(self, columns: Mapping[str, Any]) -> TripLog:
        """Return a new log with columns added or replaced (e.g. ``est_*`` outputs)."""
        return TripLog(self.meta, {**self.columns, **columns})

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, TripLog):
            return NotImplemented
        if self.meta != other.meta or list(self.columns) != list(other.columns):
            return False
        return all(_bits_equal(a, other.columns[n]) for n, a in self.columns.items())

    __hash__ = None  # type: ignore[assignment]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict ``{"meta": {...}, "columns": {name: [floats]}}``.

        Floats are Python floats, which ``json`` writes with the shortest round-trip repr, so a
        JSON round trip is bit-exact. Non-finite values become NaN/Infinity, which strict JSON
        does not allow; a validated log has none.
        """
        return {"meta": self.meta.model_dump(mode="json"),
                "columns": {n: a.tolist() for n, a in self.columns.items()}}

    @classmethod
    def from_dict(cls, obj: Mapping[str, Any], meta: TripMeta | Mapping[str, Any] | None = None) -> TripLog:
        """Build a log from the dict form of :meth:`to_dict` (e.g. a parsed HTTP body).

        Parameters
        ----------
        obj : mapping
            ``{"meta": {...}, "columns": {...}}``; ``"meta"`` may be omitted when ``meta`` is given.
        meta : TripMeta or mapping, optional
            Metadata that takes precedence over ``obj["meta"]``.

        Raises
        ------
        TripLogError
            On a missing or invalid ``meta``, a missing ``columns`` object or a bad column.
        """
        if not isinstance(obj, Mapping):
            raise TripLogError(f"trip log must be a JSON object, got {type(obj).__name__}")
        unknown = set(obj) - {"meta", "columns"}
        if unknown:
            raise TripLogError(f"unexpected top-level keys {sorted(unknown)}; expected 'meta' and 'columns'")
        if meta is None:
            if "meta" not in obj:
                raise TripLogError("trip log has no 'meta' object and no metadata was passed")
            meta = obj["meta"]
        columns = obj.get("columns")
        if not isinstance(columns, Mapping):
            raise TripLogError("trip log needs a 'columns' object mapping channel names to lists of numbers")
        return cls(_coerce_meta(meta), columns)


def _bits_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a.view(np.uint64), b.view(np.uint64)))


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


# ----------------------------------------------------------------------------------------------
# Parquet
# ----------------------------------------------------------------------------------------------


def _to_table(log: TripLog) -> pa.Table:
    fields = []
    for name in log.columns:
        spec = channel_spec(name)
        unit = spec.unit if spec is not None else ""
        fields.append(pa.field(name, pa.float64(), nullable=False,
                               metadata={"unit": unit} if unit else None))
    schema = pa.schema(fields, metadata={META_KEY: log.meta.model_dump_json()})
    return pa.Table.from_arrays([pa.array(a, type=pa.float64()) for a in log.columns.values()],
                                schema=schema)


def _encode_parquet(log: TripLog, fh: IO[bytes]) -> None:
    pq.write_table(_to_table(log), fh, compression="zstd")


#: Footer check: a numeric column chunk decodes to about 8 bytes per row (PLAIN) or less
#: (dictionary + indices); a chunk declaring more than this per row plus slack is not one.
_PARQUET_BYTES_PER_ROW = 24
_PARQUET_CHUNK_SLACK = 1 << 20


def _parquet_meta(pf: pq.ParquetFile, limits: Limits) -> Any:
    raw = (pf.schema_arrow.metadata or {}).get(META_KEY.encode())
    if raw is not None and len(raw) > limits.max_meta_chars:
        raise TripLogError(f"Parquet '{META_KEY}' metadata has {len(raw)} bytes; at most "
                           f"{limits.max_meta_chars} are accepted")
    return raw


def _numeric_arrow(typ: pa.DataType) -> bool:
    if pa.types.is_dictionary(typ):
        typ = typ.value_type
    return pa.types.is_floating(typ) or pa.types.is_integer(typ) or pa.types.is_null(typ)


def _check_parquet_footer(pf: pq.ParquetFile, limits: Limits) -> list[str]:
    """Check shape, types and declared sizes from the footer alone; returns the column names."""
    md = pf.metadata
    schema = pf.schema_arrow
    names = list(schema.names)
    limits.check_shape(md.num_rows, len(names))
    if md.num_columns != len(names):  # nested columns have several leaves per field
        nested = [f.name for f in schema if pa.types.is_nested(f.type)]
        raise TripLogError([Problem(n, None, "column is nested; expected numbers (float64)") for n in nested]
                           or "Parquet schema has nested columns; expected one float64 column per channel")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise TripLogError([Problem(n, None, "column appears more than once") for n in dup])
    bad = [Problem(f.name, None, f"column has Arrow type {f.type}, expected numbers (float64)")
           for f in schema if not _numeric_arrow(f.type)]
    if bad:
        raise TripLogError(bad)
    for g in range(md.num_row_groups):
        rg = md.row_group(g)
        for j in range(rg.num_columns):
            declared = rg.column(j).total_uncompressed_size
            if declared > _PARQUET_BYTES_PER_ROW * rg.num_rows + _PARQUET_CHUNK_SLACK:
                raise TripLogError.single(names[j], (
                    f"row group {g} declares {declared} bytes uncompressed for {rg.num_rows} rows; "
                    f"a numeric column needs at most about {8 * rg.num_rows} (a compression bomb?)"))
    return names


def _decode_parquet(source: Any, meta: TripMeta | Mapping[str, Any] | None,
                    limits: Limits = DEFAULT_LIMITS) -> TripLog:
    try:
        # One file, read on this thread: the service parses uploads on its own thread pool, and
        # pq.read_table's dataset machinery and worker threads cost more than they save here.
        pf = pq.ParquetFile(source)  # reads the footer only
    except (pa.ArrowException, OSError) as e:
        if isinstance(e, (FileNotFoundError, PermissionError, IsADirectoryError)):
            raise
        raise TripLogError(f"not a readable Parquet file: {e}") from None
    with pf:
        if meta is None:
            meta = _parquet_meta(pf, limits)
            if meta is None:
                raise TripLogError(f"Parquet file has no '{META_KEY}' schema metadata and no metadata was passed")
        meta = _coerce_meta(meta)
        names = _check_parquet_footer(pf, limits)
        n = pf.metadata.num_rows
        # Filled row group by row group: at most one decoded row group besides the result.
        out = {name: np.empty(n, dtype=np.float64) for name in names}
        at = 0
        try:
            for g in range(pf.metadata.num_row_groups):
                k = pf.metadata.row_group(g).num_rows
                if at + k > n:
                    raise TripLogError(f"Parquet row group {g} holds more rows than the footer declares ({n})")
                for name in names:  # one column chunk decoded at a time
                    col = pf.read_row_group(g, columns=[name], use_threads=False).column(0)
                    if len(col) != k:
                        raise TripLogError.single(name, f"row group {g} holds {len(col)} values, its footer "
                                                        f"declares {k}")
                    # Nulls become NaN so that validate() reports them as missing values.
                    if col.type != pa.float64() or col.null_count:
                        col = col.cast(pa.float64())
                    out[name][at:at + k] = col.to_numpy(zero_copy_only=False)
                    del col
                at += k
        except (pa.ArrowException, OSError) as e:
            raise TripLogError(f"not a readable Parquet file: {e}") from None
        if at != n:
            raise TripLogError(f"Parquet file holds {at} rows, its footer declares {n}")
    return TripLog._adopt(meta, out)


def write_parquet(log: TripLog, path: str | os.PathLike[str]) -> None:
    """Write a trip log as Parquet, atomically (metadata under :data:`META_KEY`)."""
    atomic_write(path, lambda fh: _encode_parquet(log, fh))


def read_parquet(path: str | os.PathLike[str], meta: TripMeta | Mapping[str, Any] | None = None,
                 limits: Limits = DEFAULT_LIMITS) -> TripLog:
    """Read a Parquet trip log (structure checked, content not validated).

    Parameters
    ----------
    path : path-like
        The file.
    meta : TripMeta or mapping, optional
        Metadata to use instead of the file's (required if the file has none).

    Raises
    ------
    TripLogError
        If the file is not Parquet, has no usable metadata, a non-numeric column or exceeds
        ``limits`` (checked from the footer, before any page is decoded).
    """
    return _decode_parquet(os.fspath(path), meta, limits)


# ----------------------------------------------------------------------------------------------
# CSV
# ----------------------------------------------------------------------------------------------

_CSV_CHUNK = 2048


def _csv_lines(log: TripLog) -> Iterator[str]:
    # ASCII-only JSON: a raw U+2028 or similar in a string field must not look like a line break.
    yield f"{CSV_META_PREFIX} {json.dumps(log.meta.model_dump(mode='json'), ensure_ascii=True)}\n"
    header = _io.StringIO()
    csv.writer(header, lineterminator="\n").writerow(log.columns)
    yield header.getvalue()
    # repr(float) is the shortest string that parses back to the same float64: bit-exact.
    cols = [a.tolist() for a in log.columns.values()]
    rows = zip(*cols)
    while True:
        chunk = [",".join(map(repr, r)) for _, r in zip(range(_CSV_CHUNK), rows)]
        if not chunk:
            return
        yield "\n".join(chunk) + "\n"


def _encode_csv(log: TripLog, fh: IO[bytes]) -> None:
    for piece in _csv_lines(log):
        fh.write(piece.encode("utf-8"))


def _csv_cell(name: str, cell: str, row: int) -> float:
    text = cell.strip()
    if not text:  # an empty cell is a missing value; validate() reports it as NaN
        return math.nan
    try:
        return float(text)
    except ValueError:
        shown = text if len(text) <= 40 else text[:40] + "..."
        raise TripLogError.single(name, f"cannot parse {shown!r} as a number", row=row) from None


def _checked_lines(stream: IO[str], limits: Limits) -> Iterator[str]:
    """The lines of a text stream, each checked against ``max_line_chars`` before csv sees it.
    ``readline`` reads at most one line more than allowed, so an endless line costs no memory."""
    k = 0
    while True:
        line = stream.readline(limits.max_line_chars + 2)
        if not line:
            return
        if len(line) > limits.max_line_chars and not line.endswith(("\n", "\r")):
            raise TripLogError(f"CSV line {k + 1} of the table is longer than {limits.max_line_chars} characters")
        k += 1
        yield line


def _decode_csv(data: bytes | str, meta: TripMeta | Mapping[str, Any] | None,
                limits: Limits = DEFAULT_LIMITS) -> TripLog:
    """Stream a CSV: the rows go into one float64 buffer as they are read, checked against
    ``limits`` (line length, cell length, row count, values, duration) on the way."""
    # newline="": only \n, \r\n and \r end a line (str.splitlines() would also split on U+2028).
    if isinstance(data, str):
        stream: IO[str] = _io.StringIO(data, newline="")
    else:
        stream = _io.TextIOWrapper(_io.BytesIO(data), encoding="utf-8-sig", newline="")
    try:
        return _stream_csv(stream, meta, limits)
    except UnicodeDecodeError as e:
        raise TripLogError(f"CSV is not UTF-8 text: {e}") from None
    except csv.Error as e:  # e.g. "field larger than field limit (131072)"
        raise TripLogError(f"not a readable CSV table: {e}") from None


def _stream_csv(stream: IO[str], meta: TripMeta | Mapping[str, Any] | None, limits: Limits) -> TripLog:
    first = stream.readline(limits.max_meta_chars + len(CSV_META_PREFIX) + 2)
    file_meta: str | None = None
    pending: list[str] = []
    if first.startswith(CSV_META_PREFIX):
        if not first.endswith(("\n", "\r")) and len(first) > limits.max_meta_chars:
            raise TripLogError(f"CSV metadata line is longer than {limits.max_meta_chars} characters")
        file_meta = first[len(CSV_META_PREFIX):].strip()
    elif first:
        if len(first) > limits.max_line_chars and not first.endswith(("\n", "\r")):
            raise TripLogError(f"CSV line 1 of the table is longer than {limits.max_line_chars} characters")
        pending.append(first)
    if meta is None:
        if file_meta is None:
            raise TripLogError(f"CSV has no '{CSV_META_PREFIX} {{...}}' first line and no metadata was passed")
        meta = file_meta
    meta = _coerce_meta(meta)

    def lines() -> Iterator[str]:
        yield from pending
        yield from _checked_lines(stream, limits)

    reader = csv.reader(lines())
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise TripLogError("CSV has no header row") from None
    if not all(header):
        raise TripLogError(f"CSV header has an empty column name: {header[:limits.max_columns]!r}")
    ncols = len(header)
    limits.check_shape(0, ncols)
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise TripLogError([Problem(h, None, "column appears more than once") for h in dup])
    max_rows = limits.max_rows_for(ncols)
    values = array.array("d")
    n = 0
    for row in reader:
        if not row:  # blank line (e.g. a trailing one)
            continue
        if len(row) != ncols:
            raise TripLogError([Problem("", n, f"has {len(row)} fields, the header has {ncols}")])
        if max(map(len, row)) > limits.max_cell_chars:
            j = next(j for j, c in enumerate(row) if len(c) > limits.max_cell_chars)
            raise TripLogError.single(header[j], f"cell of {len(row[j])} characters; at most "
                                                 f"{limits.max_cell_chars} are accepted", row=n)
        if n >= max_rows:
            limits.check_shape(n + 1, ncols)  # raises, naming the limit
        mark = len(values)
        try:
            values.extend(map(float, row))
        except ValueError:  # an empty cell (NaN) or one that is not a number (named)
            del values[mark:]
            values.extend(_csv_cell(name, c, n) for name, c in zip(header, row))
        n += 1
    table = np.frombuffer(values, dtype=np.float64).reshape(n, ncols) if n else np.empty((0, ncols))
    columns = {name: np.ascontiguousarray(table[:, j]) if ncols > 1 else table[:, j].copy()
               for j, name in enumerate(header)}
    del table, values
    return TripLog._adopt(meta, columns)


def write_csv(log: TripLog, path: str | os.PathLike[str]) -> None:
    """Write a trip log as CSV, atomically: meta line, header, rows (bit-exact floats)."""
    atomic_write(path, lambda fh: _encode_csv(log, fh))


def read_csv(path: str | os.PathLike[str], meta: TripMeta | Mapping[str, Any] | None = None,
             limits: Limits = DEFAULT_LIMITS) -> TripLog:
    """Read a CSV trip log (structure checked, content not validated).

    A file without the ``# liftmon.meta:`` first line is a plain table (header + rows) and needs
    ``meta``. An explicit ``meta`` takes precedence over the file's. Empty cells read as NaN.

    Raises
    ------
    TripLogError
        On missing metadata, ragged rows, a cell that is not a number (naming column and row) or
        a table beyond ``limits`` (checked while streaming).
    """
    with open(path, "rb") as fh:
        data = fh.read()
    return _decode_csv(data, meta, limits)


def _decode_text(data: bytes, what: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise TripLogError(f"{what} is not UTF-8 text: {e}") from None


# ----------------------------------------------------------------------------------------------
# JSON
# ----------------------------------------------------------------------------------------------


def _encode_json(log: TripLog, fh: IO[bytes]) -> None:
    fh.write(json.dumps(log.to_dict(), separators=(",", ":")).encode("utf-8"))


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[str] = set()
        dup = sorted({k for k, _ in pairs if k in seen or seen.add(k)})
        raise TripLogError([Problem(k, None, "key appears more than once in a JSON object") for k in dup])
    return out


def _depth(value: Any, limit: int, depth: int = 1) -> int:
    """Nesting depth of parsed JSON, stopping as soon as it passes ``limit``."""
    if depth > limit:
        return depth
    if isinstance(value, dict):
        return max((_depth(v, limit, depth + 1) for v in value.values() if isinstance(v, (dict, list))),
                   default=depth)
    if isinstance(value, list):
        return max((_depth(v, limit, depth + 1) for v in value if isinstance(v, (dict, list))), default=depth)
    return depth


def _decode_json(data: bytes, meta: TripMeta | Mapping[str, Any] | None,
                 limits: Limits = DEFAULT_LIMITS) -> TripLog:
    if len(data) > limits.max_json_bytes:
        raise TripLogError(f"JSON trip log of {len(data)} bytes; JSON is accepted up to {limits.max_json_bytes} "
                           "bytes (send larger trips as Parquet or CSV)")
    # Every value of the table but the last of each column is followed by a comma: counting them
    # (in C, no copy) bounds the table before any Python object is made.
    if data.count(b",") > limits.max_cells + limits.max_columns + 10_000:
        raise TripLogError(f"JSON holds more than {limits.max_cells} values; at most {limits.max_cells} "
                           "are accepted")
    try:
        obj = json.loads(_decode_text(data, "JSON"), object_pairs_hook=_unique_keys)
    except TripLogError:  # from _unique_keys
        raise
    except json.JSONDecodeError as e:
        raise TripLogError(f"not valid JSON: {e}") from None
    except RecursionError:
        raise TripLogError(f"JSON is nested too deeply; at most {limits.max_depth} levels are accepted") from None
    except ValueError as e:  # e.g. an integer literal beyond int_max_str_digits
        raise TripLogError(f"not valid JSON: {e}") from None
    if _depth(obj, limits.max_depth) > limits.max_depth:
        raise TripLogError(f"JSON is nested more than {limits.max_depth} levels deep")
    if isinstance(obj, Mapping) and isinstance(obj.get("columns"), Mapping):
        cols = obj["columns"]
        lengths = [len(v) for v in cols.values() if isinstance(v, list)]
        limits.check_shape(max(lengths, default=0), len(cols))
    return TripLog.from_dict(obj, meta=meta)


def write_json(log: TripLog, path: str | os.PathLike[str]) -> None:
    """Write a trip log as JSON (:meth:`TripLog.to_dict`), atomically."""
    atomic_write(path, lambda fh: _encode_json(log, fh))


def read_json(path: str | os.PathLike[str], meta: TripMeta | Mapping[str, Any] | None = None,
              limits: Limits = DEFAULT_LIMITS) -> TripLog:
    """Read a JSON trip log (structure checked, content not validated); ``null`` reads as NaN."""
    with open(path, "rb") as fh:
        return _decode_json(fh.read(), meta, limits)


# ----------------------------------------------------------------------------------------------
# Dispatch
# ----------------------------------------------------------------------------------------------

_EXTENSIONS: Mapping[str, Format] = MappingProxyType(
    {".parquet": "parquet", ".pq": "parquet", ".csv": "csv", ".json": "json"})
_ENCODERS: Mapping[str, Callable[[TripLog, IO[bytes]], None]] = MappingProxyType(
    {"parquet": _encode_parquet, "csv": _encode_csv, "json": _encode_json})


def _check_fmt(fmt: str) -> Format:
    if fmt not in _ENCODERS:
        raise TripLogError(f"fmt must be one of 'parquet', 'csv', 'json', got {fmt!r}")
    return fmt  # type: ignore[return-value]


def _fmt_from_path(path: str | os.PathLike[str]) -> Format:
    ext = Path(path).suffix.lower()
    try:
        return _EXTENSIONS[ext]
    except KeyError:
        raise TripLogError(f"cannot tell the format of {os.fspath(path)!r} from its extension "
                           f"{ext!r}; use one of {sorted(_EXTENSIONS)} or pass fmt") from None


#: A UTF-8 byte-order mark and whitespace, which may precede a JSON object or a CSV.
_LEAD = re.compile(rb"(?:\xef\xbb\xbf)?[ \t\r\n]*")


def detect_format(data: bytes) -> Format:
    """The format of raw bytes: Parquet magic, a JSON object (after an optional UTF-8 byte-order
    mark and any whitespace), otherwise CSV. The one place that decides; the readers and the
    service both use it, so what is stored as JSON is what parses as JSON."""
    if data[:4] == b"PAR1":
        return "parquet"
    start = _LEAD.match(data).end()  # no copy of the body, however much whitespace leads it
    return "json" if data[start:start + 1] == b"{" else "csv"


def read_trip_bytes(data: bytes, fmt: Format | None = None,
                    meta: TripMeta | Mapping[str, Any] | None = None,
                    limits: Limits = DEFAULT_LIMITS) -> TripLog:
    """Read a trip log from bytes (e.g. an HTTP upload body); content is not validated.

    Parameters
    ----------
    data : bytes
        The file contents.
    fmt : {"parquet", "csv", "json"}, optional
        Format; :func:`detect_format` when omitted.
    meta : TripMeta or mapping, optional
        Metadata taking precedence over the one in the data (required if the data has none).
    limits : Limits
        Bounds checked before the table is materialised (:class:`Limits`).
    """
    data = bytes(data)
    fmt = detect_format(data) if fmt is None else _check_fmt(fmt)
    if fmt == "parquet":
        return _decode_parquet(pa.BufferReader(data), meta, limits)
    if fmt == "csv":
        return _decode_csv(data, meta, limits)
    return _decode_json(data, meta, limits)


def write_trip_bytes(log: TripLog, fmt: Format) -> bytes:
    """Encode a trip log in ``fmt`` and return the bytes (the inverse of :func:`read_trip_bytes`)."""
    buf = _io.BytesIO()
    _ENCODERS[_check_fmt(fmt)](log, buf)
    return buf.getvalue()


def read_trip(path_or_bytes: str | os.PathLike[str] | bytes, fmt: Format | None = None,
              meta: TripMeta | Mapping[str, Any] | None = None, limits: Limits = DEFAULT_LIMITS) -> TripLog:
    """Read a trip log from a path (format from the extension unless ``fmt``) or from bytes.

    Only structure is checked; call :func:`validate` or use :func:`load_trip` to check content.

    Raises
    ------
    TripLogError
        If the data cannot be read as a trip log. ``OSError`` (missing file, permissions)
        propagates unchanged.
    """
    if isinstance(path_or_bytes, (bytes, bytearray, memoryview)):
        return read_trip_bytes(bytes(path_or_bytes), fmt, meta, limits)
    fmt = _fmt_from_path(path_or_bytes) if fmt is None else _check_fmt(fmt)
    reader = {"parquet": read_parquet, "csv": read_csv, "json": read_json}[fmt]
    return reader(path_or_bytes, meta, limits)


def write_trip(log: TripLog, path: str | os.PathLike[str], fmt: Format | None = None) -> None:
    """Write a trip log atomically, in the format given by ``fmt`` or the path's extension."""
    fmt = _fmt_from_path(path) if fmt is None else _check_fmt(fmt)
    atomic_write(path, lambda fh: _ENCODERS[fmt](log, fh))


def load_trip(path_or_bytes: str | os.PathLike[str] | bytes, fmt: Format | None = None,
              meta: TripMeta | Mapping[str, Any] | None = None, limits: Limits = DEFAULT_LIMITS) -> TripLog:
    """Read a trip log and validate it: :func:`read_trip` followed by :func:`validate`."""
    log = read_trip(path_or_bytes, fmt=fmt, meta=meta, limits=limits)
    validate(log, limits)
    return log
