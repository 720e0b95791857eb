"""Typed, validated configuration for the whole toolkit — the one place where settings live.

Every setting is a pydantic model field with its unit in the name and its allowed range in
the field's constraints. Bad input is refused at the boundary with :class:`ConfigError`,
whose message names the field, the offending value and what is allowed.

Sources: docs/model.md (world), the paper §III and §V-A (state, reward, parameters).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import annotated_types as at
import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo

from envs import limits as L
from envs import map_kinds
from envs.faults import FaultsConfig


class ConfigError(ValueError):
    """A configuration value is not allowed. The message names field, value and range."""


class _Model(BaseModel):
    """Base: unknown fields are refused (typos must not be ignored silently); types are strict
    (a string is not a number, ``"yes"`` or ``1`` is not a bool, a bool is not a number; an int
    is a fine float) and numbers must be finite (no NaN or infinity)."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, strict=True, allow_inf_nan=False
    )


#: A (low, high) pair of finite numbers; a JSON/TOML list is accepted for the pair.
Range = Annotated[
    tuple[Annotated[float, Strict()], Annotated[float, Strict()]], Field(strict=False)
]


#: SUMO's step (s), the traffic decision period of the SUMO backend
#: (``envs.sim.sumo_backend.SUMO_STEP_S``): with ``sim.backend = "sumo"`` the tick must divide it.
SUMO_STEP_S = 0.1


class SimConfig(_Model):
    """Time stepping of the simulation core."""

    dt_s: float = Field(
        0.01, ge=L.DT_MIN_S, le=L.DT_MAX_S, description="physics tick (100 Hz default)"
    )
    max_section_time_s: float = Field(
        900.0,
        ge=1.0,
        le=L.MAX_SECTION_TIME_S,
        description="the base of a section's time wall: a section is cut (end_reason "
        "'time_wall') after this plus 10 × its ETA; one stuck for 300 s ends as 'deadlock'",
    )
    backend: Literal["numba", "sumo"] = Field(
        "numba",
        description="traffic simulator: the built-in kernel, or SUMO (extra [sumo]; "
        "envs.sim.sumo_backend)",
    )

    @model_validator(mode="after")
    def _tick_budget(self) -> SimConfig:
        ticks = math.ceil(self.max_section_time_s / self.dt_s)
        if ticks > L.MAX_SECTION_TICKS:
            raise ValueError(
                f"sim.max_section_time_s / sim.dt_s = {self.max_section_time_s!r} / "
                f"{self.dt_s!r} = {ticks} ticks per section: allowed at most "
                f"{L.MAX_SECTION_TICKS} (the per-section buffer); raise dt_s or lower "
                "max_section_time_s"
            )
        if self.backend == "sumo":
            substeps = round(SUMO_STEP_S / self.dt_s)
            if substeps < 1 or abs(substeps * self.dt_s - SUMO_STEP_S) > 1e-9:
                raise ValueError(
                    f"sim.dt_s = {self.dt_s!r} with sim.backend = 'sumo': the SUMO backend steps "
                    f"every {SUMO_STEP_S} s and needs a tick that divides it; allowed "
                    f"{SUMO_STEP_S} / n, e.g. 0.1, 0.05, 0.025, 0.02, 0.01"
                )
        return self


class MapConfig(_Model):
    """Which map the trips run on: one of the built-in map kinds (:mod:`envs.map_kinds`): a
    generated Town07-like map (``town07``), CARLA's Town07 converted from OpenDRIVE
    (``carla-town07``, shipped; map_seed unused), or a file (``file``)."""

    kind: str = Field(
        "town07",
        description="the map kind: a name in envs.map_kinds.MAP_KIND_NAMES",
        json_schema_extra={"enum": list(map_kinds.MAP_KIND_NAMES)},
    )
    map_seed: int = Field(
        7, ge=0, le=L.SEED_MAX, description="seed of the generated map (same seed, same map)"
    )
    path: str | None = Field(None, description="map file (kind='file')")

    @field_validator("kind")
    @classmethod
    def _known_kind(cls, kind: str) -> str:
        """A kind of the table (read when validating, so a row added at run time counts)."""
        names = map_kinds.MAP_KIND_NAMES
        if kind not in names:
            allowed = ", ".join(repr(n) for n in names)
            raise ValueError(f"map.kind = {kind!r}: not a map kind; allowed {allowed}")
        return kind

    @model_validator(mode="after")
    def _path_for_file(self) -> MapConfig:
        if self.kind == "file" and not self.path:
            raise ValueError("map.path is required when map.kind='file'")
        if self.kind != "file" and self.path:
            raise ValueError(
                f"map.path = {self.path!r} with map.kind = {self.kind!r}: the file would be "
                "ignored; set map.kind = 'file' to load it, or drop map.path"
            )
        return self


class RouteConfig(_Model):
    """The planned route and its checkpoints (paper §III-A)."""

    length_m: float = Field(
        6000.0, ge=L.ROUTE_LENGTH_MIN_M, le=L.ROUTE_LENGTH_MAX_M, description="planned route length"
    )
    checkpoint_spacing_m: float = Field(
        300.0,
        ge=L.CHECKPOINT_SPACING_MIN_M,
        le=L.CHECKPOINT_SPACING_MAX_M,
        description="distance between checkpoints",
    )
    route_seed: int | None = Field(
        None,
        ge=0,
        le=L.SEED_MAX,
        description="fixed route; None draws the route from the trip seed",
    )
    path: str | None = Field(None, description="route file to load instead of planning one")


class TrafficConfig(_Model):
    """Other vehicles (IDM + MOBIL), signals, stop and yield rules."""

    setting_index: int | None = Field(
        None, ge=0, le=9999, description="traffic condition setting; overrides the fields below"
    )
    density_veh_per_km: float = Field(8.0, ge=0.0, le=60.0, description="vehicles per km of route")
    max_vehicles: int = Field(24, ge=0, le=64, description="vehicle slots simulated around the ego")
    desired_speed_factor_mean: float = Field(0.95, gt=0.3, le=1.5)
    desired_speed_factor_std: float = Field(0.08, ge=0.0, le=0.5)
    time_headway_s: Range = Field((1.0, 1.8), description="IDM T range")
    standstill_gap_m: Range = Field((1.5, 3.0), description="IDM s0 range")
    max_accel_mps2: Range = Field((0.8, 1.8), description="IDM a range")
    comfort_decel_mps2: Range = Field((1.5, 2.5), description="IDM b range")
    politeness: float = Field(0.3, ge=0.0, le=1.0, description="MOBIL politeness p")
    lane_change_threshold_mps2: float = Field(0.2, ge=0.0, le=3.0, description="MOBIL Δa_th")
    keep_right_bias_mps2: float = Field(0.2, ge=0.0, le=3.0, description="MOBIL a_bias")
    signal_green_s: Range = Field((15.0, 35.0), description="green duration range")
    signal_red_s: Range = Field((15.0, 35.0), description="red duration range")
    signal_yellow_s: float = Field(3.0, ge=0.0, le=10.0)
    stop_wait_s: float = Field(1.0, ge=0.0, le=10.0, description="dwell at a stop sign")
    yield_speed_mps: float = Field(4.0, ge=0.5, le=15.0, description="approach speed at yield")
    conflict_probability: float = Field(
        0.3, ge=0.0, le=1.0, description="chance that cross traffic forces a wait at stop/yield"
    )
    conflict_wait_s: Range = Field((1.0, 6.0), description="wait for a gap")
    turn_lat_accel_mps2: float = Field(2.0, ge=0.1, le=8.0, description="traffic's curve cap")

    @model_validator(mode="after")
    def _ranges(self) -> TrafficConfig:
        for name, (bottom, top) in TRAFFIC_RANGES.items():
            lo, hi = getattr(self, name)
            if not (bottom <= lo <= hi <= top):
                raise ValueError(
                    f"traffic.{name} = {[lo, hi]}: must be a range {bottom:g} <= low <= high "
                    f"<= {top:g}"
                )
        return self


#: Allowed (smallest low, largest high) of the traffic (low, high) ranges: IDM T (s), s0 (m),
#: a and b (m/s²), signal phases and the conflict wait (s).
TRAFFIC_RANGES: dict[str, tuple[float, float]] = {
    "time_headway_s": (0.1, 10.0),
    "standstill_gap_m": (0.1, 50.0),
    "max_accel_mps2": (0.1, 10.0),
    "comfort_decel_mps2": (0.1, 10.0),
    "signal_green_s": (1.0, 600.0),
    "signal_red_s": (1.0, 600.0),
    "conflict_wait_s": (0.1, 600.0),
}


RoughnessClass = Literal["none", "A", "B", "C", "D", "E"]


class VehicleConfig(_Model):
    """Ego vehicle: longitudinal lag, bicycle geometry, quarter-car suspension."""

    actuator_lag_s: float = Field(0.35, ge=0.001, le=2.0, description="first-order accel lag τ")
    max_brake_mps2: float = Field(8.0, ge=1.0, le=12.0, description="emergency braking")
    wheelbase_m: float = Field(2.8, gt=0.5, le=6.0)
    steering_ratio: float = Field(15.0, gt=1.0, le=30.0, description="steering wheel / road wheel")
    lane_width_m: float = Field(3.5, gt=2.0, le=5.0)
    length_m: float = Field(4.5, gt=1.0, le=20.0, description="vehicle length (all vehicles)")
    roughness: RoughnessClass = Field("none", description="ISO 8608 road class; none disables")
    sprung_mass_kg: float = Field(400.0, ge=50.0, le=5_000.0, description="quarter-car sprung mass")
    unsprung_mass_kg: float = Field(40.0, ge=5.0, le=1_000.0)
    suspension_stiffness_npm: float = Field(20_000.0, ge=1_000.0, le=1e6)
    suspension_damping_nspm: float = Field(1_500.0, ge=10.0, le=1e5)
    tyre_stiffness_npm: float = Field(180_000.0, ge=10_000.0, le=1e7)


class AutopilotConfig(_Model):
    """Cruise autopilot: which level→parameter profile (it sets the lane-change duration too),
    preview and safety layer."""

    profile: str = Field("intended", description="registered profile name (envs.vehicle.profiles)")
    aeb_ttc_s: float = Field(1.2, ge=0.1, le=5.0, description="automatic emergency braking TTC")
    lookahead_m: float = Field(200.0, gt=10.0, le=1000.0, description="preview for curves/stops")


class WristConfig(_Model):
    """Infant wrist mass–spring–damper, per axis (docs/model.md#infant-wrist)."""

    mass_kg: float = Field(0.4, ge=0.01, le=10.0)
    stiffness_npm: float = Field(50.0, ge=0.1, le=10_000.0)
    damping_nspm: float = Field(1.0, ge=0.0, le=1_000.0)
    form: Literal["physical", "paper"] = Field(
        "physical",
        description="physical: α_wrist=(−kx−cẋ)/m; paper: α_car+(−kx−cẋ)/m (counts α_car twice)",
    )


class ImuConfig(_Model):
    """Wrist IMU (samples at the physics rate) and the car's own IMU."""

    noise_std_mps2: float = Field(0.08, ge=0.0, le=5.0, description="white noise per axis")
    bias_std_mps2: float = Field(0.05, ge=0.0, le=5.0, description="per-trip constant bias draw")
    car_noise_std_mps2: float = Field(0.02, ge=0.0, le=5.0, description="car IMU white noise")


class KalmanConfig(_Model):
    """Kalman filter on the wrist state (filterpy designs it; the loop applies its gains)."""

    bias_random_walk_mps2_per_sqrt_s: float = Field(0.002, ge=0.0, le=1.0)
    initial_state_std_m: float = Field(0.01, ge=1e-6, le=1.0)
    initial_bias_std_mps2: float = Field(0.1, ge=1e-6, le=10.0)


class SleepConfig(_Model):
    """Which sleep model wakes the infant, from which signal, and what a wake-up does.

    ``model = "paper"``: max |α_wrist| over ``window_s`` above ``threshold_mps2`` (§V-A).
    ``model = "vdv"``: the vibration dose value (ISO 2631-1:1997 §6.3, m/s^1.75) of |α_wrist|
    over the last ``vdv_window_s`` above ``vdv_threshold_mps175`` (docs/model.md#sleep-and-wake).
    ``on_wake = "terminate"`` ends the episode at the waking section (the paper; training);
    ``"continue"`` drives on to the route's end, resettling the infant at the next checkpoint.
    """

    model: str = Field("paper", description="registered sleep model (envs.infant.sleep)")
    window_s: float = Field(3.0, ge=0.1, le=60.0, description="sliding window (300 samples)")
    threshold_mps2: float = Field(2.0, ge=0.01, le=50.0, description="wake threshold on |α_wrist|")
    signal: Literal["true", "sensed"] = Field("true", description="which wrist signal wakes")
    on_wake: Literal["terminate", "continue"] = Field(
        "terminate",
        description="terminate: end the episode at a wake-up (paper); continue: drive on",
    )
    vdv_window_s: float = Field(
        30.0, ge=0.1, le=600.0, description="vdv model: sliding window of the dose (s)"
    )
    vdv_threshold_mps175: float = Field(
        3.5, ge=0.01, le=100.0, description="vdv model: wake threshold on the VDV (m/s^1.75)"
    )


class RewardConfig(_Model):
    """R(ε) with ε = ETA/ATA (paper §III-C, eq. rewards), and the objective the env's step
    reward serves (``envs.gym.reward``: ``paper`` the checkpoint reward, the wake-up's price
    the episode's end; ``whole_route`` minus ``wake_penalty`` for a section with a wake-up,
    to be driven with ``sleep.on_wake = "continue"``)."""

    eps_threshold: float = Field(0.3, ge=0.0, lt=1.0, description="ε_th: R=0 at or below")
    rise_rate: float = Field(2.0, ge=0.01, le=50.0, description="exponential rise rate β")
    objective: Literal["paper", "whole_route"] = Field(
        "paper", description="paper: the paper's return (a wake-up ends the episode); "
        "whole_route: a wake-up costs wake_penalty wherever it happens")
    wake_penalty: float = Field(
        1.5, ge=0.0, le=100.0,
        description="whole_route: the price of one wake-up, in on-time sections of reward")


class EtaConfig(_Model):
    """How route planning estimates the arrival time at each checkpoint."""

    method: Literal["posted_limits", "posted_limits_with_stops"] = Field(
        "posted_limits_with_stops",
        description="free flow at the posted limits (curve-capped), plus stop-sign dwell if asked",
    )
    curve_lat_accel_mps2: float = Field(2.0, ge=0.1, le=10.0, description="planner's curve cap")


class ShieldConfig(_Model):
    """The comfort shield on the low-level seat (``envs.kernel.shield``;
    docs/model.md#comfort-shield).

    Off by default. On, every ``period_s`` (and whenever the seated controller's command
    changes) it takes the command and returns the closest one under which the wrist's
    longitudinal acceleration, predicted from the Kalman estimate over ``horizon_s`` with the
    command held, stays within ``margin`` × the wake threshold; the hard constraints (stop
    lines, the gap to the leader, the speed bounds ahead) always win. ``preempt_stops``: the
    comfort set also asks that a required stop line ahead can still be met braking at the
    comfortable deceleration the bound allows, so braking starts early instead of hard.
    The same for the point where the lead would stop braking at ``lead_decel_mps2``.
    ``robust``: the bound must hold for a set of wrist models besides the nominal one (the
    nominal × exp(±``robust_spread``) in m, k and c, the 8 corners), each predicted from its
    own wrist state driven by the car's acceleration.
    """

    enabled: bool = Field(False, description="filter the low-level command through the shield")
    margin: float = Field(0.8, gt=0.0, le=1.0, description="comfort bound = wake threshold × this")
    horizon_s: float = Field(1.5, gt=0.0, le=5.0, description="prediction horizon (command held)")
    period_s: float = Field(0.1, gt=0.0, le=1.0, description="decision period (s)")
    check_step_s: float = Field(0.05, gt=0.0, le=0.5, description="prediction sample step (s)")
    preempt_stops: bool = Field(True, description="brake early enough for a comfortable stop")
    lead_decel_mps2: float = Field(
        3.0, gt=0.0, le=12.0, description="preemption: the lead is assumed to brake this hard"
    )
    robust: bool = Field(False, description="bound over 8 corner wrist models besides the nominal")
    robust_spread: float = Field(
        0.2, gt=0.0, le=1.0, description="corner models: nominal m, k, c × exp(±this)"
    )

    @model_validator(mode="after")
    def _steps_fit(self) -> ShieldConfig:
        if self.check_step_s > self.horizon_s:
            raise ValueError(
                f"shield.check_step_s = {self.check_step_s}: above shield.horizon_s = "
                f"{self.horizon_s}; allowed a step at most the horizon"
            )
        if self.horizon_s / self.check_step_s > 200.0 + 1e-9:
            raise ValueError(
                f"shield.horizon_s / shield.check_step_s = {self.horizon_s / self.check_step_s:g}"
                " prediction samples: allowed at most 200"
            )
        return self


MAX_LANE_OCCUPANCY = 0.5  # vehicles + standstill gaps may fill at most this share of a lane


class EnvConfig(_Model):
    """Everything the gymnasium env needs, passed whole at construction."""

    sim: SimConfig = SimConfig()
    map: MapConfig = MapConfig()
    route: RouteConfig = RouteConfig()
    traffic: TrafficConfig = TrafficConfig()
    vehicle: VehicleConfig = VehicleConfig()
    autopilot: AutopilotConfig = AutopilotConfig()
    wrist: WristConfig = WristConfig()
    imu: ImuConfig = ImuConfig()
    kalman: KalmanConfig = KalmanConfig()
    sleep: SleepConfig = SleepConfig()
    reward: RewardConfig = RewardConfig()
    eta: EtaConfig = EtaConfig()
    faults: FaultsConfig = FaultsConfig()  # wearable faults, all off (envs.faults)
    shield: ShieldConfig = ShieldConfig()  # the comfort shield on the low-level seat, off
    history_length: int = Field(5, ge=1, le=64, description="K: state vectors per observation")
    action_type: Literal["continuous", "discrete"] = "continuous"
    record_ticks: bool = Field(False, description="keep per-tick arrays in the trip record")

    @model_validator(mode="after")
    def _brakes_can_stop(self) -> EnvConfig:
        """Every vehicle shares ``vehicle.max_brake_mps2`` (docs/robustness.md): it must reach
        MOBIL's safe deceleration (4 m/s²) and twice the traffic's hardest comfortable
        braking, or followers that plan on braking that hard run into their leads."""
        need = max(4.0, 2.0 * self.traffic.comfort_decel_mps2[1])
        if self.vehicle.max_brake_mps2 < need:
            raise ValueError(
                f"vehicle.max_brake_mps2 = {self.vehicle.max_brake_mps2}: below {need:g} m/s², "
                "the braking that traffic plans on (max(4, 2 × traffic.comfort_decel_mps2 "
                f"high = {self.traffic.comfort_decel_mps2[1]})); every vehicle brakes at most "
                "this hard, so it could not stop behind its lead"
            )
        tr = self.traffic
        if tr.setting_index is None:  # a setting sets its own density (at most 18 veh/km)
            per_vehicle_m = self.vehicle.length_m + tr.standstill_gap_m[1]
            occupancy = tr.density_veh_per_km * per_vehicle_m / 1000.0
            if occupancy > MAX_LANE_OCCUPANCY:
                raise ValueError(
                    f"traffic.density_veh_per_km = {tr.density_veh_per_km}: with "
                    f"vehicle.length_m = {self.vehicle.length_m} and standstill gaps up to "
                    f"{tr.standstill_gap_m[1]} m the vehicles fill {occupancy:.0%} of the "
                    f"lane at standstill; allowed at most {MAX_LANE_OCCUPANCY:.0%} (a jam)"
                )
        return self


_TYPE_WORDS = {
    "int_type": "an integer",
    "int_from_float": "an integer",
    "float_type": "a number",
    "bool_type": "true or false",
    "string_type": "a string",
    "finite_number": "a finite number",
}


def _field_info(model: type[BaseModel], loc: tuple[Any, ...]) -> FieldInfo | None:
    """The field a validation-error location points at (None if it is not a model field)."""
    info = None
    current: Any = model
    for part in loc:
        if not (isinstance(current, type) and issubclass(current, BaseModel)):
            return None if isinstance(part, str) else info
        info = current.model_fields.get(str(part))
        if info is None:
            return None
        current = info.annotation
    return info


def range_text(info: FieldInfo | None) -> str:
    """A field's range from its ``gt``/``ge``/``lt``/``le`` constraints, in interval notation
    (``[0, 10]``, ``(0, inf)``); empty if it has none. Shared by every error message that
    says what a field allows (this module's and :mod:`controllers.mpc.options`)."""
    if info is None:
        return ""
    lo = hi = None
    lo_open = hi_open = False
    for m in info.metadata:
        if isinstance(m, at.Gt):
            lo, lo_open = m.gt, True
        elif isinstance(m, at.Ge):
            lo = m.ge
        elif isinstance(m, at.Lt):
            hi, hi_open = m.lt, True
        elif isinstance(m, at.Le):
            hi = m.le
    if lo is None and hi is None:
        return ""
    left = "(" if lo_open else "["
    right = ")" if hi_open else "]"
    lo_s = "-inf" if lo is None else _num(lo)
    hi_s = "inf" if hi is None else _num(hi)
    return f"{left}{lo_s}, {hi_s}{right}"


def _num(x: Any) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def _loc_text(root: str, loc: tuple[Any, ...]) -> str:
    out = root
    for p in loc:
        if isinstance(p, int):
            out += f"[{p}]"
        elif p != "":
            out = f"{out}.{p}" if out else str(p)
    return out


def format_validation_error(err: ValidationError, model: type[BaseModel], root: str = "") -> str:
    """One line per bad field: ``dotted.field = value: what is wrong; allowed …``."""
    lines = []
    for e in err.errors():
        loc = tuple(e["loc"])
        field = _loc_text(root, loc)
        value = e.get("input")
        msg = e["msg"]
        if e["type"] == "value_error":  # our validators name the field and value themselves
            lines.append(str(e["ctx"]["error"]) if "ctx" in e else msg)
            continue
        if e["type"] == "extra_forbidden":
            msg = "unknown field"
        elif e["type"] in _TYPE_WORDS:
            msg = f"expected {_TYPE_WORDS[e['type']]}, got {type(value).__name__}"
        allowed = range_text(_field_info(model, loc))
        if allowed and e["type"] != "extra_forbidden":
            msg += f"; allowed {allowed}"
        lines.append(f"{field} = {value!r}: {msg}")
    return "invalid configuration:\n  " + "\n  ".join(lines)


def _format_validation_error(err: ValidationError, root: str, model: type[BaseModel]) -> str:
    return format_validation_error(err, model, root)


def _plain(value: Any) -> Any:
    """numpy scalars as Python numbers, tuples as lists (for JSON-like config data)."""
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def build_config(model: type[_Model], data: Any = None, root: str = "", **overrides: Any):
    """Validate ``data`` (a model, a dict, or None) plus keyword overrides into ``model``.

    Keyword overrides may use double underscores for nesting: ``traffic__density_veh_per_km=5``.
    Raises :class:`ConfigError` naming every bad field, its value and what is allowed.
    """
    if data is None:
        merged: dict[str, Any] = {}
    elif isinstance(data, model):
        merged = data.model_dump()
    elif isinstance(data, dict):
        merged = _plain(data)  # deep copy; tuples → lists, numpy scalars → Python numbers
    else:
        raise ConfigError(f"config = {data!r}: expected a {model.__name__}, a dict or None")
    for key, value in overrides.items():
        node = merged
        parts = key.split("__")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"config field {key!r}: {p!r} is not a section")
        node[parts[-1]] = _plain(value)
    try:
        return model.model_validate(merged)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err, root, model)) from None


def make_env_config(config: EnvConfig | dict | None = None, **overrides: Any) -> EnvConfig:
    """An :class:`EnvConfig` from a model, dict or None, plus ``section__field=value`` keywords."""
    return build_config(EnvConfig, config, **overrides)


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a JSON or TOML config file into a dict (validated by the caller's model)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} does not exist")
    text = read_text_file(p, "config")
    if p.suffix.lower() == ".toml":
        import tomllib

        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"config file {str(p)!r} is not valid TOML: {err}") from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ConfigError(f"config file {str(p)!r} is not valid JSON: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"config file {str(p)!r}: top level is a {type(data).__name__}, expected an object "
            "of config sections"
        )
    return data


#: Largest text file read as a config, map, route or profile (bytes).
MAX_TEXT_FILE_BYTES = 256 * 1024 * 1024


def read_text_file(path: str | Path, kind: str) -> str:
    """The UTF-8 text of a ``kind`` file (config, map, route, profile); :class:`ConfigError`
    naming the file if it is missing, not a file, too large or not UTF-8 text."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if not p.is_file():
            raise ConfigError(f"{kind} file {str(p)!r} is not a file")
        if size > MAX_TEXT_FILE_BYTES:
            raise ConfigError(
                f"{kind} file {str(p)!r} is {size} bytes: allowed at most {MAX_TEXT_FILE_BYTES}"
            )
        with p.open("rb") as f:  # bounded: a /proc file can report 0 bytes and never end
            data = f.read(MAX_TEXT_FILE_BYTES + 1)
        if len(data) > MAX_TEXT_FILE_BYTES:
            raise ConfigError(
                f"{kind} file {str(p)!r} is over {MAX_TEXT_FILE_BYTES} bytes: allowed at most "
                f"{MAX_TEXT_FILE_BYTES}"
            )
    except FileNotFoundError:
        raise ConfigError(f"{kind} file {str(p)!r} does not exist") from None
    except OSError as err:
        raise ConfigError(f"{kind} file {str(p)!r} cannot be read: {err.strerror}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{kind} file {str(p)!r} is not UTF-8 text (byte {err.start}: "
            f"{data[err.start : err.start + 1]!r}); expected a JSON {kind} file"
        ) from None
