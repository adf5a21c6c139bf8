"""Trip logs as files and bytes: Parquet, CSV and JSON, read and written.

One trip of one lift is one table, one row per sample, in SI units (DESIGN.md section 4), plus
metadata (:class:`liftcore.trip.triplog.TripMeta`). This module is the single source of truth for the schema
(:data:`liftcore.trip.channels.CHANNELS`); the HTTP API, the CLI and the docs read it from here instead of repeating it.

The table travels as Parquet (preferred), CSV or JSON:

* **Parquet**: one float64 column per channel; the metadata is JSON in the Arrow schema metadata
  under the key ``liftmon.meta`` and each field carries its unit as field metadata ``unit``.
* **CSV**: first line ``# liftmon.meta: {json}``, then a header row, then one row per sample.
  Values are written with Python's shortest round-trip ``repr``, so float64 survives bit-exactly.
  A CSV without the meta line (e.g. exported by a device) is read with ``read_csv(path, meta=...)``.
* **JSON**: ``{"meta": {...}, "columns": {"t": [...], ...}}`` (the body of the HTTP API).

Reading and validating are separate steps on purpose. The readers (:func:`read_trip` and friends)
check only *structure*: the file parses, the metadata is valid, every column is a 1-D numeric
column of the same length; otherwise they raise :class:`liftcore.trip.triplog.TripLogError`. :func:`liftcore.trip.validation.validate` checks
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
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import IO, Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from liftcore.files import atomic_write
from liftcore.trip.channels import channel_spec
from liftcore.trip.triplog import Problem, TripLog, TripLogError, TripMeta, coerce_meta
from liftcore.trip.validation import DEFAULT_LIMITS, Limits, validate

#: Key of the metadata JSON in the Arrow schema metadata of a Parquet trip log.
META_KEY = "liftmon.meta"
#: First-line prefix of a CSV trip log that carries its metadata.
CSV_META_PREFIX = "# liftmon.meta:"

Format = Literal["parquet", "csv", "json"]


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
        meta = coerce_meta(meta)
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
    if meta is not None:
        meta = coerce_meta(meta)
    elif file_meta is None:
        raise TripLogError(f"CSV has no '{CSV_META_PREFIX} {{...}}' first line and no metadata was passed")
    else:
        meta = coerce_meta(file_meta)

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
        dup = sorted(k for k, n in Counter(k for k, _ in pairs).items() if n > 1)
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
    return fmt  # type: ignore[return-value]  # checked just above: one of Format's literals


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
    lead = _LEAD.match(data)
    assert lead is not None  # every part of the pattern is optional: it always matches
    start = lead.end()  # no copy of the body, however much whitespace leads it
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
