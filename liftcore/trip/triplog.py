"""A trip log in memory: its metadata (:class:`TripMeta`, validated by pydantic), its columns
(:class:`TripLog`), and the error every reader and check raises (:class:`TripLogError`, a list of
:class:`Problem`).

Row numbers in messages are 0-based sample indices (the first data row is row 0, whatever the
file format; in a CSV written by :func:`liftcore.trip.codecs.write_csv` row ``k`` is on line ``k + 3``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Annotated, Any, Literal

import numpy as np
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
# Metadata
# ----------------------------------------------------------------------------------------------

TripId = Annotated[str, StringConstraints(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9._:-]+$")]


#: metadata (``extra``: liftmon's convention, not a field) marking a trip's load_kg as read from the
#: load-weighing device
LOAD_SOURCE_KEY = "load_source"
LOAD_SOURCE_DEVICE = "weighing-device"
LOAD_TOLERANCE_KEY = "load_tolerance_kg"  # the device's tolerance, a half-width in kg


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


def coerce_meta(meta: TripMeta | Mapping[str, Any] | str | bytes) -> TripMeta:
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
            object.__setattr__(self, "meta", coerce_meta(self.meta))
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

    __hash__ = None  # type: ignore[assignment]  # equal by value and mutable columns: unhashable, as Python's own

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
        return cls(coerce_meta(meta), columns)


def _bits_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a.view(np.uint64), b.view(np.uint64)))
