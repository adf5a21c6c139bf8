"""An installation's lift parameters (preset + overrides), built once per process: what the other
services read of a lift (its travel, its shoe geometry, its rated load)."""

from __future__ import annotations

import functools
import json

from app.core.errors import Invalid


def lift_params(preset: str, overrides: dict[str, dict[str, float]] | None):
    """The liftcore parameter set, overrides applied; bad override names raise Invalid naming them.
    Parameter sets are immutable, so each preset + overrides is built once per process (a trip job
    would otherwise build it several times, ~0.5 ms each)."""
    try:
        return _lift_params(preset, json.dumps(overrides or {}, sort_keys=True))
    except (KeyError, TypeError, ValueError) as exc:
        msg = exc.args[0] if exc.args else str(exc)
        raise Invalid(f"overrides: {msg}", [{"channel": "overrides", "row": None, "message": str(msg)}]) from None


@functools.lru_cache(maxsize=256)
def _lift_params(preset_name: str, overrides_json: str):
    from liftcore.physics.params import preset

    return preset(preset_name).with_overrides(json.loads(overrides_json))
