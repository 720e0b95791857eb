"""Aggressiveness profiles: how a level a ∈ [0, 10] becomes autopilot parameters.

The paper (§V-A) maps a level to CARLA Traffic Manager settings: speed difference
P_s = 1.5a %, following distance P_d = 6.0 − 0.4a m, path update interval
P_u = 1000 − 70a ms, auto lane change P_a = [a ≥ 2], keep right P_r = 100 − 10a %, and says
higher levels raise the acceleration bound and overtake sooner.

In CARLA a *positive* speed difference means *slower* than the limit, so the literal
mapping makes aggressive levels slower (docs/model.md#aggressiveness-profiles). Two profiles ship:

* ``carla-literal``: target speed = limit × (1 − P_s/100), as CARLA reads the paper;
* ``intended`` (default): target speed = limit × (1 + P_s/100), faster with a, as the paper's
  text ("a higher aggressiveness level ... enhances travel efficiency") requires.

Profiles are data (:class:`LinearProfile`): each number is interpolated linearly between its
value at level 0 and at level 10. Users add their own with :func:`register_profile` or by
naming a JSON file (``autopilot.profile = "my_profile.json"``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError

from envs.config import ConfigError, format_validation_error, read_text_file

LEVEL_MIN = 0.0
LEVEL_MAX = 10.0

# Order of the parameters in the float64 vector the compiled kernel reads.
PARAM_NAMES = (
    "speed_factor",
    "following_distance_m",
    "decision_period_s",
    "auto_lane_change",
    "keep_right_prob",
    "max_accel_mps2",
    "comfort_decel_mps2",
    "curve_lat_accel_mps2",
    "time_headway_s",
    "overtake_threshold_mps2",
    "politeness",
    "lane_change_duration_s",
)
P = {name: i for i, name in enumerate(PARAM_NAMES)}


@dataclass(frozen=True)
class AutopilotParams:
    """Autopilot parameters at one level (SI units)."""

    speed_factor: float  # target speed / posted limit
    following_distance_m: float  # P_d: standstill gap to the lead vehicle
    decision_period_s: float  # P_u: command held between decisions
    auto_lane_change: bool  # P_a
    keep_right_prob: float  # P_r / 100: chance per decision to return right when free
    max_accel_mps2: float  # upper bound on commanded acceleration
    comfort_decel_mps2: float  # planned braking deceleration
    curve_lat_accel_mps2: float  # curve speed = sqrt(a_lat / |κ|)
    time_headway_s: float  # desired time gap to the lead vehicle
    overtake_threshold_mps2: float  # MOBIL incentive threshold: lower overtakes sooner
    politeness: float  # MOBIL politeness
    lane_change_duration_s: float

    def as_array(self) -> np.ndarray:
        return np.array([float(getattr(self, n)) for n in PARAM_NAMES], dtype=np.float64)


Pair = tuple[float, float]


def _pair(ge: float, le: float, gt: float | None = None) -> object:
    """A (level 0, level 10) pair type: finite numbers (not strings or bools) in [ge, le]
    (or (gt, le]); a JSON list is accepted for the pair."""
    bound = Field(gt=gt, le=le) if gt is not None else Field(ge=ge, le=le)
    one = Annotated[float, Strict(), bound]
    return Annotated[tuple[one, one], Field(strict=False)]


class LinearProfile(BaseModel):
    """Each numeric parameter as (value at level 0, value at level 10), linear in between.

    Bounds (both ends): speed_factor (0, 2]; following_distance_m [0, 100]; decision_period_s
    [0, 10]; keep_right_prob and politeness [0, 1]; accelerations [0, 10] m/s²; time_headway_s
    [0, 10]; lane_change_duration_s [0, 30].
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    name: str = Field(..., min_length=1, max_length=200)
    description: str = Field("", max_length=10_000)
    speed_factor: _pair(0.0, 2.0, gt=0.0) = Field(..., description="target speed / limit")
    following_distance_m: _pair(0.0, 100.0) = (6.0, 2.0)
    decision_period_s: _pair(0.0, 10.0) = (1.0, 0.3)
    auto_lane_change_min_level: float = Field(2.0, ge=0.0, le=11.0)
    keep_right_prob: _pair(0.0, 1.0) = (1.0, 0.0)
    max_accel_mps2: _pair(0.0, 10.0) = (0.5, 2.5)
    comfort_decel_mps2: _pair(0.0, 10.0) = (0.6, 2.6)
    curve_lat_accel_mps2: _pair(0.0, 10.0) = (1.0, 2.6)
    time_headway_s: _pair(0.0, 10.0) = (2.0, 0.8)
    overtake_threshold_mps2: _pair(0.0, 10.0) = (1.0, 0.05)
    politeness: _pair(0.0, 1.0) = (0.5, 0.0)
    lane_change_duration_s: _pair(0.0, 30.0) = (6.0, 3.0)

    def params(self, level: float) -> AutopilotParams:
        """Parameters at ``level`` (clipped to [0, 10])."""
        a = float(np.clip(level, LEVEL_MIN, LEVEL_MAX))
        w = a / LEVEL_MAX

        def lerp(pair: Pair) -> float:
            return pair[0] + (pair[1] - pair[0]) * w

        return AutopilotParams(
            speed_factor=lerp(self.speed_factor),
            following_distance_m=max(lerp(self.following_distance_m), 0.5),
            decision_period_s=max(lerp(self.decision_period_s), 0.0),
            auto_lane_change=a >= self.auto_lane_change_min_level,
            keep_right_prob=float(np.clip(lerp(self.keep_right_prob), 0.0, 1.0)),
            max_accel_mps2=max(lerp(self.max_accel_mps2), 0.05),
            comfort_decel_mps2=max(lerp(self.comfort_decel_mps2), 0.1),
            curve_lat_accel_mps2=max(lerp(self.curve_lat_accel_mps2), 0.1),
            time_headway_s=max(lerp(self.time_headway_s), 0.1),
            overtake_threshold_mps2=lerp(self.overtake_threshold_mps2),
            politeness=lerp(self.politeness),
            lane_change_duration_s=max(lerp(self.lane_change_duration_s), 1.0),
        )


CARLA_LITERAL = LinearProfile(
    name="carla-literal",
    description="paper's mapping read as CARLA does: P_s>0 drives slower than the limit",
    speed_factor=(1.0, 0.85),
)
INTENDED = LinearProfile(
    name="intended",
    description="paper's mapping, speed difference signed as the text intends: faster with a",
    speed_factor=(1.0, 1.15),
)

_REGISTRY: dict[str, LinearProfile] = {p.name: p for p in (INTENDED, CARLA_LITERAL)}


def register_profile(profile: LinearProfile, *, overwrite: bool = False) -> None:
    """Make ``profile`` available by its name (``autopilot.profile = profile.name``)."""
    if profile.name in _REGISTRY and not overwrite:
        raise ValueError(f"profile {profile.name!r} already exists; pass overwrite=True")
    _REGISTRY[profile.name] = profile


def available_profiles() -> list[str]:
    return sorted(_REGISTRY)


def get_profile(name: str) -> LinearProfile:
    """A registered profile by name, or one loaded from a ``.json`` file path."""
    if name.endswith(".json"):
        path = Path(name)
        if not path.is_file():
            raise ConfigError(f"autopilot.profile = {name!r}: file does not exist")
        text = read_text_file(path, "profile")
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ConfigError(
                f"autopilot.profile = {name!r}: profile file is not valid JSON: {err}"
            ) from None
        try:
            return LinearProfile.model_validate(data)
        except ValidationError as err:
            msg = format_validation_error(err, LinearProfile).replace(
                "invalid configuration:", "invalid profile file:"
            )
            raise ConfigError(f"autopilot.profile = {name!r}: {msg}") from None
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ConfigError(
            f"autopilot.profile = {name!r}: unknown; available: {available_profiles()} "
            "or a path to a .json profile"
        ) from None
