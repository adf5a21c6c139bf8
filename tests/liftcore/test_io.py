"""Tests of the trip-log schema, readers/writers and validation (liftcore.trip)."""

from __future__ import annotations

import datetime as dt
import json
import os
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from liftcore.trip import codecs as lio
from liftcore.trip.channels import CHANNELS, REQUIRED_CHANNELS, channel_spec, schema_markdown
from liftcore.trip.codecs import (
    META_KEY,
    load_trip,
    read_csv,
    read_json,
    read_parquet,
    read_trip,
    read_trip_bytes,
    write_csv,
    write_json,
    write_parquet,
    write_trip,
    write_trip_bytes,
)
from liftcore.trip.triplog import Problem, TripLog, TripLogError, TripMeta
from liftcore.trip.validation import validate

UTC = dt.timezone.utc


def make_meta(**overrides) -> TripMeta:
    fields = dict(trip_id="bench-2024.01:trip_7", start_time=dt.datetime(2024, 3, 1, 8, 30, tzinfo=UTC),
                  rate_hz=1000.0, mode="service", load_kg=10.0, installation="bench",
                  preset="test-bench", source="synthetic", extra={"seed": 1, "faults": [{"joint": 1.25}]})
    fields.update(overrides)
    return TripMeta(**fields)


def make_columns(n: int = 1000, rate_hz: float = 1000.0, *, seed: int = 0, extra: bool = True) -> dict:
    """Plausible drive signals of a short up-trip: smooth speed bump, currents follow it."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz
    w_ref = 5.0 * np.sin(np.pi * t / 2.0) ** 2  # rad/s, a 2 s speed bump from rest
    r = 0.1  # sheave radius in m
    phi = np.cumsum(w_ref) / rate_hz
    alpha = np.gradient(w_ref, t)
    i_q = 20.0 + 3.0 * alpha + rng.normal(0.0, 0.1, n)
    i_d = rng.normal(0.0, 0.05, n)
    v_q = 2.0 + 8.0 * w_ref + rng.normal(0.0, 0.2, n)
    v_d = -0.5 * w_ref * i_q / 20.0
    cols = dict(t=t, w_ref=w_ref, phi=phi, alpha=alpha, i_q=i_q, i_d=i_d, v_q=v_q, v_d=v_d)
    if extra:
        z = 0.4 + r * phi
        cols.update(a_cabin=r * alpha, z_cabin=z, f_rope_cabin=3000.0 + 50 * alpha,
                    f_support=9000.0 + rng.normal(0, 5, n), true_f_fric_cabin=15 + np.sin(z),
                    true_f_fric_cw=8.0 + 0 * t, true_z_cabin=z, true_v_cabin=r * w_ref,
                    true_custom_thing=np.cos(t), est_f_fric_cabin=14 + np.sin(z))
    return cols


def make_log(n: int = 1000, rate_hz: float = 1000.0, *, extra: bool = True, **meta) -> TripLog:
    return TripLog(make_meta(rate_hz=rate_hz, **meta), make_columns(n, rate_hz, extra=extra))


def with_column(log: TripLog, name: str, values=None, **edits) -> TripLog:
    """Copy of ``log`` with column ``name`` replaced, or with single rows edited (``at=(row, value)``)."""
    cols = {k: np.array(v) for k, v in log.columns.items()}
    if values is not None:
        cols[name] = values
    for row, value in edits.get("at", []):
        cols[name][row] = value
    return TripLog(log.meta, cols)


def without(log: TripLog, *names: str) -> TripLog:
    return TripLog(log.meta, {k: v for k, v in log.columns.items() if k not in names})


def assert_bit_identical(a: TripLog, b: TripLog) -> None:
    assert a.meta == b.meta
    assert list(a.columns) == list(b.columns)
    for name in a.columns:
        assert b[name].dtype == np.float64
        np.testing.assert_array_equal(a[name].view(np.uint64), b[name].view(np.uint64), err_msg=name)
    assert a == b


# -- schema -------------------------------------------------------------------------------------


def test_schema_lists_design_channels_with_units():
    assert REQUIRED_CHANNELS == ("t", "w_ref", "phi", "alpha", "i_q", "i_d", "v_q", "v_d")
    units = {n: c.unit for n, c in CHANNELS.items()}
    assert units["alpha"] == "rad/s^2" and units["i_q"] == "A" and units["v_d"] == "V"
    for name in ("a_cabin", "z_cabin", "f_rope_cabin", "f_support"):
        assert not CHANNELS[name].required and CHANNELS[name].kind == "commissioning"
    for name in ("true_f_fric_cabin", "true_f_fric_cw", "true_f_rope_cabin", "true_f_rope_cw",
                 "true_z_cabin", "true_v_cabin", "true_z_cw"):
        assert CHANNELS[name].kind == "truth"
    assert CHANNELS["true_z_cw"].unit == "m" and CHANNELS["true_f_rope_cw"].unit == "N"


def test_channel_spec_allows_prefixed_columns_only():
    assert channel_spec("i_q") is CHANNELS["i_q"]
    assert channel_spec("true_anything").kind == "truth"
    assert channel_spec("est_f_fric_cabin").kind == "estimate"
    assert channel_spec("foo") is None
    assert channel_spec("true_") is None


def test_schema_markdown_mentions_every_channel():
    md = schema_markdown()
    for name in CHANNELS:
        assert f"`{name}`" in md


# -- metadata -----------------------------------------------------------------------------------


@pytest.mark.parametrize("trip_id", ["", "a b", "trip/1", "x" * 129, "tr\u00efp"])
def test_meta_rejects_bad_trip_id(trip_id):
    with pytest.raises(ValidationError, match="trip_id"):
        make_meta(trip_id=trip_id)


def test_meta_rejects_naive_datetime():
    with pytest.raises(ValidationError, match="timezone"):
        make_meta(start_time=dt.datetime(2024, 3, 1, 8, 30))


@pytest.mark.parametrize("field, value", [("rate_hz", 0.0), ("rate_hz", float("inf")),
                                          ("load_kg", -1.0), ("mode", "maintenance"),
                                          ("source", "simulator"), ("colour", "red")])
def test_meta_rejects_bad_fields(field, value):
    with pytest.raises(ValidationError, match=field):
        make_meta(**{field: value})


def test_meta_extra_is_plain_json():
    meta = make_meta(extra={"offset": (0.01, -0.02), "seed": np.int64(3), "w": np.array([1.0, 2.0]),
                            "nested": {"f": np.float32(0.5)}})
    assert meta.extra == {"offset": [0.01, -0.02], "seed": 3, "w": [1.0, 2.0], "nested": {"f": 0.5}}
    assert TripMeta.model_validate_json(meta.model_dump_json()) == meta
    with pytest.raises(ValidationError, match=r"extra.nested.x\[1\] is nan, which JSON cannot represent"):
        make_meta(extra={"nested": {"x": [1.0, float("nan")]}})


def test_meta_is_frozen_and_defaults():
    meta = TripMeta(trip_id="t1", start_time=dt.datetime(2024, 1, 1, tzinfo=UTC), rate_hz=500,
                    mode="commissioning")
    assert meta.source == "device" and meta.extra == {} and meta.load_kg is None
    with pytest.raises(ValidationError):
        meta.rate_hz = 1.0


def test_bad_meta_in_a_file_is_a_trip_log_error(tmp_path):
    body = make_log(50).to_dict()
    body["meta"]["start_time"] = "2024-03-01T08:30:00"
    body["meta"]["trip_id"] = "no spaces please"
    path = tmp_path / "trip.json"
    path.write_text(json.dumps(body))
    with pytest.raises(TripLogError) as err:
        read_json(path)
    text = str(err.value)
    assert "metadata field 'start_time': Input should have timezone info" in text
    assert "metadata field 'trip_id'" in text
    assert len(err.value.problems) == 2


# -- the TripLog container ----------------------------------------------------------------------


def test_triplog_helpers():
    log = make_log(100)
    assert log.n_rows == 100
    assert log.has("i_q") and "i_q" in log and not log.has("nope")
    assert log["t"].dtype == np.float64
    with pytest.raises(KeyError, match="no channel 'nope'"):
        log["nope"]
    with pytest.raises(ValueError, match="read-only"):
        log["t"][0] = 1.0
    added = log.with_columns({"est_x": np.zeros(100)})
    assert added.has("est_x") and not log.has("est_x")


def test_triplog_rejects_unequal_lengths_and_non_numeric():
    meta = make_meta()
    with pytest.raises(TripLogError, match="channel 'phi': column has 3 rows but 't' has 4"):
        TripLog(meta, {"t": [0, 1, 2, 3], "phi": [0, 1, 2]})
    with pytest.raises(TripLogError, match="channel 'i_q' row 1: value 'x' is not a number"):
        TripLog(meta, {"t": [0, 1], "i_q": [1.0, "x"]})
    with pytest.raises(TripLogError, match="channel 'i_q' row 0: value True is not a number"):
        TripLog(meta, {"t": [0, 1], "i_q": [True, 1.0]})
    with pytest.raises(TripLogError, match="channel 'i_q': column has string values"):
        TripLog(meta, {"t": [0, 1], "i_q": np.array(["a", "b"])})
    with pytest.raises(TripLogError, match="channel 'i_q': column must be 1-D"):
        TripLog(meta, {"t": [0, 1], "i_q": np.zeros((2, 2))})


def test_dict_round_trip_and_null_is_nan():
    log = make_log(20)
    assert TripLog.from_dict(json.loads(json.dumps(log.to_dict()))) == log
    body = log.to_dict()
    body["columns"]["i_q"][3] = None
    back = TripLog.from_dict(body)
    assert np.isnan(back["i_q"][3])
    with pytest.raises(TripLogError, match="channel 'i_q' row 3: value is NaN"):
        validate(back)


def test_from_dict_structure_errors():
    with pytest.raises(TripLogError, match="no 'meta' object"):
        TripLog.from_dict({"columns": {}})
    with pytest.raises(TripLogError, match="'columns' object"):
        TripLog.from_dict({"meta": make_meta().model_dump(mode="json")})
    with pytest.raises(TripLogError, match="unexpected top-level keys"):
        TripLog.from_dict({"meta": {}, "columns": {}, "data": []})


# -- round trips --------------------------------------------------------------------------------


@pytest.mark.parametrize("ext", ["parquet", "csv", "json"])
def test_round_trip_is_bit_exact(tmp_path, ext):
    log = make_log(3000)
    # Values that a careless float formatter would not survive.
    log = with_column(log, "est_f_fric_cabin", at=[(0, 0.1 + 0.2), (1, 5e-324), (2, -0.0),
                                                  (3, 1.7976931348623157e308), (4, np.pi * 1e-300)])
    path = tmp_path / f"trip.{ext}"
    write_trip(log, path)
    back = read_trip(path)
    assert_bit_identical(log, back)
    validate(back)
    assert os.listdir(tmp_path) == [path.name]


@pytest.mark.parametrize("writer, reader", [(write_parquet, read_parquet), (write_csv, read_csv),
                                            (write_json, read_json)])
def test_format_specific_functions(tmp_path, writer, reader):
    log = make_log(200, extra=False)
    path = tmp_path / "trip.dat"
    writer(log, path)
    assert_bit_identical(log, reader(path))


def test_parquet_keeps_meta_in_schema_metadata_and_units(tmp_path):
    log = make_log(100)
    path = tmp_path / "trip.parquet"
    write_parquet(log, path)
    schema = pq.read_schema(path)
    assert TripMeta.model_validate_json(schema.metadata[b"liftmon.meta"]) == log.meta
    assert schema.field("i_q").metadata == {b"unit": b"A"}


def test_csv_layout_and_plain_csv_with_explicit_meta(tmp_path):
    log = make_log(10, extra=False)
    path = tmp_path / "trip.csv"
    write_csv(log, path)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("# liftmon.meta: {")
    assert TripMeta.model_validate_json(lines[0].split(":", 1)[1]) == log.meta
    assert lines[1] == ",".join(log.columns)
    assert len(lines) == 12
    plain = tmp_path / "device.csv"
    plain.write_text("\n".join(lines[1:]) + "\n")
    with pytest.raises(TripLogError, match="no '# liftmon.meta: \\{...\\}' first line"):
        read_csv(plain)
    assert_bit_identical(log, read_csv(plain, meta=log.meta))
    # A mapping works too (e.g. form fields of an upload).
    assert read_csv(plain, meta=log.meta.model_dump(mode="json")) == log


def test_csv_meta_with_unicode_line_separator(tmp_path):
    # str.splitlines() treats U+2028 as a line break; the CSV reader must not.
    log = TripLog(make_meta(installation="Tower A\u2028lift 3", extra={"note": "\x0c\x1c\u2029"}),
                  make_columns(20))
    path = tmp_path / "trip.csv"
    write_csv(log, path)
    assert read_csv(path) == log


def test_explicit_meta_takes_precedence(tmp_path):
    log = make_log(10)
    path = tmp_path / "trip.parquet"
    write_parquet(log, path)
    other = make_meta(trip_id="other")
    assert read_parquet(path, meta=other).meta == other


@pytest.mark.parametrize("fmt", ["parquet", "csv", "json"])
def test_bytes_round_trip_and_sniffing(fmt):
    log = make_log(100)
    data = write_trip_bytes(log, fmt)
    assert read_trip_bytes(data, fmt) == log
    assert read_trip_bytes(data) == log  # format guessed from the content
    assert read_trip(data) == log


def test_unknown_extension_and_format(tmp_path):
    with pytest.raises(TripLogError, match="extension '.txt'"):
        write_trip(make_log(10), tmp_path / "trip.txt")
    with pytest.raises(TripLogError, match="fmt must be one of"):
        read_trip_bytes(b"", "xlsx")
    assert os.listdir(tmp_path) == []


# -- readers reject unreadable input by name ----------------------------------------------------


def test_csv_string_cell_names_column_and_row(tmp_path):
    path = tmp_path / "trip.csv"
    log = make_log(30, extra=False)
    write_csv(log, path)
    lines = path.read_text().splitlines()
    cells = lines[2 + 17].split(",")
    cells[list(log.columns).index("i_q")] = "12.5A"
    lines[2 + 17] = ",".join(cells)
    path.write_text("\n".join(lines))
    with pytest.raises(TripLogError, match=r"channel 'i_q' row 17: cannot parse '12.5A' as a number"):
        read_csv(path)


def test_csv_ragged_row_and_empty_cell(tmp_path):
    meta = make_meta()
    with pytest.raises(TripLogError, match="row 1: has 1 fields, the header has 2"):
        read_trip_bytes(b"t,phi\n0,1\n0.001\n", "csv", meta=meta)
    log = read_trip_bytes(b"t,phi\n0,1\n0.001,\n", "csv", meta=meta)
    assert np.isnan(log["phi"][1])


def test_parquet_string_column_names_column(tmp_path):
    import pyarrow as pa

    table = pa.table({"t": [0.0, 0.001], "i_q": ["1", "2"]})
    table = table.replace_schema_metadata({"liftmon.meta": make_meta().model_dump_json()})
    path = tmp_path / "trip.parquet"
    pq.write_table(table, path)
    with pytest.raises(TripLogError, match="channel 'i_q': column has Arrow type string"):
        read_parquet(path)


def test_parquet_nulls_and_ints_are_read_as_float(tmp_path):
    import pyarrow as pa

    table = pa.table({"t": pa.array([0, 1], pa.int32()), "i_q": pa.array([1.5, None])})
    table = table.replace_schema_metadata({"liftmon.meta": make_meta().model_dump_json()})
    path = tmp_path / "trip.parquet"
    pq.write_table(table, path)
    log = read_parquet(path)
    assert log["t"].dtype == np.float64 and np.isnan(log["i_q"][1])


def test_garbage_files_are_trip_log_errors(tmp_path):
    for ext, junk in (("parquet", b"PAR1 not really"), ("json", b"{nope"), ("csv", b"\xff\xfe\x00")):
        path = tmp_path / f"junk.{ext}"
        path.write_bytes(junk)
        with pytest.raises(TripLogError):
            read_trip(path)
    with pytest.raises(TripLogError, match="no 'liftmon.meta' schema metadata"):
        import pyarrow as pa

        pq.write_table(pa.table({"t": [0.0]}), tmp_path / "nometa.parquet")
        read_parquet(tmp_path / "nometa.parquet")


def test_missing_file_is_an_os_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_trip(tmp_path / "absent.parquet")


# -- validation: every bad-input case is named by channel and row -------------------------------


def test_valid_logs_pass():
    validate(make_log(1000))
    validate(make_log(500, rate_hz=250.0, extra=False))


def test_missing_required_channel():
    with pytest.raises(TripLogError, match="^missing required channel 'alpha'$") as err:
        validate(without(make_log(100), "alpha"))
    assert err.value.problems == (Problem("alpha", None, "missing required channel 'alpha'"),)


def test_unknown_channel():
    log = make_log(100).with_columns({"foo": np.zeros(100)})
    with pytest.raises(TripLogError, match="unknown channel 'foo'"):
        validate(log)


def test_too_few_rows():
    with pytest.raises(TripLogError, match="trip log has 1 row; at least 2 are needed"):
        validate(TripLog(make_meta(), {k: v[:1] for k, v in make_log(10).columns.items()}))
    with pytest.raises(TripLogError, match="trip log has 0 rows"):
        validate(TripLog(make_meta(), {}))


def test_nan_names_channel_and_first_row():
    log = with_column(make_log(100), "i_q", at=[(17, np.nan), (40, np.nan)])
    with pytest.raises(TripLogError, match=r"^channel 'i_q' row 17: value is NaN$"):
        validate(log)


@pytest.mark.parametrize("value, label", [(np.inf, "inf"), (-np.inf, "-inf")])
def test_inf_names_channel_and_row(value, label):
    log = with_column(make_log(100), "v_q", at=[(5, value)])
    with pytest.raises(TripLogError, match=rf"^channel 'v_q' row 5: value is {label}$"):
        validate(log)


def test_non_monotonic_time():
    log = make_log(100)
    t = np.array(log["t"])
    t[42] = t[41]
    with pytest.raises(TripLogError, match=r"channel 't' row 42: time is not strictly increasing"):
        validate(with_column(log, "t", t))
    t = np.array(log["t"])
    t[60], t[61] = t[61], t[60]
    with pytest.raises(TripLogError, match=r"channel 't' row 61: time is not strictly increasing"):
        validate(with_column(log, "t", t))


def test_rate_mismatch():
    log = TripLog(make_meta(rate_hz=1000.0), make_columns(200, rate_hz=500.0))
    with pytest.raises(TripLogError, match=r"^channel 't': sampling rate 500\.0 Hz does not match "
                                           r"metadata rate_hz 1000\.0"):
        validate(log)
    # Within 1 % is accepted (device clocks are not exact).
    validate(TripLog(make_meta(rate_hz=1000.0), make_columns(200, rate_hz=1005.0)))
    with pytest.raises(TripLogError, match="sampling rate 1020.0 Hz"):
        validate(TripLog(make_meta(rate_hz=1000.0), make_columns(200, rate_hz=1020.0)))


def test_gap():
    log = make_log(200)
    t = np.array(log["t"])
    t[120:] += 0.004  # 4 samples lost before row 120
    with pytest.raises(TripLogError, match=r"^channel 't' row 120: gap of 0\.005 s before this row"):
        validate(with_column(log, "t", t))
    t = np.array(log["t"])
    t[120:] += 0.0004  # jitter of 1.4 sampling intervals is not a gap
    validate(with_column(log, "t", t))


@pytest.mark.parametrize("name, scale, offset, pattern", [
    ("z_cabin", 1000.0, 0.0, r"value \S+ m is outside the plausible range \[-10, 1000\] m; "
                             r"check units: .*suggests mm instead of m$"),
    ("i_q", 1000.0, 0.0, r"value \S+ A is outside the plausible range \[-5000, 5000\] A; .*mA instead of A$"),
    ("v_q", 1000.0, 0.0, r"\[-5000, 5000\] V; .*mV instead of V$"),
    ("w_ref", 1000.0, 0.0, r"\[-200, 200\] rad/s; .*mrad/s"),
    ("a_cabin", 1000.0, 0.0, r"\[-100, 100\] m/s\^2; .*mm/s\^2"),
    ("f_support", 1000.0, 5e4, r"\[-1e\+07, 1e\+07\] N; .*mN instead of N$"),  # mid-rise support force in mN
    ("true_v_cabin", 1000.0, 0.0, r"\[-20, 20\] m/s; .*mm/s"),
])
def test_implausible_units(name, scale, offset, pattern):
    log = make_log(3000)
    values = (np.array(log[name]) + offset) * scale
    lo, hi = CHANNELS[name].plausible
    bad = (values < lo) | (values > hi)
    assert bad.any()
    row = int(np.argmax(bad))
    with pytest.raises(TripLogError, match=rf"^channel '{name}' row {row}: .*{pattern}"):
        validate(with_column(log, name, values))


def test_small_unit_mistakes_are_not_detectable_by_range():
    # Documented limitation: kN instead of N makes values smaller and stays "plausible".
    log = make_log(100)
    validate(with_column(log, "f_rope_cabin", np.array(log["f_rope_cabin"]) / 1000))


def test_epoch_timestamps_are_implausible():
    log = make_log(100)
    t = np.array(log["t"]) + 1.7e9
    with pytest.raises(TripLogError, match=r"channel 't' row 0: value 1700000000\.0 s is outside"):
        validate(with_column(log, "t", t))


def test_every_problem_is_reported_at_once():
    log = make_log(100)
    log = with_column(log, "i_q", at=[(3, np.nan), (9, np.inf)])
    log = with_column(log, "z_cabin", at=[(0, 2500.0)])  # mm
    log = without(log, "alpha", "v_d").with_columns({"foo": np.zeros(100)})
    with pytest.raises(TripLogError) as err:
        validate(log)
    got = {(p.channel, p.row) for p in err.value.problems}
    assert got == {("alpha", None), ("v_d", None), ("foo", None), ("i_q", 3), ("i_q", 9), ("z_cabin", 0)}
    lines = str(err.value).splitlines()
    assert len(lines) == 6 and "channel 'i_q' row 9: value is inf" in lines


def test_load_trip_reads_and_validates(tmp_path):
    good, bad = tmp_path / "good.parquet", tmp_path / "bad.parquet"
    write_trip(make_log(100), good)
    write_trip(with_column(make_log(100), "phi", at=[(7, np.nan)]), bad)
    assert load_trip(good) == read_trip(good)
    read_trip(bad)  # reading alone does not validate
    with pytest.raises(TripLogError, match="channel 'phi' row 7: value is NaN"):
        load_trip(bad)


# -- atomic writes ------------------------------------------------------------------------------


class Boom(RuntimeError):
    pass


def _half_then_boom(log, fh):
    fh.write(b"partial data that must never be visible" * 100)
    raise Boom("disk on fire")


@pytest.mark.parametrize("fmt", ["parquet", "csv", "json"])
def test_failed_write_leaves_nothing_behind(tmp_path, monkeypatch, fmt):
    # write_<fmt> calls the encoder by name, write_trip through the _ENCODERS table: patch both.
    monkeypatch.setattr(lio, f"_encode_{fmt}", _half_then_boom)
    monkeypatch.setattr(lio, "_ENCODERS", {**lio._ENCODERS, fmt: _half_then_boom})
    path = tmp_path / f"trip.{fmt}"
    with pytest.raises(Boom):
        write_trip(make_log(100), path)
    with pytest.raises(Boom):
        {"parquet": write_parquet, "csv": write_csv, "json": write_json}[fmt](make_log(100), path)
    assert list(tmp_path.iterdir()) == []


def test_failed_write_mid_stream_keeps_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "trip.csv"
    old = make_log(50)
    write_csv(old, path)
    before = path.read_bytes()

    real_lines = lio._csv_lines

    def lines_then_fail(log):
        gen = real_lines(log)
        yield next(gen)
        yield next(gen)
        raise Boom("killed mid-way")

    monkeypatch.setattr(lio, "_csv_lines", lines_then_fail)
    with pytest.raises(Boom):
        write_csv(make_log(500), path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["trip.csv"]


def test_failed_fsync_leaves_nothing_behind(tmp_path, monkeypatch):
    def no_fsync(fd):
        raise OSError("fsync failed")

    monkeypatch.setattr(lio.os, "fsync", no_fsync)
    with pytest.raises(OSError, match="fsync failed"):
        write_parquet(make_log(100), tmp_path / "trip.parquet")
    assert list(tmp_path.iterdir()) == []


def test_failed_parquet_writer_leaves_nothing_behind(tmp_path, monkeypatch):
    real = pq.write_table

    def write_half(table, where, **kw):
        real(table.slice(0, 10), where, **kw)
        raise Boom("arrow crashed")

    monkeypatch.setattr(lio.pq, "write_table", write_half)
    with pytest.raises(Boom):
        write_parquet(make_log(100), tmp_path / "trip.parquet")
    assert list(tmp_path.iterdir()) == []


# -- property: any float64 values and any valid meta survive every format -----------------------

_names = st.lists(st.sampled_from(sorted(CHANNELS) + ["est_a", "true_b", "foo", 'odd,"name"']), min_size=1,
                  max_size=6, unique=True)
_ids = st.text(alphabet="ABCxyz019._:-", min_size=1, max_size=128)
_json = st.recursive(st.none() | st.booleans() | st.integers(-10**6, 10**6) |
                     st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=8),
                     lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                                  max_size=3),
                     max_leaves=8)


@st.composite
def trip_logs(draw):
    names = draw(_names)
    n = draw(st.integers(0, 30))
    floats = st.floats(width=64, allow_nan=True, allow_infinity=True)
    cols = {name: np.array(draw(st.lists(floats, min_size=n, max_size=n)), dtype=np.float64)
            for name in names}
    start = draw(st.datetimes(min_value=dt.datetime(1990, 1, 1), max_value=dt.datetime(2100, 1, 1),
                              timezones=st.sampled_from([UTC, dt.timezone(dt.timedelta(hours=-5, minutes=-30))])))
    meta = TripMeta(trip_id=draw(_ids), start_time=start,
                    rate_hz=draw(st.floats(min_value=1e-3, max_value=1e6)),
                    mode=draw(st.sampled_from(["service", "commissioning"])),
                    load_kg=draw(st.none() | st.floats(min_value=0, max_value=1e4)),
                    installation=draw(st.none() | st.text(max_size=20)),
                    source=draw(st.sampled_from(["device", "synthetic"])),
                    extra=draw(st.dictionaries(st.text(max_size=6), _json, max_size=3)))
    return TripLog(meta, cols)


def _same_bits_or_nan(a: np.ndarray, b: np.ndarray) -> bool:
    # NaN payloads are not promised to survive text formats; every other bit pattern is.
    nan = np.isnan(a)
    return bool(np.array_equal(nan, np.isnan(b)) and
                np.array_equal(a[~nan].view(np.uint64), b[~nan].view(np.uint64)))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(log=trip_logs(), fmt=st.sampled_from(["parquet", "csv", "json"]))
def test_round_trip_property(log, fmt):
    back = read_trip_bytes(write_trip_bytes(log, fmt), fmt)
    assert back.meta == log.meta
    assert list(back.columns) == list(log.columns)
    assert back.n_rows == log.n_rows
    for name in log.columns:
        assert _same_bits_or_nan(log[name], back[name]), name


@settings(max_examples=15, deadline=None)
@given(n=st.integers(2, 400), rate=st.sampled_from([100.0, 250.0, 1000.0, 2000.0]),
       fmt=st.sampled_from(["parquet", "csv", "json"]))
def test_valid_synthetic_logs_stay_valid_through_files(n, rate, fmt, tmp_path_factory):
    log = TripLog(make_meta(rate_hz=rate), make_columns(n, rate))
    path = Path(tmp_path_factory.mktemp("rt")) / f"trip.{fmt}"
    write_trip(log, path)
    assert load_trip(path) == log


# ----------------------------------------------------------------------------------------------
# Bounded readers (issue 14): limits checked before the table is materialised
# ----------------------------------------------------------------------------------------------

import pyarrow as pa  # noqa: E402

from liftcore.trip.codecs import detect_format  # noqa: E402
from liftcore.trip.validation import DEFAULT_LIMITS, Limits  # noqa: E402


def _csv_with_cell(cell: str, n: int = 50) -> bytes:
    lines = write_trip_bytes(make_log(n, extra=False), "csv").decode().split("\n")
    head, rows = lines[:2], [r for r in lines[2:] if r]
    row = rows[7].split(",")
    row[3] = cell
    rows[7] = ",".join(row)
    return "\n".join(head + rows).encode() + b"\n"


def test_csv_long_cell_is_rejected_naming_column_and_row():
    # the 131,000-character zero-padded number that used to cost ~2 GB through numpy str arrays
    with pytest.raises(TripLogError) as err:
        read_trip_bytes(_csv_with_cell("0" * 131_000 + "1.5"), "csv")
    assert "longer than 8192 characters" in str(err.value)
    small = Limits(max_cell_chars=30)
    with pytest.raises(TripLogError) as err:
        read_trip_bytes(_csv_with_cell("0" * 40 + "1.5"), "csv", limits=small)
    (p,) = err.value.problems
    assert (p.channel, p.row) == ("alpha", 7) and "43 characters" in p.message


def test_csv_field_beyond_the_csv_modules_limit_is_a_trip_log_error():
    body = _csv_with_cell('"' + "9" * (200 * 1024) + '"')
    with pytest.raises(TripLogError, match="longer than 8192 characters"):
        read_trip_bytes(body, "csv")
    with pytest.raises(TripLogError, match=r"field larger than field limit \(131072\)"):  # was a 500
        read_trip_bytes(body, "csv", limits=Limits(max_line_chars=10**6, max_cell_chars=10**6))


def test_csv_rows_and_values_limits_stop_the_stream():
    body = write_trip_bytes(make_log(2000, extra=False), "csv")
    with pytest.raises(TripLogError, match="1001 rows; at most 1000"):
        read_trip_bytes(body, "csv", limits=Limits(max_rows=1000))
    with pytest.raises(TripLogError, match="values; at most 8000"):
        read_trip_bytes(body, "csv", limits=Limits(max_cells=8000))
    assert read_trip_bytes(body, "csv", limits=Limits(max_rows=2000, max_cells=16_000)).n_rows == 2000


def test_csv_empty_and_bad_cells_keep_their_meaning():
    log = make_log(20, extra=False)
    body = _csv_with_cell("  ")
    assert np.isnan(read_trip_bytes(body, "csv")["alpha"][7])
    with pytest.raises(TripLogError) as err:
        read_trip_bytes(_csv_with_cell("abc"), "csv")
    assert (err.value.problems[0].channel, err.value.problems[0].row) == ("alpha", 7)
    assert read_trip_bytes(write_trip_bytes(log, "csv"), "csv") == log


def _parquet(table: pa.Table, meta: TripMeta | None = None, **kw) -> bytes:
    meta = meta or make_meta()
    table = table.replace_schema_metadata({META_KEY: meta.model_dump_json()})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, **kw)
    return sink.getvalue().to_pybytes()


def test_parquet_limits_are_checked_from_the_footer():
    n = 3_000_000  # constant: compresses to a few kB, would decode to 24 MB
    body = _parquet(pa.table({"t": pa.array(np.zeros(n))}), compression="zstd")
    assert len(body) < 100_000
    with pytest.raises(TripLogError, match=f"{n} rows; at most 1000000"):
        read_trip_bytes(body)
    # a column of (highly compressible) strings is refused by its footer type, not decoded
    strings = pa.table({"t": pa.array(["x" * 100_000] * 50)})
    with pytest.raises(TripLogError) as err:
        read_trip_bytes(_parquet(strings, compression="zstd"))
    assert err.value.problems[0].channel == "t" and "Arrow type string" in str(err.value)
    nested = pa.table({"t": pa.array([[1.0, 2.0]] * 10)})
    with pytest.raises(TripLogError, match="expected numbers"):
        read_trip_bytes(_parquet(nested))


def test_parquet_is_read_row_group_by_row_group():
    log = make_log(5000, extra=False)
    table = pa.table(dict(log.columns))
    body = _parquet(table, log.meta, row_group_size=1000)
    assert pq.ParquetFile(pa.BufferReader(body)).metadata.num_row_groups == 5
    assert read_trip_bytes(body) == log
    dictionary = _parquet(table.cast(pa.schema([pa.field(n, pa.float64()) for n in table.column_names])),
                          log.meta, use_dictionary=True)
    assert read_trip_bytes(dictionary) == log


def test_json_nesting_size_duplicates_and_huge_integers():
    deep = b'{"meta": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    with pytest.raises(TripLogError, match="nested"):
        read_trip_bytes(deep, "json")
    extra_deep = json.dumps({"meta": {**make_meta().model_dump(mode="json"),
                                      "extra": {"x": json.loads("[" * 40 + "]" * 40)}},
                             "columns": {}}).encode()
    with pytest.raises(TripLogError, match="more than 32 levels"):
        read_trip_bytes(extra_deep, "json")
    dup = b'{"meta": {}, "columns": {"t": [0, 1], "t": [2, 3]}}'
    with pytest.raises(TripLogError) as err:
        read_trip_bytes(dup, "json")
    assert err.value.problems[0].channel == "t" and "more than once" in str(err.value)
    huge = b'{"meta": {}, "columns": {"t": [1' + b"0" * 5000 + b']}}'
    with pytest.raises(TripLogError, match="not valid JSON"):
        read_trip_bytes(huge, "json")
    with pytest.raises(TripLogError, match="values; at most 1000"):
        read_trip_bytes(write_trip_bytes(make_log(2000, extra=False), "json"), limits=Limits(max_cells=1000))
    with pytest.raises(TripLogError, match="send larger trips as Parquet or CSV"):
        read_trip_bytes(b" " * 100 + b"{}", "json", limits=Limits(max_json_bytes=50))


@pytest.mark.parametrize("lead", [b"", b"\xef\xbb\xbf", b"   \n", b"\xef\xbb\xbf" + b" " * 200 + b"\r\n\t"])
def test_detect_format_strips_bom_and_whitespace(lead):
    log = make_log(30, extra=False)
    body = lead + write_trip_bytes(log, "json")
    assert detect_format(body) == "json"
    assert read_trip_bytes(body) == log  # and the reader agrees with it
    assert detect_format(lead + b"t,phi\n") == "csv"
    assert detect_format(write_trip_bytes(log, "parquet")) == "parquet"


def test_validate_refuses_trips_longer_than_the_duration_limit():
    log = make_log(2000, rate_hz=1000.0, extra=False)  # 2 s
    validate(log)
    with pytest.raises(TripLogError) as err:
        validate(log, Limits(max_duration_s=1.5))
    assert err.value.problems[-1].channel == "t" and "at most 1.5 s" in str(err.value)
    assert DEFAULT_LIMITS.max_duration_s == 3600.0
