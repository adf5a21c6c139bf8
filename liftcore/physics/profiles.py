"""Jerk-limited speed-reference profiles for a lift trip.

A lift drive does not jump to its rated speed: the speed reference is an S-curve whose jerk,
acceleration and velocity are bounded (ride comfort and motor limits). This module builds the
classic 7-phase profile between two heights,

====  ==================  ======================
 #    phase               jerk
====  ==================  ======================
 1    acceleration rise   +j
 2    constant accel.     0     (a = a_peak)
 3    acceleration fall   -j
 4    cruise              0     (v = v_peak)
 5    deceleration rise   -j
 6    constant decel.     0     (a = -a_peak)
 7    deceleration fall   +j
====  ==================  ======================

(signs flipped for a downward trip), framed by standstill dwells before and after. Short trips
never reach ``v_max`` (no cruise) and very short ones never reach ``a_max`` either (no constant
acceleration); all three cases are solved in closed form, see :func:`_phase_durations`.

The profile is exact: each phase is a cubic in time, stored as its state (z, v, a) at an anchor
instant plus the constant jerk, and :meth:`JerkLimitedProfile.at` evaluates those polynomials.
The accelerating half is anchored at the start height and integrated forward, the decelerating
half is anchored at the target height and integrated backward, so the profile starts exactly at
``h0``, ends exactly at ``h1`` and an upward profile is the exact mirror of the downward one.

The profile is in cabin coordinates (m, m/s, m/s², m/s³). The drive's sheave speed reference
``w_ref`` (rad/s) is the cabin velocity divided by the sheave radius for a 1:1 roping; that
conversion belongs to the lift parameters, not here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

__all__ = ["MotionLimits", "Phase", "ProfileSamples", "JerkLimitedProfile", "jerk_limited_profile"]


def _finite(name: str, value: object) -> float:
    try:
        x = float(value)  # type: ignore[arg-type]  # any object: what float() refuses is the error below
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x!r}")
    return x


def _positive(name: str, value: object) -> float:
    x = _finite(name, value)
    if x <= 0:
        raise ValueError(f"{name} must be > 0, got {x!r}")
    return x


@dataclass(frozen=True)
class MotionLimits:
    """Kinematic limits of the cabin motion.

    Parameters
    ----------
    v_max : float
        Maximum speed in m/s (rated speed).
    a_max : float
        Maximum acceleration and deceleration in m/s².
    j_max : float
        Maximum jerk in m/s³.

    Raises
    ------
    ValueError
        If a limit is not finite and strictly positive (the message names it).
    """

    v_max: float
    a_max: float
    j_max: float

    def __post_init__(self) -> None:
        for name in ("v_max", "a_max", "j_max"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))


class Phase(NamedTuple):
    """One polynomial piece of a profile, valid for ``t0 <= t <= t1``.

    The motion is the cubic through the anchor state: with ``tau = t - t_anchor``,
    ``z = z + v tau + a tau²/2 + jerk tau³/6``. The anchor is ``t0`` for the accelerating half
    and ``t1`` for the decelerating half (see the module docstring for why).
    """

    name: str
    t0: float
    t1: float
    t_anchor: float
    z: float
    v: float
    a: float
    jerk: float

    @property
    def duration(self) -> float:
        """Length of the phase in s (0 for a phase the move does not need)."""
        return self.t1 - self.t0

    def evaluate(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration and jerk of this piece's polynomial at ``t``.

        Evaluates the polynomial even outside ``[t0, t1]`` (useful to check continuity at the
        boundaries); use :meth:`JerkLimitedProfile.at` for the profile itself.
        """
        tau = np.asarray(t, dtype=np.float64) - self.t_anchor
        z = self.z + tau * (self.v + tau * (0.5 * self.a + tau * (self.jerk / 6.0)))
        v = self.v + tau * (self.a + tau * (0.5 * self.jerk))
        a = self.a + tau * self.jerk
        j = np.full_like(tau, self.jerk)
        return z, v, a, j


class ProfileSamples(NamedTuple):
    """A profile sampled on a uniform time grid (arrays of equal length)."""

    t: np.ndarray
    z: np.ndarray
    v: np.ndarray
    a: np.ndarray


def _phase_durations(distance: float, limits: MotionLimits) -> tuple[float, float, float]:
    """Durations ``(T_j, T_a, T_v)`` of the jerk, constant-acceleration and cruise phases.

    With peak acceleration ``a_p = j T_j`` and peak speed ``v_p = a_p (T_j + T_a)``, the
    accelerating half covers ``v_p (2 T_j + T_a) / 2`` (its acceleration is symmetric, so the mean
    speed is ``v_p / 2``) and the travel is ``D = v_p (2 T_j + T_a) + v_p T_v``. Three cases:

    1. ``v_max`` reached: ``T_j = a/j``, ``T_a = v/a - a/j`` if ``v j >= a²`` (else
       ``T_j = sqrt(v/j)``, ``T_a = 0``) and ``T_v = D/v - (2 T_j + T_a) >= 0``.
    2. ``v_max`` not reached but ``a_max`` is (``D >= 2 a³/j²``): ``T_v = 0``, ``T_j = a/j`` and
       ``v_p`` solves ``v_p² + (a²/j) v_p - a D = 0``.
    3. Neither: ``T_v = T_a = 0`` and ``D = 2 j T_j³``, so ``T_j = (D / 2j)^(1/3)``.
    """
    v, a, j = limits.v_max, limits.a_max, limits.j_max
    reaches_a = v * j >= a * a  # can the acceleration peak at a_max before v_max is hit?
    if reaches_a:
        tj, ta = a / j, v / a - a / j
    else:
        tj, ta = math.sqrt(v / j), 0.0
    d_min = v * (2.0 * tj + ta)  # shortest travel that reaches v_max
    if distance >= d_min:
        return tj, max(ta, 0.0), (distance - d_min) / v
    if reaches_a and distance >= 2.0 * a**3 / j**2:
        b = a * a / j
        # Stable root of v_p² + b v_p - a D = 0 (no cancellation between b and the square root).
        v_peak = 2.0 * a * distance / (b + math.sqrt(b * b + 4.0 * a * distance))
        return a / j, max(v_peak / a - a / j, 0.0), 0.0
    return (distance / (2.0 * j)) ** (1.0 / 3.0), 0.0, 0.0


@dataclass(frozen=True)
class JerkLimitedProfile:
    """The 7-phase jerk-limited (S-curve) motion from ``h0`` to ``h1``, with standstill dwells.

    Parameters
    ----------
    h0, h1 : float
        Start and target cabin height in m (either direction, ``h0 != h1``).
    limits : MotionLimits
        Speed, acceleration and jerk limits.
    t_before, t_after : float
        Standstill time before the motion starts and after it ends, in s (>= 0). A trip log
        starts and ends at rest so the estimator sees the lift hold its load.

    Raises
    ------
    ValueError
        If ``h0 == h1``, a height or dwell is not finite, or a dwell is negative.
    TypeError
        If ``limits`` is not a :class:`MotionLimits`.

    Notes
    -----
    For a long move (cruise reached with ``v_max j_max >= a_max²``) the motion lasts
    ``D / v_max + v_max / a_max + a_max / j_max``; :attr:`duration` adds the dwells.
    """

    h0: float
    h1: float
    limits: MotionLimits
    t_before: float = 0.5
    t_after: float = 0.5
    phases: tuple[Phase, ...] = field(init=False, repr=False)
    t_jerk: float = field(init=False, repr=False)
    t_const_accel: float = field(init=False, repr=False)
    t_cruise: float = field(init=False, repr=False)
    _starts: np.ndarray = field(init=False, repr=False, compare=False)
    _coef: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        h0, h1 = _finite("h0", self.h0), _finite("h1", self.h1)
        if h0 == h1:
            raise ValueError(f"h0 == h1 (both {h0!r}): a profile needs a non-zero travel")
        if not isinstance(self.limits, MotionLimits):
            raise TypeError(f"limits must be a MotionLimits, got {type(self.limits).__name__}")
        t_before, t_after = _finite("t_before", self.t_before), _finite("t_after", self.t_after)
        for name, value in (("t_before", t_before), ("t_after", t_after)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        for name, value in (("h0", h0), ("h1", h1), ("t_before", t_before), ("t_after", t_after)):
            object.__setattr__(self, name, value)

        distance = abs(h1 - h0)
        if not math.isfinite(distance):
            raise ValueError(f"h1 - h0 overflows (h0={h0!r}, h1={h1!r})")
        sg = 1.0 if h1 > h0 else -1.0
        jm = self.limits.j_max
        tj, ta, tv = _phase_durations(distance, self.limits)
        object.__setattr__(self, "t_jerk", tj)
        object.__setattr__(self, "t_const_accel", ta)
        object.__setattr__(self, "t_cruise", tv)

        # Accelerating half in path coordinates s (distance travelled), integrated forward.
        a1, v1, s1 = jm * tj, 0.5 * jm * tj**2, jm * tj**3 / 6.0
        a2, v2, s2 = a1, v1 + a1 * ta, s1 + v1 * ta + 0.5 * a1 * ta**2
        v3 = v2 + a2 * tj - 0.5 * jm * tj**2
        s3 = s2 + v2 * tj + 0.5 * a2 * tj**2 - jm * tj**3 / 6.0

        t1 = t_before + tj
        t2 = t1 + ta
        t3 = t2 + tj
        t4 = t3 + tv
        t5 = t4 + tj
        t6 = t5 + ta
        t7 = t6 + tj
        J = sg * jm
        # The decelerating half mirrors the accelerating one: s(T - tau) = D - s(tau), anchored
        # at each phase's end so that the motion ends exactly at h1.
        phases = (
            Phase("before", 0.0, t_before, 0.0, h0, 0.0, 0.0, 0.0),
            Phase("accel_rise", t_before, t1, t_before, h0, 0.0, 0.0, J),
            Phase("accel_const", t1, t2, t1, h0 + sg * s1, sg * v1, sg * a1, 0.0),
            Phase("accel_fall", t2, t3, t2, h0 + sg * s2, sg * v2, sg * a2, -J),
            Phase("cruise", t3, t4, t3, h0 + sg * s3, sg * v3, 0.0, 0.0),
            Phase("decel_rise", t4, t5, t5, h1 - sg * s2, sg * v2, -sg * a2, -J),
            Phase("decel_const", t5, t6, t6, h1 - sg * s1, sg * v1, -sg * a1, 0.0),
            Phase("decel_fall", t6, t7, t7, h1, 0.0, 0.0, J),
            Phase("after", t7, t7 + t_after, t7, h1, 0.0, 0.0, 0.0),
        )
        object.__setattr__(self, "phases", phases)
        object.__setattr__(self, "_starts", np.array([p.t0 for p in phases]))
        # Columns: anchor time, z, v, a, jerk (one row per phase) for vectorised evaluation.
        object.__setattr__(self, "_coef", np.array([[p.t_anchor, p.z, p.v, p.a, p.jerk] for p in phases]))

    # -- derived quantities ----------------------------------------------------------------------

    @property
    def duration(self) -> float:
        """Total length in s: dwell before + motion + dwell after."""
        return self.phases[-1].t1

    @property
    def t_start(self) -> float:
        """Time the motion starts (end of the dwell before), in s."""
        return self.phases[1].t0

    @property
    def t_stop(self) -> float:
        """Time the motion ends (start of the dwell after), in s."""
        return self.phases[-1].t0

    @property
    def move_time(self) -> float:
        """Duration of the motion itself (without dwells), in s."""
        return self.t_stop - self.t_start

    @property
    def travel(self) -> float:
        """Signed travel ``h1 - h0`` in m."""
        return self.h1 - self.h0

    @property
    def peak_velocity(self) -> float:
        """Largest speed reached (<= v_max), in m/s, positive in either direction."""
        return abs(self.phases[4].v)

    @property
    def peak_acceleration(self) -> float:
        """Largest acceleration magnitude reached (<= a_max), in m/s²."""
        return abs(self.phases[2].a)

    # -- evaluation ----------------------------------------------------------------------------

    def at(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration and jerk at time(s) ``t`` (vectorised, exact).

        Parameters
        ----------
        t : float or array_like
            Times in s from the start of the profile. Before 0 and after :attr:`duration` the
            cabin stands still at ``h0`` resp. ``h1``.

        Returns
        -------
        z, v, a, j : ndarray
            Arrays of the shape of ``t`` (0-d for a scalar). At a phase boundary the jerk is that
            of the phase that starts there.
        """
        t = np.asarray(t, dtype=np.float64)
        idx = np.clip(np.searchsorted(self._starts, t, side="right") - 1, 0, len(self.phases) - 1)
        c = self._coef[idx]
        tau = t - c[..., 0]
        z0, v0, a0, jk = c[..., 1], c[..., 2], c[..., 3], c[..., 4]
        z = z0 + tau * (v0 + tau * (0.5 * a0 + tau * (jk / 6.0)))
        v = v0 + tau * (a0 + tau * (0.5 * jk))
        a = a0 + tau * jk
        return z, v, a, jk.copy()

    def sample(self, rate_hz: float) -> ProfileSamples:
        """Sample the profile on the uniform grid ``t_k = k / rate_hz``, k = 0, 1, ..., N.

        The grid starts at 0 and ends at the first grid point at or after :attr:`duration`
        (``N = ceil(duration * rate_hz)``, with a 1e-9-sample tolerance so an exact multiple is
        not extended), so it covers the whole profile; a last point beyond ``duration`` lies in
        the final standstill and reads exactly ``h1``. Keeping the step exactly ``1 / rate_hz``
        matters more than hitting ``duration`` exactly: trip logs are checked for their rate.

        Returns
        -------
        ProfileSamples
            ``t, z, v, a`` arrays.
        """
        rate = _positive("rate_hz", rate_hz)
        n = math.ceil(self.duration * rate - 1e-9)
        t = np.arange(n + 1, dtype=np.float64) / rate
        z, v, a, _ = self.at(t)
        return ProfileSamples(t, z, v, a)


def jerk_limited_profile(h0: float, h1: float, limits: MotionLimits, *, t_before: float = 0.5,
                         t_after: float = 0.5) -> JerkLimitedProfile:
    """Build the jerk-limited profile from ``h0`` to ``h1``; see :class:`JerkLimitedProfile`."""
    return JerkLimitedProfile(h0, h1, limits, t_before=t_before, t_after=t_after)
