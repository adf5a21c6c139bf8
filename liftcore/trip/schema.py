"""The published JSON Schema of the trip-log format (its JSON form, the body of the HTTP API),
generated from :mod:`liftcore.trip`'s one definition: the channels of :data:`liftcore.trip.channels.CHANNELS`
(units, required, plausible ranges) and the metadata model :class:`liftcore.trip.triplog.TripMeta`.

``liftmon schema -o docs/trip-log.schema.json`` writes it; a test keeps that file current. The schema
is versioned (:data:`SCHEMA_VERSION`, in ``$id`` and in the file name of a future incompatible
version); a producer can validate its files with any JSON Schema 2020-12 validator. What a schema
cannot say is checked by :func:`liftcore.trip.validation.validate` alone: equal column lengths, strictly
increasing ``t``, the sampling rate matching ``rate_hz``, gaps.

Units are written in one notation, checked by :data:`UNIT_PATTERN`: SI symbols, ``/`` for a
quotient and ``^`` for a power (``m/s^2``, ``rad/s``).
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

from liftcore.trip.channels import CHANNELS, EST_PREFIX, REQUIRED_CHANNELS, TRUE_PREFIX, Channel
from liftcore.trip.triplog import TripMeta

#: Bumped on an incompatible change of the format (a new optional channel is compatible).
SCHEMA_VERSION = 1
SCHEMA_ID = f"https://liftmon.example/schemas/trip-log/v{SCHEMA_VERSION}.json"
#: a unit: symbols with optional integer powers, joined by "/" (at most one) or "*"
UNIT_PATTERN = re.compile(r"^[A-Za-z]+(\^-?\d+)?(\*[A-Za-z]+(\^-?\d+)?)*(/[A-Za-z]+(\^-?\d+)?(\*[A-Za-z]+(\^-?\d+)?)*)?$")


def _column(c: Channel) -> dict[str, Any]:
    items: dict[str, Any] = {"type": "number"}
    lo, hi = c.plausible
    if math.isfinite(lo):
        items["minimum"] = lo
    if math.isfinite(hi):
        items["maximum"] = hi
    out: dict[str, Any] = {"type": "array", "minItems": 2, "items": items,
                           "description": f"{c.doc} Unit: {c.unit}." if c.unit else c.doc,
                           "x-unit": c.unit, "x-kind": c.kind}
    if c.hint:
        out["x-plausible-range-hint"] = c.hint
    return out


def trip_log_json_schema() -> dict[str, Any]:
    """The JSON Schema (2020-12) of ``{"meta": {...}, "columns": {name: [numbers]}}``."""
    for c in CHANNELS.values():
        if not UNIT_PATTERN.match(c.unit):
            raise ValueError(f"channel {c.name!r}: unit {c.unit!r} is not in the schema's notation")
    meta = TripMeta.model_json_schema()
    defs = meta.pop("$defs", {})
    # a timezone-aware time: RFC 3339 with an offset (format checks are optional in JSON Schema)
    meta["properties"]["start_time"]["pattern"] = r"(Z|[+-]\d{2}:\d{2})$"
    meta["properties"]["rate_hz"]["x-unit"] = "Hz"
    meta["properties"]["load_kg"]["x-unit"] = "kg"
    columns = {c.name: _column(c) for c in CHANNELS.values()}
    generic = {"type": "array", "minItems": 2, "items": {"type": "number"}}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": SCHEMA_ID,
        "title": f"liftmon trip log, version {SCHEMA_VERSION}",
        "description": ("One trip of one lift: metadata and one column per channel, one value per sample, "
                        "in SI units (the unit of each channel is in its x-unit). Generated from liftcore.trip; "
                        "liftcore.trip.validation.validate also checks equal column lengths, strictly increasing t, the "
                        "sampling rate against rate_hz and gaps."),
        "type": "object",
        "required": ["meta", "columns"],
        "additionalProperties": False,
        "properties": {
            "meta": meta,
            "columns": {
                "type": "object",
                "required": list(REQUIRED_CHANNELS),
                "properties": columns,
                "patternProperties": {
                    f"^{TRUE_PREFIX}.+": {**generic, "description": "Ground truth of a synthetic log."},
                    f"^{EST_PREFIX}.+": {**generic, "description": "Estimator output."},
                },
                "additionalProperties": False,
            },
        },
        "$defs": defs,
    }


def schema_text() -> str:
    """The schema as the published file holds it."""
    return json.dumps(trip_log_json_schema(), indent=2, sort_keys=False) + "\n"
