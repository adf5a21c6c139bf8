"""The published JSON Schema of the trip-log format (docs/trip-log.schema.json): current with
liftcore.trip, valid for the demo's trip files, and rejecting the bad inputs of test_io that a schema can
express (what it cannot, liftcore.trip.validation.validate checks; the cases are listed in the schema's description)."""

from __future__ import annotations

import datetime as dt
import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from liftcore.trip.channels import CHANNELS, REQUIRED_CHANNELS
from liftcore.trip.codecs import load_trip, write_trip
from liftcore.trip.schema import SCHEMA_VERSION, UNIT_PATTERN, schema_text, trip_log_json_schema
from liftcore.trip.triplog import TripLog, TripLogError
from liftcore.trip.validation import validate
from tests.liftcore.test_io import make_log, with_column, without

PUBLISHED = Path(__file__).resolve().parents[2] / "docs" / "trip-log.schema.json"
VALIDATOR = jsonschema.Draft202012Validator(trip_log_json_schema())


def as_json(log: TripLog) -> dict:
    """The file a strict JSON producer writes: NaN as null (which the reader reads back as NaN)."""
    d = json.loads(json.dumps(log.to_dict()))
    d["columns"] = {k: [None if isinstance(x, float) and math.isnan(x) else x for x in v]
                    for k, v in d["columns"].items()}
    return d


def errors(doc: dict) -> list[str]:
    return [e.message for e in VALIDATOR.iter_errors(doc)]


def test_the_published_schema_is_current_and_valid():
    assert PUBLISHED.read_text() == schema_text(), "run: liftmon schema -o docs/trip-log.schema.json"
    schema = json.loads(PUBLISHED.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["$id"].endswith(f"/v{SCHEMA_VERSION}.json")
    cols = schema["properties"]["columns"]
    assert cols["required"] == list(REQUIRED_CHANNELS)
    assert {n: c["x-unit"] for n, c in cols["properties"].items()} == {n: c.unit for n, c in CHANNELS.items()}


def test_units_are_in_one_notation():
    for c in CHANNELS.values():
        assert UNIT_PATTERN.match(c.unit), c
    for bad in ("m/s²", "m s^-2", "m/s/s", "rad/s**2", ""):
        assert not UNIT_PATTERN.match(bad), bad


@pytest.fixture(scope="module")
def demo_logs():
    """Trips as the demo generates them (app.demo.seed_demo): a full test-bench ride in service mode with
    a misaligned joint, and a commissioning log with ground truth of part of a mid-rise ride."""
    from liftcore.physics import params, rails, sensors, twin

    bench = params.preset("test-bench")
    faults = [rails.parse_fault("joint:1.25:1.0")]
    res = twin.simulate_trip(bench, bench.motion.lowest + 0.05, bench.motion.highest - 0.05, faults=faults,
                             rate_hz=500.0)
    service = sensors.trip_log(res, trip_id="demo-bench-joint-1.25-0000", mode="service", faults=faults, seed=0,
                               start_time=dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc), installation="demo")
    mid = params.preset("mid-rise")
    res = twin.simulate_trip(mid, 9.0, 11.0, rate_hz=200.0)
    commissioning = sensors.trip_log(res, trip_id="demo-midrise-0001", mode="commissioning", seed=1)
    return service, commissioning


def test_demo_trip_files_are_valid(demo_logs, tmp_path):
    for log in demo_logs:
        validate(log)
        path = tmp_path / f"{log.meta.trip_id}.json"
        write_trip(log, path)
        assert errors(json.loads(path.read_text())) == []
    assert errors(as_json(make_log(200))) == []
    assert errors(as_json(make_log(200, extra=False))) == []


def _meta_edit(key, value):
    def edit(d):
        d["meta"][key] = value
        return d
    return edit


# the unit cases of test_io.test_implausible_units, on its 3 s log
@pytest.mark.parametrize("case, make", [
    ("missing required channel", lambda: as_json(without(make_log(100), "alpha"))),
    ("unknown channel", lambda: as_json(make_log(100).with_columns({"foo": np.zeros(100)}))),
    ("one row", lambda: as_json(TripLog(make_log(10).meta, {k: v[:1] for k, v in make_log(10).columns.items()}))),
    ("NaN", lambda: as_json(with_column(make_log(100), "i_q", at=[(17, np.nan)]))),
    ("z_cabin in mm", lambda: as_json(with_column(make_log(3000), "z_cabin", np.array(make_log(3000)["z_cabin"]) * 1000))),
    ("i_q in mA", lambda: as_json(with_column(make_log(3000), "i_q", np.array(make_log(3000)["i_q"]) * 1000))),
    ("v_q in mV", lambda: as_json(with_column(make_log(3000), "v_q", np.array(make_log(3000)["v_q"]) * 1000))),
    ("w_ref in mrad/s", lambda: as_json(with_column(make_log(3000), "w_ref", np.array(make_log(3000)["w_ref"]) * 1000))),
    ("epoch timestamps", lambda: as_json(with_column(make_log(100), "t", np.array(make_log(100)["t"]) + 1.7e9))),
    ("trip_id with a space", lambda: _meta_edit("trip_id", "a b")(as_json(make_log(10)))),
    ("trip_id with a slash", lambda: _meta_edit("trip_id", "trip/1")(as_json(make_log(10)))),
    ("trip_id too long", lambda: _meta_edit("trip_id", "x" * 129)(as_json(make_log(10)))),
    ("naive start_time", lambda: _meta_edit("start_time", "2024-03-01T08:30:00")(as_json(make_log(10)))),
    ("rate_hz 0", lambda: _meta_edit("rate_hz", 0.0)(as_json(make_log(10)))),
    ("negative load", lambda: _meta_edit("load_kg", -1.0)(as_json(make_log(10)))),
    ("unknown mode", lambda: _meta_edit("mode", "maintenance")(as_json(make_log(10)))),
    ("unknown source", lambda: _meta_edit("source", "simulator")(as_json(make_log(10)))),
    ("unknown meta field", lambda: _meta_edit("colour", "red")(as_json(make_log(10)))),
])
def test_bad_inputs_are_rejected_as_liftcore_io_rejects_them(case, make):
    doc = make()
    assert errors(doc), case
    # the same input is rejected by liftcore.trip too (reading or validating)
    with pytest.raises((TripLogError, ValueError)):
        load_trip(json.dumps(doc).encode(), fmt="json")
