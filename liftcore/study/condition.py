"""What a study's synthetic trips come from: the condition (exact model or a drawn real lift, machine
frame) and the trips (directions, loads, a misaligned joint)."""

from __future__ import annotations

from dataclasses import dataclass, field

from liftcore.physics.mismatch import FRAMES, Mismatch
from liftcore.physics.params import LiftParams, preset

RATE_HZ = 1000.0  # log rate of the synthetic trips


@dataclass(frozen=True)
class StudyCondition:
    """What the synthetic trips come from, against what the estimator believes.

    ``frame``: the preset's machine frame as built, or ``stiff`` (supports 20x stiffer, the same
    damping ratios; :func:`liftcore.physics.mismatch.stiff_frame`). ``mismatch``: the real lift drawn
    around the model (:class:`liftcore.physics.mismatch.Mismatch`; scale 0 is the exact model). The
    estimator and the digital twin that supplies the virtual inputs use :meth:`model_params`; the
    synthetic trips come from :meth:`lift_params`, read by sensors with the drawn calibration errors.
    """

    preset: str
    frame: str = "as-built"
    mismatch: Mismatch = field(default_factory=Mismatch)

    def __post_init__(self) -> None:
        if self.frame not in FRAMES:
            raise ValueError(f"unknown machine frame {self.frame!r}; choose {', '.join(FRAMES)}")

    def model_params(self) -> LiftParams:
        params = preset(self.preset)
        variant = FRAMES[self.frame]
        return variant(params) if variant else params

    def lift_params(self) -> LiftParams:
        return self.mismatch.lift(self.model_params())

    @property
    def label(self) -> str:
        return f"{self.preset}, {self.frame} machine frame, mismatch: {self.mismatch.label}"

    def to_dict(self) -> dict:
        return {"preset": self.preset, "frame": self.frame,
                "mismatch": self.mismatch.describe(self.model_params()), "label": self.label}


def as_condition(condition: "StudyCondition | str") -> StudyCondition:
    return condition if isinstance(condition, StudyCondition) else StudyCondition(condition)


@dataclass(frozen=True)
class StudyTrip:
    name: str
    h0: float
    h1: float
    load_kg: float
    load_offset: tuple[float, float] = (0.0, 0.0)
    joint_offset_mm: float = 0.0  # a misaligned joint on cabin-right at the middle joint
    seed: int = 0


def default_trips(params: LiftParams, n: int = 4) -> list[StudyTrip]:
    """n trips: both directions, loads from empty to rated, one or more with a misaligned joint."""
    lo, hi = params.motion.lowest, params.motion.highest
    rated = params.motion.rated_load
    base = [
        StudyTrip("up-empty", lo, hi, 0.0, seed=101),
        StudyTrip("down-loaded", hi, lo, 0.75 * rated, (0.1 * params.cabin.half_gauge, 0.0), seed=102),
        StudyTrip("up-joint", lo, hi, 0.5 * rated, joint_offset_mm=1.0, seed=103),
        StudyTrip("down-joint", hi, lo, 0.25 * rated, (0.0, 0.1 * params.cabin.half_gauge), 1.0, seed=104),
    ]
    out = []
    for k in range(n):
        t = base[k % len(base)]
        if k >= len(base):
            t = StudyTrip(f"{t.name}-{k}", t.h0, t.h1, (t.load_kg + 0.3 * rated * k) % rated,
                          t.load_offset, t.joint_offset_mm, t.seed + 100 * k)
        out.append(t)
    return out
