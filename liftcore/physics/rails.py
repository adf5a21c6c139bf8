"""Guide rails as segments, rail faults as data, and the equivalent friction coefficient mu_eq(h).

A lift has four rails: two guide the cabin (``cabin-left`` at x = -g, ``cabin-right`` at x = +g),
two the counterweight (``cw-left``, ``cw-right``). Each rail is a stack of segments joined at fixed
heights. A rail's *condition* enters the twin in two ways:

* geometry: the lateral position of the rail head (x, towards the opposite rail) and blade (y)
  deviates from straight by ``offset(h)``; the shoes ride on it, so their normal forces, and with
  them the friction, follow the deviation;
* mu_eq(h): the equivalent friction coefficient of the paper's ref. [16], one coefficient per rail
  segment that folds in Coulomb friction and the state of the guide surface (lubrication, wear).

Faults are data (frozen dataclasses), compiled into small tables the numba kernels read:

``JointMisalignment``
    The rail ends at a joint stand off by ``offset_mm``; the brackets either side hold the rail, so
    it bends over +-``bracket_half_span``: offset(h) = d cos²(pi (h - h_j) / (2 w)) for |h - h_j| < w.
``Bump``
    A short local protrusion of the rail head (a proud fishplate edge, a weld bead): the same
    cos² shape with a small half-width.
``Narrowing``
    The rail stands in by ``depth_mm`` between two heights (a rail pushed in over a span), with cos²
    ramps of length ``ramp`` at both ends.

A positive offset moves the rail head towards the car (narrowing the distance between guides).
All shapes are C¹ (offset and slope continuous), which the fixed-step integrator needs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Union

import numba as nb
import numpy as np

from liftcore.physics.params import LiftParams, RailGeometry

RAILS = ("cabin-left", "cabin-right", "cw-left", "cw-right")
AXES = ("x", "y")

_KIND_COS2 = 0.0  # bell: joint misalignment, bump
_KIND_PLATEAU = 1.0  # narrowing


def rail_index(name: str) -> int:
    try:
        return RAILS.index(name)
    except ValueError:
        raise ValueError(f"unknown rail {name!r}; choose one of {', '.join(RAILS)}") from None


def _check_axis(axis: str) -> int:
    if axis not in AXES:
        raise ValueError(f"unknown axis {axis!r}; choose 'x' (rail head) or 'y' (blade)")
    return AXES.index(axis)


@dataclass(frozen=True)
class JointMisalignment:
    """Lateral offset of a rail joint (mm), bending the rail between its neighbouring brackets."""

    height: float
    offset_mm: float
    rail: str = "cabin-right"
    axis: str = "x"
    half_width: float | None = None  # m; default: the rail's bracket half-span

    def table_row(self, geometry: RailGeometry) -> list[float]:
        w = geometry.bracket_half_span if self.half_width is None else self.half_width
        return [rail_index(self.rail), _check_axis(self.axis), _KIND_COS2, self.height, self.height,
                self.offset_mm * 1e-3, w]


@dataclass(frozen=True)
class Bump:
    """A short protrusion of the rail surface (mm) centred at ``height``."""

    height: float
    height_mm: float
    rail: str = "cabin-right"
    axis: str = "x"
    half_width: float = 0.03

    def table_row(self, geometry: RailGeometry) -> list[float]:
        return [rail_index(self.rail), _check_axis(self.axis), _KIND_COS2, self.height, self.height,
                self.height_mm * 1e-3, self.half_width]


@dataclass(frozen=True)
class Narrowing:
    """The rail stands in by ``depth_mm`` between ``start`` and ``end`` heights, with cos² ramps."""

    start: float
    end: float
    depth_mm: float
    rail: str = "cabin-right"
    axis: str = "x"
    ramp: float = 0.1

    def __post_init__(self) -> None:
        if not self.end > self.start:
            raise ValueError(f"narrowing end ({self.end}) must be above its start ({self.start})")

    def table_row(self, geometry: RailGeometry) -> list[float]:
        return [rail_index(self.rail), _check_axis(self.axis), _KIND_PLATEAU, self.start, self.end,
                self.depth_mm * 1e-3, self.ramp]


Fault = Union[JointMisalignment, Bump, Narrowing]


def parse_fault(spec: str) -> Fault:
    """Parse a CLI fault spec.

    ``joint:HEIGHT:OFFSET_MM[:RAIL]``, ``bump:HEIGHT:HEIGHT_MM[:RAIL]``,
    ``narrowing:START:END:DEPTH_MM[:RAIL]``. RAIL defaults to ``cabin-right``.
    """
    parts = spec.split(":")
    kind = parts[0]
    numbers = parts[1:4] if kind == "narrowing" else parts[1:3]
    rail = parts[len(numbers) + 1:]
    # the rail, when given, is the optional positional argument after the numbers (a tuple of at most one, so
    # that its length is in the type)
    rail_arg: tuple[str] | tuple[()] = (rail[0],) if rail else ()
    try:
        if any(not math.isfinite(float(v)) for v in numbers):
            raise ValueError("sizes and heights must be finite numbers")
        if rail:
            rail_index(rail[0])
        if kind == "joint" and len(parts) in (3, 4):
            return JointMisalignment(float(parts[1]), float(parts[2]), *rail_arg)
        if kind == "bump" and len(parts) in (3, 4):
            return Bump(float(parts[1]), float(parts[2]), *rail_arg)
        if kind == "narrowing" and len(parts) in (4, 5):
            return Narrowing(float(parts[1]), float(parts[2]), float(parts[3]), *rail_arg)
    except ValueError as exc:
        raise ValueError(f"bad fault {spec!r}: {exc}") from None
    raise ValueError(
        f"bad fault {spec!r}: expected joint:HEIGHT:OFFSET_MM[:RAIL], bump:HEIGHT:HEIGHT_MM[:RAIL] "
        f"or narrowing:START:END:DEPTH_MM[:RAIL]")


@dataclass(frozen=True)
class RailSet:
    """The four rails of one lift: segment geometry, mu_eq per segment, and faults.

    ``mu`` maps a rail name to its per-segment mu_eq (bottom segment first); rails not named get
    their geometry's ``mu_nominal`` on every segment.
    """

    cabin: RailGeometry
    counterweight: RailGeometry
    faults: tuple[Fault, ...] = ()
    mu: dict[str, tuple[float, ...]] = field(default_factory=dict)
    mu_blend: float = 0.01  # m, half-width of the smooth step between segments' mu_eq

    @classmethod
    def for_lift(cls, params: LiftParams, faults: Iterable[Fault] = (),
                 mu: dict[str, tuple[float, ...]] | None = None) -> "RailSet":
        rs = cls(params.cabin_rails, params.counterweight_rails, tuple(faults), dict(mu or {}))
        rs.tables()  # validate early
        return rs

    def geometry(self, rail: str) -> RailGeometry:
        return self.cabin if rail.startswith("cabin") else self.counterweight

    def segment_mu(self, rail: str) -> tuple[float, ...]:
        geo = self.geometry(rail)
        n = int(geo.n_segments)
        values = self.mu.get(rail, (geo.mu_nominal,) * n)
        if len(values) != n:
            raise ValueError(f"rail {rail!r} has {n} segments but {len(values)} mu_eq values were given")
        if any(not (0.0 <= m < 2.0) for m in values):
            raise ValueError(f"mu_eq of rail {rail!r} must be in [0, 2), got {values}")
        return tuple(float(m) for m in values)

    def extent(self, fault: Fault) -> tuple[float, float]:
        """The rail heights where ``fault`` changes the rail: its shape is zero outside them."""
        row = fault.table_row(self.geometry(fault.rail))
        return row[3] - row[6], row[4] + row[6]

    def tables(self) -> tuple[np.ndarray, np.ndarray]:
        """(FAULTS, MU) arrays for the compiled kernels.

        FAULTS rows: rail, axis, kind, h_start, h_end, magnitude (m), width (m).
        MU rows (one per rail): bottom, segment length, n segments, blend, mu_0, mu_1, ...
        """
        for name in self.mu:
            rail_index(name)
        rows = []
        for fault in self.faults:
            geo = self.geometry(fault.rail)
            row = fault.table_row(geo)
            if not (geo.bottom <= row[3] <= geo.top and geo.bottom <= row[4] <= geo.top):
                raise ValueError(f"fault {fault} lies outside rail {fault.rail!r} "
                                 f"({geo.bottom:g}..{geo.top:g} m)")
            if row[6] <= 0:
                raise ValueError(f"fault {fault}: width must be > 0")
            rows.append(row)
        faults = np.array(rows, dtype=np.float64).reshape(-1, 7)
        n_max = max(int(self.cabin.n_segments), int(self.counterweight.n_segments))
        mu = np.zeros((len(RAILS), 4 + n_max))
        for k, name in enumerate(RAILS):
            geo = self.geometry(name)
            seg = self.segment_mu(name)
            mu[k, :4] = (geo.bottom, geo.segment_length, geo.n_segments, self.mu_blend)
            mu[k, 4:4 + len(seg)] = seg
        return faults, mu

    def offset(self, rail: str, axis: str, h: np.ndarray | float, der: int = 0) -> np.ndarray:
        """Lateral rail deviation (m) or its height derivatives, vectorised for plotting and tests."""
        faults, _ = self.tables()
        k, a = rail_index(rail), _check_axis(axis)
        hh = np.atleast_1d(np.asarray(h, dtype=np.float64))
        return np.array([rail_offset(faults, k, a, der, v) for v in hh])

    def mu_eq(self, rail: str, h: np.ndarray | float, der: int = 0) -> np.ndarray:
        _, mu = self.tables()
        k = rail_index(rail)
        hh = np.atleast_1d(np.asarray(h, dtype=np.float64))
        return np.array([rail_mu(mu, k, der, v) for v in hh])


# --- compiled kernels -----------------------------------------------------------------------------

@nb.njit(cache=True)
def _cos2_bell(u: float, der: int) -> float:
    """cos²(pi u / 2) on |u| < 1 (0 outside) and its first two derivatives in u."""
    if u <= -1.0 or u >= 1.0:
        return 0.0
    a = 0.5 * math.pi
    if der == 0:
        c = math.cos(a * u)
        return c * c
    if der == 1:
        return -a * math.sin(2.0 * a * u)
    return -2.0 * a * a * math.cos(2.0 * a * u)


@nb.njit(cache=True)
def rail_offset(faults: np.ndarray, rail: int, axis: int, der: int, h: float) -> float:
    """Deviation of rail ``rail`` in ``axis`` at height h (der = 0), or its slope (1), curvature (2).

    The twin calls this 32 times per right-hand side, nearly always away from every fault, so a
    row is rejected by comparisons alone (every shape is zero outside [h_start - w, h_end + w])
    before anything is divided.
    """
    total = 0.0
    for i in range(faults.shape[0]):
        if faults[i, 0] != rail or faults[i, 1] != axis:
            continue
        h0 = faults[i, 3]
        h1 = faults[i, 4]
        w = faults[i, 6]
        if h <= h0 - w or h >= h1 + w:
            continue
        mag = faults[i, 5]
        scale = 1.0
        for _ in range(der):
            scale /= w
        if faults[i, 2] == _KIND_COS2:
            total += mag * scale * _cos2_bell((h - h0) / w, der)
        else:
            if h < h0:
                total += mag * scale * _cos2_bell((h - h0) / w, der)
            elif h > h1:
                total += mag * scale * _cos2_bell((h - h1) / w, der)
            elif der == 0:
                total += mag
    return total


@nb.njit(cache=True)
def rail_mu(mu: np.ndarray, rail: int, der: int, h: float) -> float:
    """mu_eq of rail ``rail`` at height h (der = 0) or its height derivative (der = 1).

    Piecewise constant per segment, blended across each joint by a C¹ smoothstep of half-width
    ``blend`` so the right-hand side stays continuous.
    """
    bottom = mu[rail, 0]
    length = mu[rail, 1]
    n = int(mu[rail, 2])
    blend = mu[rail, 3]
    s = (h - bottom) / length
    k = int(math.floor(s))
    if k < 0:
        k = 0
    if k > n - 1:
        k = n - 1
    value = mu[rail, 4 + k]
    slope = 0.0
    # nearest joint below and above: blend between neighbouring segments inside +-blend
    for j in (k, k + 1):
        if j < 1 or j > n - 1:
            continue
        hj = bottom + j * length
        d = h - hj
        if -blend < d < blend:
            lo = mu[rail, 4 + j - 1]
            hi = mu[rail, 4 + j]
            x = 0.5 * (d / blend + 1.0)
            step = x * x * (3.0 - 2.0 * x)
            value = lo + (hi - lo) * step
            slope = (hi - lo) * 6.0 * x * (1.0 - x) * 0.5 / blend
    if der == 0:
        return value
    return slope
