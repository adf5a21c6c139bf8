"""Observability of a linearisation (A, C): the PBH test (the paper's eq. 4), along a trajectory.

The Popov-Belevitch-Hautus criterion: (A, C) is observable iff ``[sI - A; C]`` has full column rank
for every eigenvalue s of A. Its condition number at each eigenvalue grades how close a mode is to
unobservable; the worst over the eigenvalues is the figure of merit of the paper's Figure 6. The
right singular vector of the smallest singular value is the (nearly) unobservable direction: its
largest components name the states that the sensors do not see.

States and outputs are in different units, so by default both are scaled by their typical
magnitudes along the trajectory (``state_scale``, ``output_scale``) before the test: the numbers
then compare sensor sets, not units. The paper's criterion ignores measurement noise; so does this.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


def _matrix(M, name: str, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    a = np.asarray(M, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {a.shape}")
    if rows is not None and a.shape[0] != rows:
        raise ValueError(f"{name} has {a.shape[0]} rows, expected {rows}")
    if cols is not None and a.shape[1] != cols:
        raise ValueError(f"{name} has the wrong number of columns: {a.shape[1]}, expected {cols}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite entries")
    return a


@dataclass(frozen=True)
class Mode:
    """One eigenvalue of A with its PBH figures."""

    eigenvalue: complex
    rank: int
    condition: float
    dominant_states: tuple[str, ...]  # largest components of the least-observable direction


@dataclass(frozen=True)
class PBHResult:
    """PBH figures of (A, C): every distinct eigenvalue, the worst one, the unobservable modes."""

    modes: tuple[Mode, ...]
    n_states: int
    observability_rank: int  # cross-check: rank of [C; CA; ...; CA^(n-1)]

    @property
    def worst(self) -> Mode:
        return max(self.modes, key=lambda m: m.condition)

    @property
    def worst_condition(self) -> float:
        return self.worst.condition

    @property
    def observable(self) -> bool:
        return all(m.rank == self.n_states for m in self.modes)

    def unobservable(self, cond_limit: float = 1e8) -> list[Mode]:
        """Modes that lose rank or whose condition number exceeds ``cond_limit``."""
        return [m for m in self.modes if m.rank < self.n_states or m.condition > cond_limit]

    @property
    def detectable(self) -> bool:
        """Every mode that does not decay by itself (Re s >= 0: integrators, random walks) is
        observable. A Kalman filter needs detectability, not observability: an unseen but stable
        mode (say the d-axis current loop without an i_d sensor) decays on its own."""
        return all(m.rank == self.n_states for m in self.modes if m.eigenvalue.real >= -1e-9)


def _distinct(values: np.ndarray, tol: float) -> list[complex]:
    out: list[complex] = []
    for v in values:
        if all(abs(v - w) > tol * max(1.0, abs(w)) for w in out):
            out.append(complex(v))
    return out


def pbh(A, C, state_names: Sequence[str] | None = None, *, state_scale=None, output_scale=None,
        rtol: float = 1e-12, n_dominant: int = 3) -> PBHResult:
    """PBH test of (A, C), optionally in scaled coordinates x = T x', y = S y'.

    Rank uses ``rtol`` relative to the largest singular value; the condition number is
    sigma_max / sigma_min of ``[sI - A; C]`` at each distinct eigenvalue s of A.
    """
    A = _matrix(A, "A")
    n = A.shape[0]
    A = _matrix(A, "A", n, n)
    C = _matrix(C, "C", cols=n)
    names = list(state_names) if state_names is not None else [f"x{i}" for i in range(n)]
    if len(names) != n:
        raise ValueError(f"state_names has {len(names)} names for {n} states")
    T = np.ones(n) if state_scale is None else np.asarray(state_scale, float)
    S = np.ones(C.shape[0]) if output_scale is None else np.asarray(output_scale, float)
    if T.shape != (n,) or np.any(T <= 0):
        raise ValueError("state_scale must be n positive magnitudes")
    if S.shape != (C.shape[0],) or np.any(S <= 0):
        raise ValueError("output_scale must be one positive magnitude per output")
    As = A * T[None, :] / T[:, None]
    Cs = C * T[None, :] / S[:, None]
    eig = np.linalg.eigvals(As)
    modes = []
    for s in _distinct(eig, 1e-8):
        M = np.vstack([s * np.eye(n) - As, Cs.astype(complex)])
        _, sv, vh = np.linalg.svd(M)
        rank = int(np.sum(sv > rtol * sv[0]))
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
        direction = np.abs(vh[-1].conj())
        dominant = tuple(names[i] for i in np.argsort(-direction)[:n_dominant])
        modes.append(Mode(complex(s), rank, cond, dominant))
    return PBHResult(tuple(modes), n, observability_rank(As, Cs, rtol))


def observability_rank(A, C, rtol: float = 1e-12) -> int:
    """Rank of the observability matrix [C; CA; ...; CA^(n-1)], rows normalised block by block."""
    A = np.asarray(A, float)
    C = np.asarray(C, float)
    n = A.shape[0]
    blocks, block = [], C.copy()
    for _ in range(n):
        norm = np.linalg.norm(block)
        blocks.append(block / norm if norm > 0 else block)
        block = block @ A
    sv = np.linalg.svd(np.vstack(blocks), compute_uv=False)
    return int(np.sum(sv > rtol * sv[0]))


@dataclass(frozen=True)
class TrajectoryPBH:
    """PBH along a trajectory: the figures at each sampled point and the worst case."""

    times: np.ndarray
    conditions: np.ndarray
    results: tuple[PBHResult, ...]

    @property
    def worst(self) -> PBHResult:
        return self.results[int(np.argmax(self.conditions))]

    @property
    def worst_condition(self) -> float:
        return float(np.max(self.conditions))

    @property
    def observable(self) -> bool:
        return all(r.observable for r in self.results)

    @property
    def detectable(self) -> bool:
        return all(r.detectable for r in self.results)


def pbh_along(model, sensor_set: str, X: np.ndarray, U: np.ndarray, p: np.ndarray, t: np.ndarray,
              n_points: int = 12, state_scale=None, output_scale=None) -> TrajectoryPBH:
    """Linearise ``model`` at ``n_points`` samples of a trajectory (X, U) and run the PBH test."""
    idx = np.unique(np.linspace(0, len(X) - 1, n_points).round().astype(int))
    results = []
    for k in idx:
        A = model.A(X[k], U[k], p)
        C = model.H(X[k], U[k], p, sensor_set)
        results.append(pbh(A, C, model.state_names, state_scale=state_scale,
                           output_scale=None if output_scale is None else np.asarray(output_scale)))
    return TrajectoryPBH(np.asarray(t)[idx], np.array([r.worst_condition for r in results]),
                         tuple(results))
