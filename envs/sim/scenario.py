"""A trip drawn from the config and its seed: the :class:`Scenario` (route, signal timings,
drivers, road, sensor bias, random streams) and the models of a configuration.

Same config and trip seed → the same scenario bit for bit, whichever backend drives it
(:mod:`envs.sim.numba_backend`, :mod:`envs.sim.sumo_backend`). The world constants here are
the traffic model's (docs/model.md): the window traffic lives in, the chance of turning off,
MOBIL's safety criterion and the yield zones.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field

import numpy as np

from envs import kernel as K
from envs.config import EnvConfig, ImuConfig, KalmanConfig, VehicleConfig, WristConfig
from envs.faults import draw_wrist_params
from envs.infant.kalman import KalmanDesign, design_wrist_kalman
from envs.infant.wrist import discrete_wrist
from envs.linear import DiscreteLTI
from envs.maps.eta import checkpoint_etas
from envs.maps.planner import build_route, clear_map_cache
from envs.maps.roadmap import RoadMap
from envs.maps.route import CONTROLS, MANEUVERS, Route, RouteArrays
from envs.vehicle.profiles import LinearProfile, get_profile
from envs.vehicle.roughness import discrete_quarter_car, road_profile

ROAD_DX_M = 0.05  # road-profile grid step (m)
WINDOW_BEHIND_M = 150.0  # traffic lives this far behind the ego (m) …
WINDOW_AHEAD_M = 600.0  # … and this far ahead (m)
LEAVE_PROBABILITY = 0.25  # chance that a traffic vehicle turns off at a junction
SAFE_DECEL_MPS2 = 4.0  # MOBIL safety criterion
YIELD_ZONE_M = (15.0, 5.0)  # yield speed applies this far before / after the line


# ============================================================================================
# models per configuration (cached: they depend only on the config)
# ============================================================================================
@dataclass(frozen=True)
class WorldModels:
    """A configuration's models: the wrist, its Kalman filter, the quarter car (each
    discretised at ``sim.dt_s``) and the autopilot's profile."""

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
    """The models of a config, each keyed by only what it depends on (the tick and the
    wrist, IMU and Kalman config sections; the tick and the vehicle section): trips that
    differ in traffic share them, and the filter design (up to 0.4 s) is not redone for a new
    vehicle."""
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


def kernel_trip_arrays(scenario: Scenario) -> K.TripArrays:
    """The kernel's per-trip arrays of a scenario (signals, dwell, drivers, road, IMU bias)."""
    return K.TripArrays(
        signals=scenario.signals,
        dwell_s=scenario.dwell_s,
        drivers=scenario.drivers,
        road_z_m=scenario.road_z_m,
        imu_bias_mps2=scenario.imu_bias_mps2,
    )
