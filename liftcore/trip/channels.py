"""The trip log's channels, defined once: name, unit, kind, whether required, plausible range
(:data:`CHANNELS`); the HTTP API, the CLI, the JSON Schema and the docs read them from here."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

#: Prefix of ground-truth columns in synthetic logs (twin outputs that a real lift cannot measure).
TRUE_PREFIX = "true_"
#: Prefix of estimator-output columns (allowed in a log, e.g. when a processed trip is exported).
EST_PREFIX = "est_"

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
    generic: tuple[tuple[str, Literal["truth", "estimate"], str], ...] = (
        (TRUE_PREFIX, "truth", "Ground truth"), (EST_PREFIX, "estimate", "Estimate"))
    for prefix, kind, what in generic:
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
