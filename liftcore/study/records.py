"""The study's typed records: a pair's figures, its verdict, a finding and a recommendation.

The study works on these; JSON (``results.json``, the pair files) is produced and read only at the
edge, by :meth:`PairRecord.to_dict` / :meth:`PairRecord.from_dict` and their kin, in the layout
results.json has always had.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from typing import Any


class Verdict(enum.StrEnum):
    """A pair's observability verdict (the strings are results.json's)."""

    EXCLUDED = "excluded"
    OBSERVABLE = "observable"
    NOT_OBSERVABLE_COVARIANCE = "not observable (covariance)"
    NOT_DETECTABLE_PBH = "not detectable (PBH)"

    @property
    def flagged(self) -> bool:
        return self in (Verdict.NOT_OBSERVABLE_COVARIANCE, Verdict.NOT_DETECTABLE_PBH)


class Reproduced(enum.StrEnum):
    """Whether a paper finding holds in a study."""

    YES = "yes"
    PARTLY = "partly"
    NO = "no"
    NOT_RUN = "not run"


#: Keys a pair file written by an older liftmon may lack; absent ones are left out again on writing.
_OPTIONAL = ("reason", "channels", "input_channels", "tuning_mismatch", "pbh_observable", "pbh_detectable",
             "pbh_weakest_states", "pbh_weakest_eigenvalue", "pbh_undetectable", "trip_bias", "trip_rmse",
             "nis_mean", "covariance_flagged", "seconds", "rmse_spread", "bias_share", "verdict_votes", "lifts")


@dataclass
class PairRecord:
    """Every figure of one (model, sensor set) pair, or of the same pair aggregated over drawn lifts.

    Dicts are keyed by unknown input (``f_fric_c``, ``f_fric_cw``, ``tau``). ``None`` marks a figure
    the record does not carry (an excluded pair, a single lift's record has no spread).
    """

    model: str
    groups: str
    sensors: str
    sensor_groups: str
    n_states: int
    verdict: Verdict
    pbh_cond: float | None = None
    epsilon: float | None = None
    rmse: dict[str, float] = field(default_factory=dict)
    rmse_relative: dict[str, float] = field(default_factory=dict)
    covariance_growth: dict[str, float] = field(default_factory=dict)
    covariance_information: dict[str, float] = field(default_factory=dict)
    reason: str | None = None  # why an excluded pair is excluded
    channels: list[str] | None = None
    input_channels: list[str] | None = None
    tuning_mismatch: list[float] | None = None
    pbh_observable: bool | None = None
    pbh_detectable: bool | None = None
    pbh_weakest_states: list[str] | None = None
    pbh_weakest_eigenvalue: list[float] | None = None
    pbh_undetectable: list[dict] | None = None  # {"states": [...], "eigenvalue": [re, im] (, "lifts": n)}
    trip_bias: dict[str, list[float]] | None = None  # per trip: mean error while moving
    trip_rmse: dict[str, list[float]] | None = None
    nis_mean: float | None = None  # per channel: ~1 if the filter is consistent
    covariance_flagged: list[str] | None = None
    seconds: float | None = None
    # aggregated over drawn lifts only
    rmse_spread: dict[str, dict] | None = None  # {"min", "max", "lifts": [...]}
    bias_share: dict[str, float] | None = None
    verdict_votes: dict[str, int] | None = None
    lifts: list[dict] | None = None  # each lift's own figures and verdict

    def __post_init__(self) -> None:
        self.verdict = Verdict(self.verdict)

    @property
    def excluded(self) -> bool:
        return self.verdict is Verdict.EXCLUDED

    def to_dict(self) -> dict[str, Any]:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None and f.name in _OPTIONAL:
                continue
            out[f.name] = v.value if isinstance(v, enum.Enum) else v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PairRecord":
        """A record from its JSON form; fields this version does not know (a results.json of another
        version, read by ``study-compare``) are left out, a missing required one is an error."""
        names = {f.name for f in dataclasses.fields(cls)}
        required = {f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
        missing = required - set(d)
        if missing:
            raise ValueError(f"a study pair record lacks {', '.join(sorted(missing))}: {dict(list(d.items())[:4])}")
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class Recommendation:
    rank: int
    model: str
    groups: str
    sensors: str
    reasons: list[str]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Finding:
    """One of the paper's section 4.2 conclusions judged against a study.

    ``figures``: the measured numbers the verdict rests on (JSON-ready); ``statement``: one
    paragraph for the report.
    """

    id: int
    paper: str
    reproduced: Reproduced
    condition: str
    figures: dict[str, Any]
    statement: str

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "paper": self.paper, "reproduced": self.reproduced.value,
                "condition": self.condition, "figures": self.figures, "statement": self.statement}
