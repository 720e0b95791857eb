"""Trip set-up and section driving: the numba simulation backend.

Data flow: config + trip seed → :class:`Scenario` (route, signals, drivers, road, sensor
bias, random streams; all drawn from the seed) → :class:`NumbaBackend` drives one section at
a time through the compiled kernel (:mod:`envs.kernel`) → :class:`SectionResult` (per-tick
signals of the section by name (:mod:`envs.schema`), arrival time, safety counters).

The backend interface (:class:`SimulationBackend`) is what the gymnasium env talks to, so an
external traffic simulator can drive the same env.
"""

from __future__ import annotations

import copy
import functools
import json
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from envs import kernel as K
from envs.config import EnvConfig, ImuConfig, KalmanConfig, VehicleConfig, WristConfig
from envs.faults import buffer_length as fault_buffer_length
from envs.faults import draw_wrist_params
from envs.faults import kernel_globals as fault_globals
from envs.infant.kalman import KalmanDesign, design_wrist_kalman
from envs.infant.wrist import discrete_wrist
from envs.linear import DiscreteLTI
from envs.maps.eta import checkpoint_etas
from envs.maps.planner import RoadMap, build_route, clear_map_cache
from envs.maps.route import CONTROLS, MANEUVERS, Route, RouteArrays
from envs.schema import SectionTicks
from envs.settings import apply_setting
from envs.vehicle.longitudinal import ControllerGaveUp, LongitudinalContext, LongitudinalController
from envs.vehicle.profiles import AutopilotParams, LinearProfile, get_profile
from envs.vehicle.roughness import discrete_quarter_car, road_profile

ROAD_DX_M = 0.05  # road-profile grid step (m)
WINDOW_BEHIND_M = 150.0
WINDOW_AHEAD_M = 600.0
LEAVE_PROBABILITY = 0.25  # chance that a traffic vehicle turns off at a junction
SAFE_DECEL_MPS2 = 4.0  # MOBIL safety criterion
YIELD_ZONE_M = (15.0, 5.0)  # yield speed applies this far before / after the line
PREVIEW_M = 300.0  # map preview (segments) handed to external low-level controllers


# ============================================================================================
# models per configuration (cached: they depend only on the config)
# ============================================================================================
@dataclass(frozen=True)
class WorldModels:
    wrist: DiscreteLTI
    kalman: KalmanDesign
    quarter_car: DiscreteLTI
    profile: LinearProfile


@functools.lru_cache(maxsize=16)
def _wrist_models_cached(
    dt_s: float, wrist_json: str, imu_json: str, kalman_json: str
) -> tuple[DiscreteLTI, KalmanDesign]:
    wrist = WristConfig.model_validate_json(wrist_json)
    imu = ImuConfig.model_validate_json(imu_json)
    kalman = KalmanConfig.model_validate_json(kalman_json)
    return discrete_wrist(wrist, dt_s), design_wrist_kalman(wrist, imu, kalman, dt_s)


@functools.lru_cache(maxsize=16)
def _quarter_car_cached(dt_s: float, vehicle_json: str) -> DiscreteLTI:
    return discrete_quarter_car(VehicleConfig.model_validate_json(vehicle_json), dt_s)


def world_models(cfg: EnvConfig) -> WorldModels:
    """The models of a configuration, each keyed by only what it depends on (the tick and the
    wrist, IMU and filter settings; the tick and the vehicle): trips that differ in traffic
    share them, and the filter design (up to 0.4 s) is not redone for a new vehicle."""
    dt = float(cfg.sim.dt_s)
    wrist, kalman = _wrist_models_cached(
        dt, cfg.wrist.model_dump_json(), cfg.imu.model_dump_json(), cfg.kalman.model_dump_json()
    )
    return WorldModels(
        wrist=wrist,
        kalman=kalman,
        quarter_car=_quarter_car_cached(dt, cfg.vehicle.model_dump_json()),
        profile=get_profile(cfg.autopilot.profile),
    )


# ============================================================================================
# the trip scenario: everything drawn from the trip seed
# ============================================================================================
@dataclass
class Scenario:
    """One trip's fixed facts. Same config and seed → identical scenario, whatever drives it."""

    trip_seed: int
    road_map: RoadMap
    route: Route
    arrays: RouteArrays  # kernel arrays (with yield speed zones cut in)
    signals: np.ndarray  # (n_jct, 4): green, yellow, red, offset (s)
    dwell_s: np.ndarray  # (n_jct,): required standstill at the line (0: none)
    drivers: np.ndarray  # (n, 5): desired-speed factor, T, s0, a, b
    road_z_m: np.ndarray
    imu_bias_mps2: np.ndarray  # (3,)
    rng_state: np.ndarray  # uint64 (3,): traffic, sensor, ego streams
    eta_s: np.ndarray  # ETA at each checkpoint (s from trip start)
    initial_vehicles: np.ndarray
    #: uint64 (1,): the wearable-fault stream (envs.faults), its own so that faults leave
    #: every other draw of the trip as it is
    fault_rng_state: np.ndarray = field(default_factory=lambda: np.ones(1, dtype=np.uint64))
    #: the infant's true wrist (m kg, k N/m, c N·s/m); the filter keeps the config's nominal
    wrist_params: tuple[float, float, float] | None = None


def _insert_speed_zones(a: RouteArrays, zones: list[tuple[float, float, float]]) -> RouteArrays:
    """Cut segments at zone ends; inside a zone the limit is min(limit, zone limit)."""
    if not zones:
        return a
    cuts = set(a.seg_start_m.tolist()) | {a.length_m}
    for lo, hi, _ in zones:
        for c in (lo, hi):
            if 0.0 < c < a.length_m:
                cuts.add(c)
    bounds = np.array(sorted(cuts))
    starts, ends = bounds[:-1], bounds[1:]
    keep = ends - starts > 1e-6
    starts, ends = starts[keep], ends[keep]
    mids = 0.5 * (starts + ends)
    idx = np.searchsorted(a.seg_end_m, mids, side="right")
    idx = np.minimum(idx, len(a.seg_end_m) - 1)
    limit = a.seg_limit_mps[idx].copy()
    for lo, hi, v in zones:
        inside = (mids > lo) & (mids < hi)
        limit[inside] = np.minimum(limit[inside], v)
    return RouteArrays(
        seg_start_m=starts,
        seg_end_m=ends,
        seg_curvature_1pm=a.seg_curvature_1pm[idx].copy(),
        seg_limit_mps=limit,
        seg_lanes=a.seg_lanes[idx].copy(),
        jct_s_m=a.jct_s_m,
        jct_control=a.jct_control,
        jct_maneuver=a.jct_maneuver,
        checkpoints_m=a.checkpoints_m,
        length_m=a.length_m,
    )


@functools.lru_cache(maxsize=512)
def _route_cached(
    map_json: str, route_json: str, setting_index: int | None, trip_seed: int
) -> tuple[RoadMap, Route]:
    """Planned routes are immutable: a (setting, trip seed) met again (a training pool) reuses
    its route. Keyed by all a route depends on: map, route config, setting and seed."""
    cfg = EnvConfig.model_validate(
        {
            "map": json.loads(map_json),
            "route": json.loads(route_json),
            "traffic": {"setting_index": setting_index},
        }
    )
    return build_route(cfg, trip_seed)


def clear_file_caches() -> None:
    """Forget the maps and planned routes cached in this process. They are keyed by the
    config's text, so a caller that sees a map or route file's *contents* change (the runner
    hashes them) clears them before the next trip."""
    _route_cached.cache_clear()
    clear_map_cache()


def _trip_streams(trip_seed: int, setting: int) -> list[np.random.SeedSequence]:
    """The eight independent random streams of one trip (``setting``: −1 for none)."""
    return np.random.SeedSequence([int(trip_seed), setting + 1, 0x51EE9]).spawn(8)


#: :func:`build_scenario`'s stream that draws the road profile and nothing else.
_ROAD_STREAM = 4


@functools.lru_cache(maxsize=128)
def _road_cached(road_class: str, length_m: float, trip_seed: int, setting: int) -> np.ndarray:
    """A trip's road heights (m), drawn from its own road stream, so a trip met again (a
    training pool's, or the same trip for every controller in one process) reuses them bit
    for bit instead of repeating the inverse FFT, most of a rough-road reset. Keyed by all
    the draw depends on; callers get a copy (:func:`trip_road_profile`)."""
    rng = np.random.default_rng(_trip_streams(trip_seed, setting)[_ROAD_STREAM])
    return road_profile(road_class, length_m, ROAD_DX_M, rng)


def trip_road_profile(road_class: str, length_m: float, trip_seed: int,
                      setting: int) -> np.ndarray:
    """The road heights (m, on the ``ROAD_DX_M`` grid) of trip ``trip_seed`` in ``setting``
    (−1: none): :func:`envs.vehicle.roughness.road_profile` on the trip's road stream (cached)."""
    return _road_cached(road_class, float(length_m), int(trip_seed), int(setting)).copy()


def build_scenario(cfg: EnvConfig, trip_seed: int) -> Scenario:
    """Draw a trip's scenario from ``trip_seed`` and the config's traffic setting (the route
    too: :func:`envs.maps.planner.build_route`)."""
    tr = cfg.traffic
    setting = -1 if tr.setting_index is None else tr.setting_index
    rngs = [np.random.default_rng(s) for s in _trip_streams(int(trip_seed), setting)]
    road_map, route = _route_cached(
        cfg.map.model_dump_json(), cfg.route.model_dump_json(), tr.setting_index, int(trip_seed)
    )
    arrays = route.arrays()
    n_j = len(arrays.jct_s_m)

    r = rngs[0]
    green = r.uniform(*tr.signal_green_s, n_j)
    red = r.uniform(*tr.signal_red_s, n_j)
    cycle = green + tr.signal_yellow_s + red
    signals = np.column_stack(
        [green, np.full(n_j, tr.signal_yellow_s), red, r.uniform(0.0, 1.0, n_j) * cycle]
    )

    r = rngs[1]
    conflict = r.uniform(size=n_j) < tr.conflict_probability
    wait = r.uniform(*tr.conflict_wait_s, n_j)
    dwell = np.zeros(n_j)
    for j in range(n_j):
        control = CONTROLS[arrays.jct_control[j]]
        maneuver = MANEUVERS[arrays.jct_maneuver[j]]
        if control == "stop":
            dwell[j] = tr.stop_wait_s + (wait[j] if conflict[j] else 0.0)
        elif control == "yield" or (control == "none" and maneuver == "left"):
            dwell[j] = wait[j] if conflict[j] else 0.0
    zones = [
        (s - YIELD_ZONE_M[0], s + YIELD_ZONE_M[1], tr.yield_speed_mps)
        for s, c in zip(arrays.jct_s_m, arrays.jct_control, strict=True)
        if CONTROLS[c] == "yield"
    ]
    arrays = _insert_speed_zones(arrays, zones)

    r = rngs[2]
    n_drivers = max(2 * tr.max_vehicles, 1)
    drivers = np.column_stack(
        [
            np.clip(
                r.normal(tr.desired_speed_factor_mean, tr.desired_speed_factor_std, n_drivers),
                0.5,
                1.4,
            ),
            r.uniform(*tr.time_headway_s, n_drivers),
            r.uniform(*tr.standstill_gap_m, n_drivers),
            r.uniform(*tr.max_accel_mps2, n_drivers),
            r.uniform(*tr.comfort_decel_mps2, n_drivers),
        ]
    )

    initial = _initial_vehicles(cfg, arrays, drivers, rngs[3])
    if cfg.vehicle.roughness == "none":
        road = np.zeros(2)
    else:
        road = trip_road_profile(cfg.vehicle.roughness, arrays.length_m + 10.0, int(trip_seed),
                                 setting)
    bias = rngs[5].normal(0.0, cfg.imu.bias_std_mps2, 3)
    rng_state = rngs[6].integers(1, 2**63 - 1, size=3, dtype=np.uint64)
    eta = checkpoint_etas(route, cfg.eta.method, cfg.eta.curve_lat_accel_mps2, tr.stop_wait_s)
    fault_rng = rngs[7].integers(1, 2**63 - 1, size=1, dtype=np.uint64)
    w = cfg.wrist
    wrist_params = (w.mass_kg, w.stiffness_npm, w.damping_nspm)
    if cfg.faults.wrist_param_spread > 0.0:
        wrist_params = draw_wrist_params(*wrist_params, cfg.faults.wrist_param_spread, rngs[7])
    return Scenario(
        int(trip_seed),
        road_map,
        route,
        arrays,
        signals,
        dwell,
        drivers,
        road,
        bias,
        rng_state,
        np.asarray(eta, dtype=float),
        initial,
        fault_rng,
        wrist_params,
    )


def _initial_vehicles(
    cfg: EnvConfig, a: RouteArrays, drivers: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Vehicle table at the start: the ego in row 0, traffic ahead at the configured density."""
    tr = cfg.traffic
    veh = np.zeros((tr.max_vehicles + 1, K.N_VEH_FIELDS))
    veh[0, K.V_ACTIVE] = 1.0
    if tr.density_veh_per_km <= 0 or tr.max_vehicles == 0:
        return veh
    mean_gap = 1000.0 / tr.density_veh_per_km
    s = 40.0 + rng.exponential(mean_gap)
    slot = 1
    while s < min(WINDOW_AHEAD_M, a.length_m - 50.0) and slot <= tr.max_vehicles:
        k = int(np.searchsorted(a.seg_end_m, s, side="right"))
        k = min(k, len(a.seg_end_m) - 1)
        d = drivers[int(rng.integers(len(drivers)))]
        lane = 1.0 if a.seg_lanes[k] == 2 and rng.uniform() < 0.4 else 0.0
        if lane > 0.5 and _lanes_end_m(a, k, s) < K.LANE_END_PERCEPTION_M:
            lane = 0.0  # not in a left lane that ends before the vehicle could merge
        veh[slot, [K.V_ACTIVE, K.V_S, K.V_LANE, K.V_V0F, K.V_T, K.V_S0, K.V_AMAX, K.V_B]] = (
            1.0,
            s,
            lane,
            *d,
        )
        vb = min(a.seg_limit_mps[k] * d[0], 15.0)
        # slow enough to stop comfortably (at its b) before the next junction's line
        j = int(np.searchsorted(a.jct_s_m, s, side="left"))
        room = (a.jct_s_m[j] - s - K.STOP_ZONE_M) if j < len(a.jct_s_m) else np.inf
        veh[slot, K.V_V] = min(0.7 * vb, float(np.sqrt(2.0 * d[4] * max(room, 0.0))))
        veh[slot, K.V_SEG] = k
        veh[slot, K.V_JCT] = int(np.searchsorted(a.jct_s_m, s, side="left"))
        veh[slot, K.V_NEXT_LC] = rng.uniform()
        slot += 1
        s += max(rng.exponential(mean_gap), 25.0)
    _slow_behind_leads(veh, cfg.vehicle.length_m)
    return veh


def _slow_behind_leads(veh: np.ndarray, length_m: float) -> None:
    """Cap each placed vehicle's speed (m/s) so that it can stop at its comfortable
    deceleration behind its lead in the same lane (front to back, in place)."""
    rows = [k for k in range(1, len(veh)) if veh[k, K.V_ACTIVE] > 0.5]
    rows.sort(key=lambda k: -veh[k, K.V_S])
    lead_of_lane: dict[float, int] = {}
    for k in rows:
        lane = float(veh[k, K.V_LANE])
        lead = lead_of_lane.get(lane)
        if lead is not None:
            gap = veh[lead, K.V_S] - veh[k, K.V_S] - length_m - veh[k, K.V_S0]
            v_max = np.sqrt(veh[lead, K.V_V] ** 2 + 2.0 * veh[k, K.V_B] * max(gap, 0.0))
            veh[k, K.V_V] = min(veh[k, K.V_V], float(v_max))
        lead_of_lane[lane] = k


def _lanes_end_m(a: RouteArrays, k: int, s: float) -> float:
    """Distance (m) from s in segment k to where its 2-lane stretch ends (inf: the route's
    end comes first)."""
    for i in range(k, len(a.seg_lanes)):
        if a.seg_lanes[i] < 2:
            return float(a.seg_start_m[i] - s)
    return np.inf


# ============================================================================================
# results and state
# ============================================================================================
@dataclass
class SectionResult:
    """What happened in one section; ``ticks`` by name (envs.schema.KERNEL_TICK_FIELDS)."""

    index: int
    ticks: SectionTicks  # name → (n,) array
    ata_s: float  # interpolated crossing time of the section's end checkpoint
    reason: int  # kernel.STOP_*
    collisions: int
    aeb_events: int
    min_ttc_s: float
    #: collisions between two traffic vehicles in this section (count)
    traffic_collisions: int = 0
    decision_times_s: list[float] = field(default_factory=list)
    fallbacks: int = 0
    #: the low-level controller gave up (:class:`envs.vehicle.longitudinal.ControllerGaveUp`): the
    #: section ended there and the episode ends
    controller_failed: bool = False


@dataclass
class BackendState:
    ego: np.ndarray
    veh: np.ndarray
    rng: np.ndarray
    qc_x: np.ndarray
    w_x: np.ndarray
    kf_x: np.ndarray
    section: int
    fault_buf: np.ndarray = field(default_factory=lambda: np.zeros((1, 6)))
    fault_x: np.ndarray = field(default_factory=lambda: np.zeros(K.N_FAULT))
    fault_rng: np.ndarray = field(default_factory=lambda: np.ones(1, dtype=np.uint64))


@dataclass(frozen=True)
class BackendSnapshot:
    """A backend's state and the trip (scenario) it belongs to."""

    state: BackendState | None
    scenario: Scenario | None


@dataclass
class SectionStart:
    """What a section's driving starts from: the trip's ego row, the level's parameters, the
    stop position and timeout, and the counters the section's result is measured from."""

    index: int
    ego: np.ndarray
    params: np.ndarray
    stop_s: float
    t_start_s: float
    s_start_m: float
    timeout_s: float
    collisions0: float
    aeb0: float
    traffic_collisions0: float
    fallbacks0: int


class SimulationBackend(Protocol):
    """What the env needs from a simulator."""

    scenario: Scenario

    def reset(self, trip_seed: int) -> Scenario: ...

    def drive_section(
        self, level: float, low_level: LongitudinalController | None = None
    ) -> SectionResult: ...

    def snapshot(self) -> object: ...

    def restore(self, snapshot: object) -> None: ...


class NumbaBackend:
    """The built-in simulator: the compiled kernel stepping at ``sim.dt_s``."""

    def __init__(self, config: EnvConfig) -> None:
        self.config = apply_setting(config)
        self.models = world_models(self.config)
        self.profile = self.models.profile
        self._quarter_car = self.models.quarter_car.arrays
        self._wrist = self.models.wrist.arrays
        self._kalman = self.models.kalman.arrays
        cfg = self.config
        self._max_ticks = int(np.ceil(cfg.sim.max_section_time_s / cfg.sim.dt_s)) + 2
        self._out = np.zeros((self._max_ticks, K.N_OUT))  # one row per tick
        self.scenario: Scenario | None = None
        self.state: BackendState | None = None
        #: the last section driven (its ticks are the kernel's; read, do not keep)
        self.last_result: SectionResult | None = None

    # ---- set-up -------------------------------------------------------------------------
    def _globals(self) -> np.void:
        """The kernel's globals record (kernel.GLOBAL_FIELDS) for this config."""
        cfg = self.config
        window_km = (WINDOW_BEHIND_M + WINDOW_AHEAD_M) / 1000.0
        values = {
            "dt_s": cfg.sim.dt_s,
            "actuator_lag_s": cfg.vehicle.actuator_lag_s,
            "lane_width_m": cfg.vehicle.lane_width_m,
            "wheelbase_m": cfg.vehicle.wheelbase_m,
            "steering_ratio": cfg.vehicle.steering_ratio,
            "aeb_ttc_s": cfg.autopilot.aeb_ttc_s,
            "lookahead_m": cfg.autopilot.lookahead_m,
            "max_brake_mps2": cfg.vehicle.max_brake_mps2,
            "traffic_lat_accel_mps2": cfg.traffic.turn_lat_accel_mps2,
            "vehicle_length_m": cfg.vehicle.length_m,
            "traffic_politeness": cfg.traffic.politeness,
            "traffic_lc_threshold_mps2": cfg.traffic.lane_change_threshold_mps2,
            "keep_right_bias_mps2": cfg.traffic.keep_right_bias_mps2,
            "target_vehicles": min(
                cfg.traffic.density_veh_per_km * window_km, cfg.traffic.max_vehicles
            ),
            "road_dx_m": ROAD_DX_M,
            "roughness_on": 0.0 if cfg.vehicle.roughness == "none" else 1.0,
            "window_behind_m": WINDOW_BEHIND_M,
            "window_ahead_m": WINDOW_AHEAD_M,
            "leave_prob": LEAVE_PROBABILITY,
            "imu_noise_mps2": cfg.imu.noise_std_mps2,
            "car_noise_mps2": cfg.imu.car_noise_std_mps2,
            "safe_decel_mps2": SAFE_DECEL_MPS2,
            "timeout_s": 0.0,  # set before each call
            "external_traffic": 0.0,  # the kernel's own traffic (envs.sim.sumo_backend sets 1)
            **fault_globals(cfg.faults, cfg.sim.dt_s),
        }
        missing = set(K.GLOBAL_FIELDS) ^ set(values)
        if missing:
            raise RuntimeError(f"kernel globals out of step with the backend: {sorted(missing)}")
        g = K.make_globals()
        for name, value in values.items():
            g[name] = value
        return g

    def reset(self, trip_seed: int) -> Scenario:
        sc = build_scenario(self.config, trip_seed)
        self.scenario = sc
        self._wrist = self.models.wrist.arrays
        if self.config.faults.wrist_param_spread > 0.0:  # this infant's own wrist
            m, k, c = sc.wrist_params
            true_wrist = self.config.wrist.model_copy(
                update={"mass_kg": m, "stiffness_npm": k, "damping_nspm": c}
            )
            self._wrist = discrete_wrist(true_wrist, self.config.sim.dt_s).arrays
        self._g = self._globals()
        self._trip = _trip_arrays(sc)
        ego = np.zeros(K.N_EGO)
        ego[K.E_MIN_TTC] = K.INF
        kf = self.models.kalman
        self.state = BackendState(
            ego=ego,
            veh=sc.initial_vehicles.copy(),
            rng=sc.rng_state.copy(),
            qc_x=np.zeros(self.models.quarter_car.n_states),
            w_x=np.zeros((3, 2)),
            kf_x=np.tile(np.asarray(kf.x0, dtype=np.float64), (3, 1)),
            section=0,
            fault_buf=np.zeros((fault_buffer_length(self.config.faults, self.config.sim.dt_s), 6)),
            fault_x=np.zeros(K.N_FAULT),
            fault_rng=sc.fault_rng_state.copy(),
        )
        self._order = np.zeros(self.config.traffic.max_vehicles + 1, dtype=np.int64)
        self._rank = np.full(self.config.traffic.max_vehicles + 1, -1, dtype=np.int64)
        return sc

    def params_at(self, level: float) -> AutopilotParams:
        return self.profile.params(level)

    # ---- driving ------------------------------------------------------------------------
    def _run(
        self,
        params: np.ndarray,
        stop_s: float,
        max_ticks: int,
        external: int,
        offset: int,
        timeout_s: float,
    ) -> tuple[int, int]:
        st = self.state
        self._g["timeout_s"] = timeout_s
        state = K.KernelState(
            st.ego, st.veh, st.rng, self._order, self._rank, st.qc_x, st.w_x, st.kf_x,
            st.fault_buf, st.fault_x, st.fault_rng,
        )
        return K.run(
            state,
            params,
            self._g,
            self.scenario.arrays,
            self._trip,
            self._quarter_car,
            self._wrist,
            self._kalman,
            self._out[offset:],
            stop_s,
            max_ticks,
            external,
        )

    def drive_section(
        self, level: float, low_level: LongitudinalController | None = None
    ) -> SectionResult:
        """Drive from the current checkpoint to the next at ``level``."""
        sec = self._start_section(level, low_level)
        ego, params, stop_s, timeout = sec.ego, sec.params, sec.stop_s, sec.timeout_s
        decision_times: list[float] = []
        failed = False
        if low_level is None or getattr(low_level, "compiled", False):
            n, reason = self._run(params, stop_s, self._max_ticks, 0, 0, timeout)
        else:
            dt = self.config.sim.dt_s
            period_ticks = max(int(round(low_level.period_s / dt)), 1)
            oracle = bool(getattr(low_level, "wants_true_state", False))
            n = 0
            while True:
                t0 = time.perf_counter()
                try:
                    ego[K.E_EXT_U] = float(low_level.command(self.context(level, oracle)))
                except ControllerGaveUp:
                    failed = True
                    if n == 0:  # nothing driven yet: one period at the command held
                        n, _ = self._run(params, stop_s, period_ticks, 1, 0, timeout)
                    reason = K.STOP_PERIOD  # not a timeout: ``controller_failed`` says why
                    break
                decision_times.append(time.perf_counter() - t0)
                k, reason = self._run(params, stop_s, period_ticks, 1, n, timeout)
                n += k
                if reason != K.STOP_PERIOD or n >= self._max_ticks - period_ticks:
                    if reason == K.STOP_PERIOD:
                        reason = K.STOP_TIMEOUT
                    break
        return self._finish_section(sec, n, reason, decision_times, low_level, failed)

    def _start_section(
        self, level: float, low_level: LongitudinalController | None
    ) -> SectionStart:
        """Set up driving the current section at ``level``: its stop position, parameters,
        timeout and the counters its result is measured from (every backend's
        ``drive_section`` starts here)."""
        st, sc = self.state, self.scenario
        if st is None or sc is None:
            raise RuntimeError("call reset() before drive_section()")
        i = st.section
        if i >= sc.route.n_sections:
            raise RuntimeError("the route has been driven to its end")
        cp = sc.arrays.checkpoints_m
        stop_s = float(cp[i + 1]) if i + 1 < len(cp) - 1 else float(sc.arrays.length_m)
        ego = st.ego
        t_start = float(ego[K.E_T])
        sec = SectionStart(
            index=i, ego=ego, params=self.params_at(level).as_array(), stop_s=stop_s,
            t_start_s=t_start, s_start_m=float(ego[K.E_S]),
            timeout_s=t_start + self.config.sim.max_section_time_s,
            collisions0=ego[K.E_COLL], aeb0=ego[K.E_AEB], traffic_collisions0=ego[K.E_TR_COLL],
            fallbacks0=getattr(low_level, "fallbacks", 0),
        )
        ego[K.E_MIN_TTC] = K.INF
        ego[K.E_NEXT_DEC] = t_start  # a new level acts at once
        return sec

    def _finish_section(
        self, sec: SectionStart, n_ticks: int, reason: int, decision_times: list[float],
        low_level: LongitudinalController | None, failed: bool,
    ) -> SectionResult:
        """The :class:`SectionResult` of a section driven for ``n_ticks`` ticks (stored as
        :attr:`last_result`); moves the trip to the next section."""
        ego = sec.ego
        ticks = SectionTicks.from_columns(np.ascontiguousarray(self._out[:n_ticks].T))
        ata = self._crossing_time(ticks, sec.stop_s, sec.t_start_s, sec.s_start_m)
        self.state.section = sec.index + 1
        self.last_result = SectionResult(
            index=sec.index,
            ticks=ticks,
            ata_s=ata,
            reason=int(reason),
            collisions=int(ego[K.E_COLL] - sec.collisions0),
            aeb_events=int(ego[K.E_AEB] - sec.aeb0),
            min_ttc_s=float(ego[K.E_MIN_TTC]) if ego[K.E_MIN_TTC] < K.INF * 0.5 else np.inf,
            traffic_collisions=int(ego[K.E_TR_COLL] - sec.traffic_collisions0),
            decision_times_s=decision_times,
            fallbacks=int(getattr(low_level, "fallbacks", 0) - sec.fallbacks0),
            controller_failed=failed,
        )
        return self.last_result

    @staticmethod
    def _crossing_time(ticks: SectionTicks, stop_s: float, t_start: float, s_start: float) -> float:
        """Time (s) the ego crossed ``stop_s`` (m), interpolated within the crossing tick."""
        time_s, pos_m = ticks["time_s"], ticks["position_m"]
        n = len(time_s)
        if n == 0:
            return float(t_start)
        t1, s1 = time_s[-1], pos_m[-1]
        if s1 < stop_s:  # timed out before the checkpoint
            return float(t1)
        t0 = time_s[-2] if n > 1 else t_start
        s0 = pos_m[-2] if n > 1 else s_start
        if s1 - s0 <= 1e-12:
            return float(t1)
        return float(t0 + (t1 - t0) * (stop_s - s0) / (s1 - s0))

    # ---- the seat's context for external controllers -------------------------------------
    def context(self, level: float, oracle: bool = False) -> LongitudinalContext:
        """What the ego's cruise controller knows now (:class:`LongitudinalContext`).

        The wrist is the Kalman filter's estimate (as the agents see it); ``oracle`` adds the
        true wrist state as ``wrist_state_true`` (for a controller that asks for it).

        The lead vehicle and the stop line come from the kernel's own perception
        (:func:`envs.kernel.perceive`), so an external controller sees what the built-in
        autopilot would; the map preview (segments) covers ``PREVIEW_M`` ahead.
        """
        st, sc, cfg = self.state, self.scenario, self.config
        a = sc.arrays
        ego, veh = st.ego, st.veh
        s, v, lane = ego[K.E_S], ego[K.E_V], ego[K.E_LANE]
        # the level's parameters (frozen) and their array, memoised per (profile, level):
        # an external controller asks every period, the level changes once per section
        memo = getattr(self, "_context_params", None)
        if memo is None or memo[0] is not self.profile or memo[1] != level:
            p = self.params_at(level)
            memo = self._context_params = (self.profile, level, p, p.as_array())
        params, params_arr = memo[2], memo[3]
        # the kernel sorts the vehicles on entry; sort copies the same way here
        order, rank = self._order.copy(), self._rank.copy()
        n_active = K.rebuild_order(veh, order, rank)
        _, lead, gap, lv, stop_line = K.perceive_on(
            veh, order, rank, n_active, ego, params_arr, self._g, a, self._trip
        )
        la = 0.0
        if gap < K.INF * 0.5:
            la = veh[lead, K.V_A]
        else:
            gap, lv = np.inf, 0.0
        stops = [stop_line] if stop_line < K.INF * 0.5 else []
        sel = (a.seg_end_m > s) & (a.seg_start_m < s + PREVIEW_M)
        nxt = a.checkpoints_m > s
        return LongitudinalContext(
            time_s=float(ego[K.E_T]),
            position_m=float(s),
            speed_mps=float(v),
            accel_mps2=float(ego[K.E_A]),
            lane=int(lane),
            level=float(level),
            params=params,
            lead_gap_m=float(gap),
            lead_speed_mps=float(lv),
            lead_accel_mps2=float(la),
            seg_start_m=a.seg_start_m[sel],
            seg_end_m=a.seg_end_m[sel],
            seg_limit_mps=a.seg_limit_mps[sel],
            seg_curvature_1pm=a.seg_curvature_1pm[sel],
            stop_s_m=np.array(stops, dtype=np.float64),
            checkpoint_s_m=a.checkpoints_m[nxt],
            checkpoint_eta_s=sc.eta_s[nxt],
            route_length_m=float(a.length_m),
            wrist_mass_kg=cfg.wrist.mass_kg,
            wrist_stiffness_npm=cfg.wrist.stiffness_npm,
            wrist_damping_nspm=cfg.wrist.damping_nspm,
            wrist_state=st.kf_x[:, :2].copy(),
            actuator_lag_s=cfg.vehicle.actuator_lag_s,
            wake_threshold_mps2=cfg.sleep.threshold_mps2,
            standstill_gap_m=params.following_distance_m,
            wrist_bias_mps2=st.kf_x[:, 2].copy(),
            wrist_state_true=st.w_x.copy() if oracle else None,
            wrist_sample_age_s=float(st.fault_x[K.F_AGE]),
        )

    # ---- snapshots ------------------------------------------------------------------------
    def snapshot(self) -> BackendSnapshot:
        """The simulation state with the trip it belongs to (its scenario, shared: scenarios
        are never modified), so that :meth:`restore` can bring back that trip whatever trip
        the backend drives by then."""
        return BackendSnapshot(copy.deepcopy(self.state), self.scenario)

    def restore(self, snapshot: BackendSnapshot) -> None:
        """Back to a snapshot's state *and* its trip (route, signals, drivers, road, bias)."""
        if not isinstance(snapshot, BackendSnapshot):
            raise TypeError(
                f"snapshot = {type(snapshot).__name__}: expected a BackendSnapshot from "
                "NumbaBackend.snapshot()"
            )
        sc = snapshot.scenario
        if sc is not None and sc is not self.scenario:
            if self.scenario is None:
                self._g = self._globals()
                n = self.config.traffic.max_vehicles + 1
                self._order = np.zeros(n, dtype=np.int64)
                self._rank = np.full(n, -1, dtype=np.int64)
            self.scenario = sc
            self._trip = _trip_arrays(sc)
        self.state = copy.deepcopy(snapshot.state)


def _trip_arrays(sc: Scenario) -> K.TripArrays:
    """The kernel's per-trip arrays of a scenario."""
    return K.TripArrays(
        signals=sc.signals,
        dwell_s=sc.dwell_s,
        drivers=sc.drivers,
        road_z_m=sc.road_z_m,
        imu_bias_mps2=sc.imu_bias_mps2,
    )
