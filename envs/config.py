"""Typed, validated configuration for the whole toolkit — the one place where settings live.

Every setting is a pydantic model field with its unit in the name and its allowed range in
the field's constraints. Bad input is refused at the boundary with :class:`ConfigError`,
whose message names the field, the offending value and what is allowed.

Sources: docs/model.md (world), the paper §III and §V-A (state, reward, parameters).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


class ConfigError(ValueError):
    """A configuration value is not allowed. The message names field, value and range."""


class _Model(BaseModel):
    """Base: unknown fields are refused (typos must not be ignored silently)."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class SimConfig(_Model):
    """Time stepping of the simulation core."""

    dt_s: float = Field(0.01, gt=0.0, le=0.1, description="physics tick (100 Hz default)")
    max_section_time_s: float = Field(
        900.0, gt=0.0, description="a section not finished after this long is cut (timeout)"
    )


class MapConfig(_Model):
    """Which map the trips run on: a generated Town07-like map, or a file."""

    kind: Literal["town07", "file"] = "town07"
    map_seed: int = Field(7, ge=0, description="seed of the generated map (same seed, same map)")
    path: str | None = Field(None, description="map file (kind='file')")

    @model_validator(mode="after")
    def _path_for_file(self) -> MapConfig:
        if self.kind == "file" and not self.path:
            raise ValueError("map.path is required when map.kind='file'")
        return self


class RouteConfig(_Model):
    """The planned route and its checkpoints (paper §III-A)."""

    length_m: float = Field(6000.0, ge=200.0, le=100_000.0, description="planned route length")
    checkpoint_spacing_m: float = Field(
        300.0, ge=50.0, le=10_000.0, description="distance between checkpoints"
    )
    route_seed: int | None = Field(
        None, ge=0, description="fixed route; None draws the route from the trip seed"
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
    time_headway_s: tuple[float, float] = Field((1.0, 1.8), description="IDM T range")
    standstill_gap_m: tuple[float, float] = Field((1.5, 3.0), description="IDM s0 range")
    max_accel_mps2: tuple[float, float] = Field((0.8, 1.8), description="IDM a range")
    comfort_decel_mps2: tuple[float, float] = Field((1.5, 2.5), description="IDM b range")
    politeness: float = Field(0.3, ge=0.0, le=1.0, description="MOBIL politeness p")
    lane_change_threshold_mps2: float = Field(0.2, ge=0.0, le=3.0, description="MOBIL Δa_th")
    keep_right_bias_mps2: float = Field(0.2, ge=0.0, le=3.0, description="MOBIL a_bias")
    signal_green_s: tuple[float, float] = Field((15.0, 35.0), description="green duration range")
    signal_red_s: tuple[float, float] = Field((15.0, 35.0), description="red duration range")
    signal_yellow_s: float = Field(3.0, ge=0.0, le=10.0)
    stop_wait_s: float = Field(1.0, ge=0.0, le=10.0, description="dwell at a stop sign")
    yield_speed_mps: float = Field(4.0, gt=0.0, le=15.0, description="approach speed at yield")
    conflict_probability: float = Field(
        0.3, ge=0.0, le=1.0, description="chance that cross traffic forces a wait at stop/yield"
    )
    conflict_wait_s: tuple[float, float] = Field((1.0, 6.0), description="wait for a gap")
    turn_lat_accel_mps2: float = Field(2.0, gt=0.0, le=8.0, description="traffic's curve cap")

    @model_validator(mode="after")
    def _ranges(self) -> TrafficConfig:
        for name in (
            "time_headway_s",
            "standstill_gap_m",
            "max_accel_mps2",
            "comfort_decel_mps2",
            "signal_green_s",
            "signal_red_s",
            "conflict_wait_s",
        ):
            lo, hi = getattr(self, name)
            if not (0.0 < lo <= hi):
                raise ValueError(f"traffic.{name} = {(lo, hi)} must be a range 0 < low <= high")
        return self


RoughnessClass = Literal["none", "A", "B", "C", "D", "E"]


class VehicleConfig(_Model):
    """Ego vehicle: longitudinal lag, bicycle geometry, quarter-car suspension."""

    actuator_lag_s: float = Field(0.35, gt=0.0, le=2.0, description="first-order accel lag τ")
    max_brake_mps2: float = Field(8.0, gt=0.0, le=12.0, description="emergency braking")
    wheelbase_m: float = Field(2.8, gt=0.5, le=6.0)
    steering_ratio: float = Field(15.0, gt=1.0, le=30.0, description="steering wheel / road wheel")
    lane_width_m: float = Field(3.5, gt=2.0, le=5.0)
    length_m: float = Field(4.5, gt=1.0, le=20.0, description="vehicle length (all vehicles)")
    roughness: RoughnessClass = Field("none", description="ISO 8608 road class; none disables")
    sprung_mass_kg: float = Field(400.0, gt=0.0, description="quarter-car sprung mass")
    unsprung_mass_kg: float = Field(40.0, gt=0.0)
    suspension_stiffness_npm: float = Field(20_000.0, gt=0.0)
    suspension_damping_nspm: float = Field(1_500.0, gt=0.0)
    tyre_stiffness_npm: float = Field(180_000.0, gt=0.0)


class AutopilotConfig(_Model):
    """Cruise autopilot: which level→parameter profile (it sets the lane-change duration too),
    preview and safety layer."""

    profile: str = Field("intended", description="registered profile name (envs.profiles)")
    aeb_ttc_s: float = Field(1.2, gt=0.0, le=5.0, description="automatic emergency braking TTC")
    lookahead_m: float = Field(200.0, gt=10.0, le=1000.0, description="preview for curves/stops")


class WristConfig(_Model):
    """Infant wrist mass–spring–damper, per axis (docs/model.md#infant-wrist)."""

    mass_kg: float = Field(0.4, gt=0.0, le=10.0)
    stiffness_npm: float = Field(50.0, gt=0.0, le=10_000.0)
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
    initial_state_std_m: float = Field(0.01, gt=0.0, le=1.0)
    initial_bias_std_mps2: float = Field(0.1, gt=0.0, le=10.0)


class SleepConfig(_Model):
    """Which sleep model wakes the infant, from which signal, and what a wake-up does.

    ``model = "paper"``: max |α_wrist| over ``window_s`` above ``threshold_mps2`` (§V-A).
    ``model = "vdv"``: the vibration dose value (ISO 2631-1:1997 §6.3, m/s^1.75) of |α_wrist|
    over the last ``vdv_window_s`` above ``vdv_threshold_mps175`` (docs/model.md#sleep-and-wake).
    ``on_wake = "terminate"`` ends the episode at the waking section (the paper; training);
    ``"continue"`` drives on to the route's end, resettling the infant at the next checkpoint.
    """

    model: str = Field("paper", description="registered sleep model (envs.sleep)")
    window_s: float = Field(3.0, gt=0.0, le=60.0, description="sliding window (300 samples)")
    threshold_mps2: float = Field(2.0, gt=0.0, le=50.0, description="wake threshold on |α_wrist|")
    signal: Literal["true", "sensed"] = Field("true", description="which wrist signal wakes")
    on_wake: Literal["terminate", "continue"] = Field(
        "terminate",
        description="terminate: end the episode at a wake-up (paper); continue: drive on",
    )
    vdv_window_s: float = Field(
        30.0, gt=0.0, le=600.0, description="vdv model: sliding window of the dose (s)"
    )
    vdv_threshold_mps175: float = Field(
        3.5, gt=0.0, le=100.0, description="vdv model: wake threshold on the VDV (m/s^1.75)"
    )


class RewardConfig(_Model):
    """R(ε) with ε = ETA/ATA (paper §III-C, eq. rewards)."""

    eps_threshold: float = Field(0.3, ge=0.0, lt=1.0, description="ε_th: R=0 at or below")
    rise_rate: float = Field(2.0, gt=0.0, le=50.0, description="exponential rise rate β")


class EtaConfig(_Model):
    """How route planning estimates the arrival time at each checkpoint."""

    method: Literal["posted_limits", "posted_limits_with_stops"] = Field(
        "posted_limits_with_stops",
        description="free flow at the posted limits (curve-capped), plus stop-sign dwell if asked",
    )
    curve_lat_accel_mps2: float = Field(2.0, gt=0.0, le=10.0, description="planner's curve cap")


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
    history_length: int = Field(5, ge=1, le=64, description="K: state vectors per observation")
    action_type: Literal["continuous", "discrete"] = "continuous"
    record_ticks: bool = Field(False, description="keep per-tick arrays in the trip record")


def _format_validation_error(err: ValidationError, root: str) -> str:
    lines = []
    for e in err.errors():
        field = ".".join(str(p) for p in (root, *e["loc"]) if p != "")
        value = e.get("input")
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown field"
        lines.append(f"{field} = {value!r}: {msg}")
    return "invalid configuration:\n  " + "\n  ".join(lines)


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
        merged = json.loads(json.dumps(data, default=list))  # deep copy, tuples → lists
    else:
        raise ConfigError(f"config = {data!r}: expected a {model.__name__}, a dict or None")
    for key, value in overrides.items():
        node = merged
        parts = key.split("__")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"config field {key!r}: {p!r} is not a section")
        node[parts[-1]] = value
    try:
        return model.model_validate(merged)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err, root)) from None


def make_env_config(config: EnvConfig | dict | None = None, **overrides: Any) -> EnvConfig:
    """An :class:`EnvConfig` from a model, dict or None, plus ``section__field=value`` keywords."""
    return build_config(EnvConfig, config, **overrides)


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a JSON or TOML config file into a dict (validated by the caller's model)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} does not exist")
    text = p.read_text()
    if p.suffix.lower() == ".toml":
        import tomllib

        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"config file {str(p)!r} is not valid TOML: {err}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(f"config file {str(p)!r} is not valid JSON: {err}") from None
