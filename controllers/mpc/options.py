"""Options of the MPCs (typed, validated like the env config), and the level → weight mapping.

:class:`MpcOptions` holds the options both MPCs share; each solver extends it with its own
(:class:`controllers.mpc.osqp_mpc.OsqpOptions`, :class:`controllers.mpc.casadi_mpc.CasadiOptions`).
They are pydantic models (``extra="forbid"``, ranges as field constraints, as
:mod:`envs.config`); :meth:`MpcOptions.from_kwargs` refuses a bad option with one
:class:`ValueError` that names the option, the value given and the allowed range.

The trade-off knob is the aggressiveness level a ∈ [0, 10] (``ctx.level`` at run time): it
leaves the comfort weights (jerk, wrist) at 1 and raises the ETA-slack and terminal-speed
weights log-linearly, so the ratio schedule/comfort grows monotonically with the level
(:func:`weights_for_level`).
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal, get_args, get_origin

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic.fields import FieldInfo

from envs.config import range_text
from envs.vehicle.profiles import LEVEL_MAX, LEVEL_MIN

#: Cost weights, in the units of the term they multiply (cost is dimensionless):
#: ``jerk`` per (m/s³)²·s, ``wrist`` per (m/s²)²·s (both integrated over the horizon),
#: ``eta_slack`` per m² of ETA shortfall at the horizon end, ``terminal_speed`` per (m/s)² of
#: horizon-end speed below/above the reference, ``soft_l1``/``soft_l2`` per m/s (and squared)
#: of comfort-envelope and v ≥ 0 violation at one step, ``wake_l1``/``wake_l2`` per m/s² (and
#: squared) of wrist acceleration above the wake threshold × margin at one step. The L1 parts
#: make a soft constraint exact (met whenever possible) as long as what pulls against it is
#: weaker; a high level's ETA pull may be stronger — that is the trade-off. The limit profile,
#: the gap and stop lines are hard constraints (:mod:`controllers.mpc.problem`).
WeightName = Literal[
    "jerk",
    "wrist",
    "eta_slack",
    "terminal_speed",
    "soft_l1",
    "soft_l2",
    "wake_l1",
    "wake_l2",
]
WEIGHT_NAMES: tuple[str, ...] = get_args(WeightName)
#: wrist acceleration as the models compute it (:mod:`controllers.mpc.model`)
WristFormName = Literal["physical", "paper"]

#: ETA-slack weight at level 0 and decades gained over the level range 0 → 10.
ETA_WEIGHT_AT_0 = 1e-3
ETA_WEIGHT_DECADES = 4.0
#: terminal-speed weight at level 0 and decades gained over 0 → 10.
TERMINAL_WEIGHT_AT_0 = 0.1
TERMINAL_WEIGHT_DECADES = 2.0
#: horizon length in control periods: allowed range
MIN_STEPS, MAX_STEPS = 5, 200

_FIXED_WEIGHTS: dict[str, float] = {
    "jerk": 1.0,
    "wrist": 1.0,
    "soft_l1": 20.0,
    "soft_l2": 20.0,
    "wake_l1": 5.0,
    "wake_l2": 5.0,
}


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


Weight = Annotated[float, Field(ge=0.0, le=1e6)]


class MpcOptions(BaseModel):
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
    ``oracle``: plan from the TRUE wrist state (``ctx.wrist_state_true``) instead of the Kalman
    estimate every other controller sees — a reference, not a fair competitor; its label says
    so. ``time_budget_s``: wall-clock limit of one solve (s; 0 = none); a solve that runs out
    is a ``time_limit`` fallback. ``max_consecutive_fallbacks``: after this many fallbacks in a
    row the MPC gives up (:class:`envs.vehicle.longitudinal.ControllerGaveUp`) and the trip ends,
    flagged ``controller_failed``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    #: spec-string short names (``mpc-osqp:horizon=6``) → field names
    ALIASES: ClassVar[dict[str, str]] = {"horizon": "horizon_s", "period": "period_s"}

    horizon_s: float = Field(5.0, gt=0.0, le=20.0)
    period_s: float = Field(0.1, gt=0.0, le=1.0)
    level: float = Field(5.0, ge=LEVEL_MIN, le=LEVEL_MAX)
    weights: dict[WeightName, Weight] = Field(default_factory=dict)
    stop_margin_m: float = Field(1.0, ge=0.0, le=10.0)
    wake_margin: float = Field(0.8, gt=0.0, le=1.0)
    max_decel_mps2: float = Field(6.0, ge=0.5, le=12.0)
    jerk_max_mps3: float = Field(10.0, ge=0.5, le=100.0)
    wrist_form: WristFormName = "physical"
    curve_transition_m: float = Field(10.0, ge=0.5, le=100.0)
    oracle: bool = False
    time_budget_s: float = Field(0.0, ge=0.0, le=10.0)
    max_consecutive_fallbacks: int = Field(50, ge=1, le=1_000_000)

    @model_validator(mode="before")
    @classmethod
    def _no_weights_is_empty(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("weights", {}) is None:
            data = {**data, "weights": {}}
        return data

    @model_validator(mode="after")
    def _whole_horizon(self) -> MpcOptions:
        steps = self.horizon_s / self.period_s
        whole = abs(steps - round(steps)) <= 1e-6 * max(steps, 1.0)
        if not (whole and MIN_STEPS <= round(steps) <= MAX_STEPS):
            raise ValueError(
                f"horizon_s = {self.horizon_s!r} with period_s = {self.period_s!r}: allowed a "
                f"whole number of periods, {MIN_STEPS} to {MAX_STEPS} steps"
            )
        return self

    @property
    def horizon_steps(self) -> int:
        """N, the number of control periods in the horizon."""
        return int(round(self.horizon_s / self.period_s))

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> MpcOptions:
        """Validate keyword options; a bad one raises one :class:`ValueError` naming it."""
        try:
            return cls.model_validate(kwargs)
        except ValidationError as err:
            raise ValueError(format_option_errors(err, cls)) from None

    @classmethod
    def from_spec(cls, name: str, opts: dict[str, str]) -> MpcOptions:
        """Validate a spec's ``key=value`` texts (``horizon``/``period`` short names,
        ``w_NAME`` for one cost weight); errors name the controller too."""
        kw: dict[str, Any] = {}
        weights: dict[str, str] = {}
        for key, text in opts.items():
            if key.startswith("w_"):
                weights[key[2:]] = text
            else:
                field = cls.ALIASES.get(key, key)
                if field in kw:  # e.g. horizon=5,horizon_s=6: one option given twice
                    raise ValueError(
                        f"{name}: option {field!r} given twice ({key}={text!r} repeats it; "
                        f"{', '.join(f'{a}' for a, f in cls.ALIASES.items() if f == field)} "
                        f"is short for {field}): give it once"
                    )
                kw[field] = text
        if weights:
            kw["weights"] = weights
        try:
            return cls.model_validate(kw)
        except ValidationError as err:
            raise ValueError(f"{name}: {format_option_errors(err, cls)}") from None

    def weights_at(self, level: float) -> dict[str, float]:
        """Weights at ``level`` with this instance's overrides applied."""
        out = weights_for_level(level)
        out.update(self.weights)
        return out

    def fixed_at(self, level: float) -> MpcOptions:
        """These options as an MPC held at ``level`` drives them: every weight spelled out
        (:meth:`weights_at`), so two option sets that differ only in spelling a weight the
        level gives anyway compare equal. Not for a seat whose level changes (an overridden
        weight no longer follows the level)."""
        return self.model_copy(update={"level": check_level(level),
                                       "weights": self.weights_at(level)})


def check_level(value: Any, name: str = "level") -> float:
    """``value`` as a level in [0, 10]; else a :class:`ValueError` naming it and the range."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = float("nan")
    if not LEVEL_MIN <= x <= LEVEL_MAX:
        raise ValueError(f"{name} = {value!r}: allowed a number in [{LEVEL_MIN}, {LEVEL_MAX}]")
    return x


def _allowed(info: FieldInfo | None) -> str:
    """The allowed values of a field, in words: a range from its constraints or a choice."""
    if info is None:
        return "see the option list"
    if get_origin(info.annotation) is dict:
        return "a mapping (dict), given as a keyword option"
    choices = get_args(info.annotation) if info.annotation is not None else ()
    if choices and all(isinstance(c, str) for c in choices):
        return f"one of {choices}"
    kind = "an integer" if info.annotation is int else "a number"
    interval = range_text(info)
    if not interval:
        return kind if info.annotation in (int, float) else f"a {info.annotation}"
    return f"{kind} in {interval}"


_WEIGHT_INFO = FieldInfo.from_annotation(Weight)


def format_option_errors(err: ValidationError, model: type[BaseModel]) -> str:
    """One line per bad option: ``option = value: allowed …`` (joined by ``; ``)."""
    fields = model.model_fields
    lines: list[str] = []
    for e in err.errors():
        loc = e["loc"]
        value = e.get("input")
        if not loc:  # a model validator (the horizon's whole number of periods)
            lines.append(str(e.get("ctx", {}).get("error", e["msg"])))
            continue
        name = str(loc[0])
        if e["type"] == "extra_forbidden":
            aliases = model.ALIASES if issubclass(model, MpcOptions) else {}
            short = {v: k for k, v in aliases.items()}
            allowed = ", ".join(f"{f} ({short[f]})" if f in short else f for f in fields)
            lines.append(f"{name} = {value!r}: unknown option; allowed options: {allowed}")
        elif name == "weights" and len(loc) >= 2:
            key = loc[1]
            if loc[-1] == "[key]":
                lines.append(f"weights[{key!r}]: unknown weight; allowed one of {WEIGHT_NAMES}")
            else:
                lines.append(f"weights[{key!r}] = {value!r}: allowed {_allowed(_WEIGHT_INFO)}")
        elif name == "weights":
            lines.append(f"weights = {value!r}: allowed a mapping of {WEIGHT_NAMES} to numbers")
        else:
            lines.append(f"{name} = {value!r}: allowed {_allowed(fields.get(name))}")
    return "; ".join(lines)
