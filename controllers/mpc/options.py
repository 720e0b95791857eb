"""Options of the MPCs, their validation, and the level → weight mapping.

Every option is refused with a :class:`ValueError` that names the option, the value given and
the allowed range. The trade-off knob is the aggressiveness level a ∈ [0, 10]
(``ctx.level`` at run time): it leaves the comfort weights (jerk, wrist) at 1 and raises the
ETA-slack and terminal-speed weights log-linearly, so the ratio schedule/comfort grows
monotonically with the level (:func:`weights_for_level`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from controllers.mpc.model import WRIST_FORMS
from envs.profiles import LEVEL_MAX, LEVEL_MIN

#: Cost weights, in the units of the term they multiply (cost is dimensionless):
#: ``jerk`` per (m/s³)²·s, ``wrist`` per (m/s²)²·s (both integrated over the horizon),
#: ``eta_slack`` per m² of ETA shortfall at the horizon end, ``terminal_speed`` per (m/s)² of
#: horizon-end speed below/above the reference, ``soft_l1``/``soft_l2`` per m/s (and squared)
#: of comfort-envelope and v ≥ 0 violation at one step, ``wake_l1``/``wake_l2`` per m/s² (and
#: squared) of wrist acceleration above the wake threshold × margin at one step. The L1 parts
#: make a soft constraint exact (met whenever possible) as long as what pulls against it is
#: weaker; a high level's ETA pull may be stronger — that is the trade-off. The limit profile,
#: the gap and stop lines are hard constraints (:mod:`controllers.mpc.problem`).
WEIGHT_NAMES: tuple[str, ...] = (
    "jerk",
    "wrist",
    "eta_slack",
    "terminal_speed",
    "soft_l1",
    "soft_l2",
    "wake_l1",
    "wake_l2",
)

#: ETA-slack weight at level 0 and decades gained over the level range 0 → 10.
ETA_WEIGHT_AT_0 = 1e-3
ETA_WEIGHT_DECADES = 4.0
#: terminal-speed weight at level 0 and decades gained over 0 → 10.
TERMINAL_WEIGHT_AT_0 = 0.1
TERMINAL_WEIGHT_DECADES = 2.0

_FIXED_WEIGHTS: dict[str, float] = {
    "jerk": 1.0,
    "wrist": 1.0,
    "soft_l1": 20.0,
    "soft_l2": 20.0,
    "wake_l1": 5.0,
    "wake_l2": 5.0,
}


def _check_level(level: float, name: str = "level") -> float:
    try:
        value = float(level)
    except (TypeError, ValueError):
        raise ValueError(
            f"{name} = {level!r}: allowed a number in [{LEVEL_MIN}, {LEVEL_MAX}]"
        ) from None
    if not (LEVEL_MIN <= value <= LEVEL_MAX):
        raise ValueError(f"{name} = {level!r}: allowed [{LEVEL_MIN}, {LEVEL_MAX}]")
    return value


def weights_for_level(level: float) -> dict[str, float]:
    """Cost weights at aggressiveness ``level`` ∈ [0, 10] (values outside are clipped).

    eta_slack = 1e-3 · 10^(0.4 a)  (1e-3 … 10 per m²),
    terminal_speed = 0.1 · 10^(0.2 a)  (0.1 … 10 per (m/s)²),
    jerk = wrist = 1; soft-constraint penalties fixed. Both rising weights are strictly
    increasing in a, so a higher level never weighs comfort more relative to schedule.
    """
    a = min(max(float(level), LEVEL_MIN), LEVEL_MAX) / LEVEL_MAX
    out = dict(_FIXED_WEIGHTS)
    out["eta_slack"] = ETA_WEIGHT_AT_0 * 10.0 ** (ETA_WEIGHT_DECADES * a)
    out["terminal_speed"] = TERMINAL_WEIGHT_AT_0 * 10.0 ** (TERMINAL_WEIGHT_DECADES * a)
    return out


def _range_check(name: str, value: Any, lo: float, hi: float, *, lo_open: bool = False) -> float:
    lo_txt = "(" if lo_open else "["
    allowed = f"{lo_txt}{lo}, {hi}]"
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} = {value!r}: allowed a number in {allowed}") from None
    ok = math.isfinite(x) and (x > lo if lo_open else x >= lo) and x <= hi
    if not ok:
        raise ValueError(f"{name} = {value!r}: allowed {allowed}")
    return x


@dataclass(frozen=True)
class MpcOptions:
    """Options shared by both MPCs (SI units).

    ``horizon_s`` must be a whole number of ``period_s`` steps (5 … 200 steps).
    ``level`` is what the :class:`controllers.mpc.controller.MpcController` wrapper returns
    from ``act``; the low-level MPC itself reads the level from ``ctx.level`` every tick.
    ``weights`` overrides individual cost weights (names in :data:`WEIGHT_NAMES`); an
    overridden weight no longer follows the level. ``stop_margin_m``: the front stops this far
    before a stop line. ``wake_margin``: the wrist bound is wake threshold × this.
    ``max_decel_mps2`` / ``jerk_max_mps3``: hard command bounds (the level's
    ``max_accel_mps2`` bounds the other side). ``wrist_form``: "physical" or "paper"
    (:mod:`controllers.mpc.model`). ``curve_transition_m``: length of the linear curvature
    ramp the nonlinear MPC assumes at each curvature step of the preview (match the env's).
    """

    horizon_s: float = 5.0
    period_s: float = 0.1
    level: float = 5.0
    weights: Mapping[str, float] = field(default_factory=dict)
    stop_margin_m: float = 1.0
    wake_margin: float = 0.8
    max_decel_mps2: float = 6.0
    jerk_max_mps3: float = 10.0
    wrist_form: str = "physical"
    curve_transition_m: float = 10.0

    def __post_init__(self) -> None:
        period = _range_check("period_s", self.period_s, 0.0, 1.0, lo_open=True)
        horizon = _range_check("horizon_s", self.horizon_s, 0.0, 20.0, lo_open=True)
        steps = horizon / period
        if abs(steps - round(steps)) > 1e-6 * max(steps, 1.0) or not (5 <= round(steps) <= 200):
            raise ValueError(
                f"horizon_s = {self.horizon_s!r} with period_s = {self.period_s!r}: allowed a "
                "whole number of periods, 5 to 200 steps"
            )
        _check_level(self.level)
        _range_check("stop_margin_m", self.stop_margin_m, 0.0, 10.0)
        _range_check("wake_margin", self.wake_margin, 0.0, 1.0, lo_open=True)
        _range_check("max_decel_mps2", self.max_decel_mps2, 0.5, 12.0)
        _range_check("jerk_max_mps3", self.jerk_max_mps3, 0.5, 100.0)
        _range_check("curve_transition_m", self.curve_transition_m, 0.5, 100.0)
        if self.wrist_form not in WRIST_FORMS:
            raise ValueError(f"wrist_form = {self.wrist_form!r}: allowed {WRIST_FORMS}")
        if not isinstance(self.weights, Mapping):
            raise ValueError(
                f"weights = {self.weights!r}: allowed a mapping of {WEIGHT_NAMES} to numbers"
            )
        for key, value in self.weights.items():
            if key not in WEIGHT_NAMES:
                raise ValueError(f"weights[{key!r}] = {value!r}: unknown; allowed {WEIGHT_NAMES}")
            _range_check(f"weights[{key!r}]", value, 0.0, 1e6)
        object.__setattr__(self, "weights", {k: float(v) for k, v in self.weights.items()})

    @property
    def horizon_steps(self) -> int:
        """N, the number of control periods in the horizon."""
        return int(round(self.horizon_s / self.period_s))

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> MpcOptions:
        """Build from keyword options, refusing unknown names with a :class:`ValueError`."""
        allowed = tuple(f.name for f in fields(cls))
        for key, value in kwargs.items():
            if key not in allowed:
                raise ValueError(f"{key} = {value!r}: unknown option; allowed {allowed}")
        weights = kwargs.get("weights")
        if weights is None:
            kwargs["weights"] = {}
        return cls(**kwargs)

    def weights_at(self, level: float) -> dict[str, float]:
        """Weights at ``level`` with this instance's overrides applied."""
        out = weights_for_level(level)
        out.update(self.weights)
        return out
