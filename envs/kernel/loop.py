"""The compiled 100 Hz simulation loop (numba): traffic, ego, autopilot, wrist, IMU, Kalman.

This is the one place written by hand for speed (``docs/architecture.md#performance-intent``):
the loop advances the whole world tick by tick without returning to Python, until the ego
crosses a checkpoint, the external controller's period ends, or the section times out. State
lives in flat float64 arrays (so a snapshot is a copy of a few arrays); every random draw comes
from xorshift streams whose states are part of that state.

Data by name: the ego's state, the vehicle table and the output columns are float64 arrays
whose column indices (``E_*``, ``V_*``, ``O_*``) are generated from the name tuples
:data:`EGO_FIELDS`, :data:`VEHICLE_FIELDS` and :data:`envs.schema.KERNEL_TICK_FIELDS`; the
per-trip globals are one structured record (:data:`GLOBALS_DTYPE`, from :data:`GLOBAL_FIELDS`);
the route, the trip's fixed arrays, the state and each linear model travel as NamedTuples
(:class:`envs.maps.route.RouteArrays`, :class:`TripArrays`, :class:`KernelState`,
:class:`envs.linear.LTIArrays`, :class:`envs.infant.kalman.KalmanArrays`). Helpers called every tick
take the arrays they need, with the parameter names of the RouteArrays fields.

Reference counting: numba counts references to arrays each time a function binds one to a
variable (an argument, a NamedTuple member, an inlined call's parameter), with atomic
operations that can dominate a tick. The helpers allocate nothing and are compiled with
``_nrt=False`` (no reference counting inside them; the two ``inline="always"`` ones become part
of their caller); only :func:`run`, which needs the runtime
for the inlined ``envs.linear`` kernels, counts references, and it reads the NamedTuples'
members into locals once before the loop.

Models (sources):
* ego longitudinal: s̈ = a, ȧ = (u − a)/τ with the command u held over the tick —
  integrated exactly (closed form), ``docs/model.md``;
* traffic: IDM car following (Treiber, Hennecke & Helbing 2000), MOBIL lane changes
  (Kesting, Treiber & Helbing 2007), ballistic update;
* ego lateral: minimum-jerk (quintic) lane change; lateral acceleration v²κ + ÿ;
  steering-wheel angle from a kinematic bicycle δ = atan(L κ_path) × steering ratio;
* wrist, quarter car, Kalman filter: exact ZOH models designed in envs.infant.wrist,
envs.vehicle.roughness,
  envs.infant.kalman (python-control, filterpy); the loop only applies their matrices and gains.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numba import njit

from envs.linear import LTIArrays, lti_output, lti_step
from envs.maps.route import RouteArrays
from envs.schema import KERNEL_TICK_FIELDS, TICK_COLUMN
from envs.vehicle.profiles import P

if TYPE_CHECKING:
    from envs.infant.kalman import KalmanArrays


# --- profile parameter indices (see envs.vehicle.profiles.PARAM_NAMES) ----------------------------
P_SPEED = P["speed_factor"]
P_GAP = P["following_distance_m"]
P_PERIOD = P["decision_period_s"]
P_LC = P["auto_lane_change"]
P_KEEPR = P["keep_right_prob"]
P_AMAX = P["max_accel_mps2"]
P_B = P["comfort_decel_mps2"]
P_ALAT = P["curve_lat_accel_mps2"]
P_T = P["time_headway_s"]
P_OVT = P["overtake_threshold_mps2"]
P_POL = P["politeness"]
P_LCDUR = P["lane_change_duration_s"]

# --- per-trip globals: one structured record (read as g.<name> in the loop) ----------------
GLOBAL_FIELDS = (
    "dt_s",  # physics tick
    "actuator_lag_s",  # τ of the ego's acceleration lag
    "lane_width_m",
    "wheelbase_m",
    "steering_ratio",
    "aeb_ttc_s",  # AEB brakes below this time-to-collision
    "lookahead_m",  # the ego's perception and preview range
    "max_brake_mps2",
    "traffic_lat_accel_mps2",  # traffic's curve speed bound: sqrt(a_lat / |κ|)
    "vehicle_length_m",  # all vehicles
    "traffic_politeness",  # MOBIL politeness of traffic
    "traffic_lc_threshold_mps2",  # MOBIL incentive threshold of traffic
    "keep_right_bias_mps2",  # MOBIL keep-right bias
    "target_vehicles",  # target number of traffic vehicles in the window
    "road_dx_m",  # road-profile grid step
    "roughness_on",  # 1: the quarter car rides the road profile
    "window_behind_m",  # traffic window behind the ego
    "window_ahead_m",  # traffic window ahead of the ego
    "leave_prob",  # chance that a traffic vehicle turns off at a junction
    "imu_noise_mps2",  # wrist IMU white noise σ
    "car_noise_mps2",  # car IMU white noise σ
    "safe_decel_mps2",  # MOBIL safety criterion
    "timeout_s",  # absolute trip time at which the current call must stop
    # wearable faults (envs.faults.kernel_globals); faults_on = 0 runs the fault-free path
    "faults_on",
    "fault_wrist_latency_ticks",  # wrist IMU stream delay (ticks)
    "fault_car_latency_ticks",  # car IMU delay (ticks)
    "fault_dropout_rate_hz",  # dropout bursts per second (Poisson)
    "fault_dropout_burst_s",  # length of a burst (≥ one tick)
    "fault_bias_drift_mps2_per_sqrt_s",  # wrist IMU bias random walk
    "fault_saturation_mps2",  # wrist IMU range per axis
    "fault_disconnect_start_s",  # wearable disconnected from (trip time)
    "fault_disconnect_end_s",  # until (−1: never)
    # 1: traffic is driven from outside (envs.sim.sumo_backend): no spawning, no traffic
    # accelerations or bookkeeping; rows keep their given acceleration (kinematics only)
    "external_traffic",
)
GLOBALS_DTYPE = np.dtype([(name, np.float64) for name in GLOBAL_FIELDS], align=True)


def make_globals() -> np.void:
    """A zeroed globals record (a view into its own one-element array)."""
    return np.zeros(1, dtype=GLOBALS_DTYPE)[0]


# --- ego state ------------------------------------------------------------------------------
EGO_FIELDS = (
    "position_m",
    "speed_mps",
    "accel_mps2",
    "command_mps2",  # held longitudinal command
    "time_s",
    "next_decision_s",
    "lane",
    "lc_active",  # 1 during a lane change
    "lc_from_m",  # lateral offset at the lane change's start
    "lc_to_m",  # lateral offset at its end
    "lc_start_s",
    "lc_duration_s",
    "lateral_offset_m",
    "lateral_accel_lc_mps2",  # ÿ of the lane change
    "collisions",  # collisions of the ego (count)
    "in_collision",
    "aeb_events",  # AEB activations (count)
    "in_aeb",
    "kalman_step",
    "min_ttc_s",
    "external_command_mps2",  # command from an external low-level controller
    "segment",
    "traffic_collisions",  # traffic–traffic collisions (count)
    "next_spawn_s",
    "tick",
    "path_curvature_1pm",
)
EGO = {name: i for i, name in enumerate(EGO_FIELDS)}
E_S = EGO["position_m"]
E_V = EGO["speed_mps"]
E_A = EGO["accel_mps2"]
E_U = EGO["command_mps2"]
E_T = EGO["time_s"]
E_NEXT_DEC = EGO["next_decision_s"]
E_LANE = EGO["lane"]
E_LC_ACTIVE = EGO["lc_active"]
E_LC_Y0 = EGO["lc_from_m"]
E_LC_Y1 = EGO["lc_to_m"]
E_LC_T0 = EGO["lc_start_s"]
E_LC_DUR = EGO["lc_duration_s"]
E_Y = EGO["lateral_offset_m"]
E_YDD = EGO["lateral_accel_lc_mps2"]
E_COLL = EGO["collisions"]
E_IN_COLL = EGO["in_collision"]
E_AEB = EGO["aeb_events"]
E_IN_AEB = EGO["in_aeb"]
E_KF_STEP = EGO["kalman_step"]
E_MIN_TTC = EGO["min_ttc_s"]
E_EXT_U = EGO["external_command_mps2"]
E_SEG = EGO["segment"]
E_TR_COLL = EGO["traffic_collisions"]
E_NEXT_SPAWN = EGO["next_spawn_s"]
E_TICK = EGO["tick"]
E_KAPPA = EGO["path_curvature_1pm"]
N_EGO = len(EGO_FIELDS)

# --- vehicle table (row 0 is the ego's mirror) -----------------------------------------------
VEHICLE_FIELDS = (
    "active",
    "position_m",
    "speed_mps",
    "accel_mps2",
    "lane",
    "speed_factor",  # desired speed / posted limit
    "time_headway_s",
    "standstill_gap_m",
    "max_accel_mps2",
    "comfort_decel_mps2",
    "segment",
    "next_junction",
    "cleared",  # 1: served the dwell at the next junction
    "wait_s",  # standstill time at the next junction's line
    "next_lane_change_s",
    "in_collision",
)
VEH = {name: i for i, name in enumerate(VEHICLE_FIELDS)}
V_ACTIVE = VEH["active"]
V_S = VEH["position_m"]
V_V = VEH["speed_mps"]
V_A = VEH["accel_mps2"]
V_LANE = VEH["lane"]
V_V0F = VEH["speed_factor"]
V_T = VEH["time_headway_s"]
V_S0 = VEH["standstill_gap_m"]
V_AMAX = VEH["max_accel_mps2"]
V_B = VEH["comfort_decel_mps2"]
V_SEG = VEH["segment"]
V_JCT = VEH["next_junction"]
V_CLEARED = VEH["cleared"]
V_WAIT = VEH["wait_s"]
V_NEXT_LC = VEH["next_lane_change_s"]
V_IN_COLL = VEH["in_collision"]
N_VEH_FIELDS = len(VEHICLE_FIELDS)

# --- per-tick output columns (envs.schema.KERNEL_TICK_FIELDS) --------------------------------
O_T = TICK_COLUMN["time_s"]
O_S = TICK_COLUMN["position_m"]
O_V = TICK_COLUMN["speed_mps"]
O_ALONG = TICK_COLUMN["accel_long_mps2"]
O_ALAT = TICK_COLUMN["accel_lat_mps2"]
O_AVERT = TICK_COLUMN["accel_vert_mps2"]
O_U = TICK_COLUMN["command_mps2"]
O_WTRUE = TICK_COLUMN["wrist_true_mps2"]
O_WSENSED = TICK_COLUMN["wrist_sensed_mps2"]
O_WIMU = TICK_COLUMN["wrist_imu_mps2"]
O_Y = TICK_COLUMN["lateral_offset_m"]
O_LANE = TICK_COLUMN["lane"]
O_GAP = TICK_COLUMN["lead_gap_m"]
O_STEER = TICK_COLUMN["steering_wheel_rad"]
O_TURNSIG = TICK_COLUMN["turn_signal"]
O_WTRUE_X = TICK_COLUMN["wrist_true_x_mps2"]  # y and z follow in the next two columns
O_WAGE = TICK_COLUMN["wrist_sample_age_s"]
N_OUT = len(KERNEL_TICK_FIELDS)
assert TICK_COLUMN["wrist_true_z_mps2"] == O_WTRUE_X + 2


class KernelState(NamedTuple):
    """The mutable world state the loop advances in place (all arrays)."""

    ego: np.ndarray  # (N_EGO,) float64, columns E_*
    veh: np.ndarray  # (n_vehicles + 1, N_VEH_FIELDS) float64, columns V_*; row 0 is the ego
    rng: np.ndarray  # (3,) uint64: traffic, sensor, ego random streams
    order: np.ndarray  # (n_vehicles + 1,) int64: active vehicles sorted by position
    rank: np.ndarray  # (n_vehicles + 1,) int64: position of each vehicle in ``order``
    qc_x: np.ndarray  # quarter-car state
    w_x: np.ndarray  # (3, 2): true wrist [x_m, xdot_mps] per axis
    kf_x: np.ndarray  # (3, 3): Kalman estimate [x̂, x̂dot, b̂] per axis
    fault_buf: np.ndarray  # (n, 6): delay line of wrist IMU (3) and car IMU (3) samples
    fault_x: np.ndarray  # (N_FAULT,) float64, columns F_*: fault state
    fault_rng: np.ndarray  # (1,) uint64: the fault stream


class TripArrays(NamedTuple):
    """A trip's fixed arrays beside its route (drawn from the trip seed)."""

    signals: np.ndarray  # (n_jct, 4): green, yellow, red, offset (s)
    dwell_s: np.ndarray  # (n_jct,): required standstill at the line (0: none)
    drivers: np.ndarray  # (n, 5): desired-speed factor, T (s), s0 (m), a, b (m/s²)
    road_z_m: np.ndarray  # road height on a road_dx_m grid
    imu_bias_mps2: np.ndarray  # (3,): wrist IMU bias per axis


# fault state (KernelState.fault_x)
FAULT_FIELDS = (
    "bias_drift_x_mps2",  # the wrist IMU bias's drift per axis (y, z follow)
    "bias_drift_y_mps2",
    "bias_drift_z_mps2",
    "wrist_sample_age_s",  # age of the last wrist sample the filter used
    "dropout_until_s",  # a dropout burst lasts until this trip time
)
FAULT = {name: i for i, name in enumerate(FAULT_FIELDS)}
F_DRIFT_X = FAULT["bias_drift_x_mps2"]
F_AGE = FAULT["wrist_sample_age_s"]
F_DROP_UNTIL = FAULT["dropout_until_s"]
N_FAULT = len(FAULT_FIELDS)

# stop reasons
STOP_CHECKPOINT = 0
STOP_PERIOD = 1
STOP_TIMEOUT = 2
STOP_ROUTE_END = 3

# junction controls (envs.maps.route.CONTROLS order)
J_NONE = 0
J_SIGNAL = 1
J_STOP = 2
J_YIELD = 3
M_STRAIGHT = 0

# rng streams
R_TRAFFIC = 0
R_SENSOR = 1
R_EGO = 2

INF = 1.0e9
TRAFFIC_DECISION_S = 0.1  # traffic decides every floor(0.1 s / dt) ticks (at most 0.1 s)
STOP_MARGIN_M = 0.5  # stop this far before the line (the line is the obstacle's rear)
TURN_SIGNAL_BEFORE_M = 30.0
TURN_SIGNAL_AFTER_M = 15.0
PLAN_DECEL_FRACTION = 0.7  # preview plans its braking at this fraction of b
STOP_ZONE_M = 5.0  # standing this close to the line counts as stopped at it (m)
STOP_TAPER_MPS = 1.5  # below this speed the stopping deceleration tapers (m/s)
STOP_HOLD_MPS = 0.1  # at a stop line the brakes may take over below this speed (m/s)
CURVE_EASING_M = 4.0  # path-curvature relaxation length (m)
LANE_END_PERCEPTION_M = 200.0  # a vehicle in the left lane sees the lane's end this far ahead
LANE_END_LC_M = 150.0  # no lane change to the left this close before its end (m)
SAFE_MARGIN_M = 1.0  # bumper gap kept beyond the braking-distance difference (m)
TRAFFIC_REACTION_S = 0.1  # longest that traffic holds a command (TRAFFIC_DECISION_S)


# ============================================================================================
# random numbers: xorshift64* streams (state in a uint64 array, part of the snapshot)
# ============================================================================================
@njit(cache=True, _nrt=False)
def rng_uniform(rng, k):
    x = rng[k]
    x ^= x >> np.uint64(12)
    x ^= x << np.uint64(25)
    x ^= x >> np.uint64(27)
    rng[k] = x
    r = x * np.uint64(2685821657736338717)
    return (r >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True, _nrt=False)
def rng_normal_pair(rng, k):
    """Two independent standard normals (Box–Muller)."""
    u1 = rng_uniform(rng, k)
    u2 = rng_uniform(rng, k)
    if u1 < 1e-300:
        u1 = 1e-300
    r = math.sqrt(-2.0 * math.log(u1))
    return r * math.cos(2.0 * math.pi * u2), r * math.sin(2.0 * math.pi * u2)


# ============================================================================================
# car following and route lookups
# ============================================================================================
@njit(cache=True, _nrt=False)
def idm_accel(v, v0, gap, dv, T, s0, amax, b):
    """IDM acceleration (m/s²). gap: bumper-to-bumper (m); dv = v − v_lead (m/s)."""
    if v0 < 0.1:
        v0 = 0.1
    free = 1.0 - (v / v0) ** 4
    if free < -b / amax:  # far above the desired speed: brake comfortably, not wildly
        free = -b / amax
    if gap >= INF * 0.5:
        return amax * free
    s_star = s0 + max(0.0, v * T + v * dv / (2.0 * math.sqrt(amax * b)))
    g = max(gap, 0.1)
    return amax * (free - (s_star / g) ** 2)


@njit(cache=True, _nrt=False)
def braking_gap_m(v_follow, v_lead, max_brake, reaction_s):
    """Bumper gap (m) a follower at ``v_follow`` (m/s) needs behind a lead at ``v_lead`` so
    that, reacting after ``reaction_s`` (s) and both braking at ``max_brake`` (m/s²), it stops
    behind the lead (the lead brakes at most that hard: every vehicle shares the limit)."""
    d = v_follow * reaction_s + (v_follow * v_follow - v_lead * v_lead) / (2.0 * max_brake)
    return d if d > 0.0 else 0.0


@njit(cache=True, _nrt=False)
def seg_at(s, seg_start_m, seg_end_m, hint):
    """Index of the route segment containing s (m), searching from segment ``hint``."""
    seg_start = seg_start_m
    seg_end = seg_end_m
    i = int(hint)
    n = seg_start.shape[0]
    if i < 0:
        i = 0
    if i >= n:
        i = n - 1
    while i > 0 and s < seg_start[i]:
        i -= 1
    while i < n - 1 and s >= seg_end[i]:
        i += 1
    return i


@njit(cache=True, _nrt=False)
def segment_speed_bound(k, seg_limit_mps, seg_curvature_1pm, speed_factor, alat):
    """Speed bound (m/s) of segment k: the target at the limit × speed_factor, capped by the
    curve at lateral acceleration ``alat`` (m/s²)."""
    v = seg_limit_mps[k] * speed_factor
    kap = abs(seg_curvature_1pm[k])
    if kap > 1e-6:
        vc = math.sqrt(alat / kap)
        if vc < v:
            v = vc
    return v


@njit(cache=True, _nrt=False)
def lanes_end_s(s, seg, seg_start_m, seg_lanes, horizon_m):
    """Where (m) the 2-lane stretch at s (in segment ``seg``) ends; INF if it continues
    beyond ``horizon_m`` ahead."""
    seg_start = seg_start_m
    n = seg_start.shape[0]
    k = seg
    while k < n and seg_start[k] < s + horizon_m:
        if seg_lanes[k] < 2:
            return seg_start[k]
        k += 1
    return INF


@njit(cache=True, _nrt=False)
def signal_phase(j, t, sig):
    """0 green, 1 yellow, 2 red for junction j at time t (s)."""
    g = sig[j, 0]
    y = sig[j, 1]
    r = sig[j, 2]
    ph = (t + sig[j, 3]) % (g + y + r)
    if ph < g:
        return 0
    if ph < g + y:
        return 1
    return 2


@njit(cache=True, _nrt=False)
def junction_stop_line(s, v, t, j, cleared, jct_s_m, jct_control, signals, dwell_s, b_comf):
    """Stop-line position (m) that a vehicle at s (m), v (m/s) must respect at junction j at
    time t (s), or INF. ``cleared``: it has served the junction's dwell; ``b_comf``: its
    comfortable deceleration (m/s²)."""
    jct_s = jct_s_m
    dwell = dwell_s
    if j >= jct_s.shape[0]:
        return INF
    c = jct_control[j]
    if c == J_SIGNAL:
        ph = signal_phase(j, t, signals)
        if ph == 0:
            return INF
        if ph == 1:
            d = jct_s[j] - s
            if d > v * v / (2.0 * b_comf) + 1.0:
                return jct_s[j]
            return INF
        # red: a vehicle that can no longer stop comfortably goes (it committed on yellow)
        if jct_s[j] - s < v * v / (2.0 * b_comf) - 0.5:
            return INF
        return jct_s[j]
    if dwell[j] > 0.0 and cleared < 0.5:
        return jct_s[j]
    return INF


# ============================================================================================
# neighbours: vehicles sorted by position (order), rank = position of each vehicle in order
# ============================================================================================
@njit(cache=True, _nrt=False)
def sort_vehicles(veh, order, rank, n_active):
    """Insertion sort of ``order[:n_active]`` by position (vehicles are nearly sorted)."""
    for i in range(1, n_active):
        key = order[i]
        ks = veh[key, V_S]
        j = i - 1
        while j >= 0 and veh[order[j], V_S] > ks:
            order[j + 1] = order[j]
            j -= 1
        order[j + 1] = key
    for i in range(n_active):
        rank[order[i]] = i


@njit(cache=True, _nrt=False)
def leader_of(veh, order, rank, n_active, i, lane):
    r = rank[i]
    for q in range(r + 1, n_active):
        k = order[q]
        if veh[k, V_LANE] == lane:
            return k
    return -1


@njit(cache=True, _nrt=False)
def follower_of(veh, order, rank, i, lane):
    r = rank[i]
    for q in range(r - 1, -1, -1):
        k = order[q]
        if veh[k, V_LANE] == lane:
            return k
    return -1


@njit(cache=True, _nrt=False)
def gap_between(veh, follower, leader, veh_len):
    if leader < 0 or follower < 0:
        return INF
    return veh[leader, V_S] - veh[follower, V_S] - veh_len


@njit(cache=True, _nrt=False)
def traffic_v0(veh, k, seg_limit_mps, seg_curvature_1pm, alat):
    """Desired speed (m/s) of vehicle k in its current segment."""
    seg = int(veh[k, V_SEG])
    return segment_speed_bound(seg, seg_limit_mps, seg_curvature_1pm, veh[k, V_V0F], alat)


@njit(cache=True, _nrt=False)
def accel_behind(veh, k, leader, veh_len, v0):
    """IDM acceleration of vehicle k behind ``leader`` (−1: free road)."""
    if leader < 0:
        return idm_accel(
            veh[k, V_V], v0, INF, 0.0, veh[k, V_T], veh[k, V_S0], veh[k, V_AMAX], veh[k, V_B]
        )
    gap = veh[leader, V_S] - veh[k, V_S] - veh_len
    return idm_accel(
        veh[k, V_V],
        v0,
        gap,
        veh[k, V_V] - veh[leader, V_V],
        veh[k, V_T],
        veh[k, V_S0],
        veh[k, V_AMAX],
        veh[k, V_B],
    )


@njit(cache=True, _nrt=False)
def mobil_gain(veh, order, rank, n_active, i, target, v0_i, polite, g, route):
    """MOBIL incentive (m/s²) for vehicle i moving to lane ``target``; −INF if unsafe."""
    veh_len = g.vehicle_length_m
    alat = g.traffic_lat_accel_mps2
    seg_limit_mps = route.seg_limit_mps
    seg_curvature_1pm = route.seg_curvature_1pm
    cur = veh[i, V_LANE]
    lead_cur = leader_of(veh, order, rank, n_active, i, cur)
    lead_new = leader_of(veh, order, rank, n_active, i, target)
    fol_cur = follower_of(veh, order, rank, i, cur)
    fol_new = follower_of(veh, order, rank, i, target)
    # physical room in the target lane: 2 m, plus what braking from the speed difference needs
    B = g.max_brake_mps2
    if lead_new >= 0:
        need = 2.0 + braking_gap_m(veh[i, V_V], veh[lead_new, V_V], B, TRAFFIC_REACTION_S)
        if gap_between(veh, i, lead_new, veh_len) < need:
            return -INF
    if fol_new >= 0:
        need = 2.0 + braking_gap_m(veh[fol_new, V_V], veh[i, V_V], B, TRAFFIC_REACTION_S)
        if gap_between(veh, fol_new, i, veh_len) < need:
            return -INF
    a_c = accel_behind(veh, i, lead_cur, veh_len, v0_i)
    a_c_new = accel_behind(veh, i, lead_new, veh_len, v0_i)
    gain = a_c_new - a_c
    if a_c_new < -g.safe_decel_mps2:
        return -INF
    if fol_new >= 0:
        v0n = traffic_v0(veh, fol_new, seg_limit_mps, seg_curvature_1pm, alat)
        a_n = accel_behind(veh, fol_new, lead_new, veh_len, v0n)
        a_n_new = accel_behind(veh, fol_new, i, veh_len, v0n)
        if a_n_new < -g.safe_decel_mps2:
            return -INF
        gain += polite * (a_n_new - a_n)
    if fol_cur >= 0:
        v0o = traffic_v0(veh, fol_cur, seg_limit_mps, seg_curvature_1pm, alat)
        a_o = accel_behind(veh, fol_cur, i, veh_len, v0o)
        a_o_new = accel_behind(veh, fol_cur, lead_cur, veh_len, v0o)
        gain += polite * (a_o_new - a_o)
    return gain


# ============================================================================================
# the ego's perception and its built-in cruise autopilot
# ============================================================================================
@njit(cache=True, inline="always")
def perceive_lead(veh, order, rank, n_active, s, lane, veh_len, lookahead_m):
    """The ego's lead vehicle: the next one ahead in ``lane`` by ``order``/``rank``.

    Returns (its row or −1, bumper-to-bumper gap in m, its speed in m/s). A lead farther than
    ``lookahead_m`` is not seen (gap INF), though its row is still returned: the ego's own
    collision check uses it.
    """
    lead = leader_of(veh, order, rank, n_active, 0, lane)
    lead_gap = INF
    lead_v = 0.0
    if lead >= 0:
        lead_gap = veh[lead, V_S] - s - veh_len
        lead_v = veh[lead, V_V]
        if lead_gap > lookahead_m:
            lead_gap = INF
    return lead, lead_gap, lead_v


@njit(cache=True, _nrt=False)
def perceive(veh, order, rank, n_active, s, v, t, lane, seg, b_comf, g, route, trip):
    """What the ego perceives at s (m), speed v (m/s), time t (s), in ``lane``, segment ``seg``.

    The one perception of the ego, used by the loop and (through :func:`perceive_on`) by the
    seat's context for external controllers: the lead vehicle within ``lookahead_m``
    (:func:`perceive_lead`), and the stop line the ego must respect — the nearest junction's
    line that requires a stop now (braking at ``b_comf``, m/s²; past the next junction only
    within ``lookahead_m``), or, in the left lane, the
    lane's end within LANE_END_PERCEPTION_M, whichever is nearer. ``order``/``rank`` must be
    sorted by position (:func:`rebuild_order`).

    Returns (lead row or −1, lead gap m (INF: none seen), lead speed m/s, stop line m (INF:
    none)).
    """
    lead, lead_gap, lead_v = perceive_lead(
        veh, order, rank, n_active, s, lane, g.vehicle_length_m, g.lookahead_m
    )
    j_ego = int(veh[0, V_JCT])
    stop_line = junction_stop_line(
        s, v, t, j_ego, veh[0, V_CLEARED], route.jct_s_m, route.jct_control, trip.signals,
        trip.dwell_s, b_comf,
    )
    # beyond a junction that requires no stop, the next ones within the preview: a light
    # just past an uncontrolled junction is seen before the ego is too close to stop for it
    j = j_ego + 1
    n_jct = route.jct_s_m.shape[0]
    while stop_line >= INF * 0.5 and j < n_jct and route.jct_s_m[j] - s <= g.lookahead_m:
        stop_line = junction_stop_line(
            s, v, t, j, 0.0, route.jct_s_m, route.jct_control, trip.signals, trip.dwell_s,
            b_comf,
        )
        j += 1
    if lane > 0.5:
        end = lanes_end_s(s, seg, route.seg_start_m, route.seg_lanes, LANE_END_PERCEPTION_M)
        if end < stop_line:
            stop_line = end
    return lead, lead_gap, lead_v, stop_line


@njit(cache=True, _nrt=False)
def perceive_on(veh, order, rank, n_active, ego, params, g, route, trip):
    """:func:`perceive` for the ego's current state ``ego`` (E_*) at the level's ``params``.

    Returns (segment, lead row or −1, lead gap m, lead speed m/s, stop line m).
    """
    s = ego[E_S]
    seg = seg_at(s, route.seg_start_m, route.seg_end_m, ego[E_SEG])
    lead, gap, lead_v, stop_line = perceive(
        veh, order, rank, n_active, s, ego[E_V], ego[E_T], ego[E_LANE], seg, params[P_B], g,
        route, trip,
    )
    return seg, lead, gap, lead_v, stop_line


@njit(cache=True, _nrt=False)
def autopilot_command(
    s,
    v,
    params,
    lead_gap,
    lead_v,
    route,
    seg,
    stop_s,
    lookahead_m,
    max_brake,
    lag_s,
    a_now,
):
    """Acceleration command (m/s²) of the cruise autopilot at one decision.

    IDM following of the lead vehicle, free driving toward the level's target speed (limit ×
    speed factor, curve-capped), a comfortable tapered stop at a required stop line, and a
    preview of lower speed bounds ahead (curves, limit drops): the allowed speed here is the
    one from which braking at PLAN_DECEL_FRACTION × b meets every bound, and the command tracks
    it. Because a command takes effect only through the actuator lag and is then held for a
    decision period, the preview plans from the state predicted one lag + period ahead, so
    braking starts early enough to stay near its planned level.
    """
    amax = params[P_AMAX]
    b = params[P_B]
    T = params[P_T]
    s0 = params[P_GAP]
    sf = params[P_SPEED]
    alat = params[P_ALAT]
    seg_limit_mps = route.seg_limit_mps
    seg_curvature_1pm = route.seg_curvature_1pm
    v0 = segment_speed_bound(seg, seg_limit_mps, seg_curvature_1pm, sf, alat)
    h = lag_s + params[P_PERIOD]
    a_up = a_now if a_now > 0.0 else 0.0
    v_p = v + a_up * h  # predicted speed when this command has taken effect
    lead_m = v * h + 0.5 * a_up * h * h  # distance covered meanwhile
    acc = idm_accel(v, v0, lead_gap, v - lead_v, T, s0, amax, b)
    if stop_s < INF * 0.5:
        # comfortable stop at the line: deceleration tapers as v → 0 (brake release before
        # standstill, no stopping jerk). With a = −b_eff·min(1, v/v_c) the stopping distance
        # is (v² + v_c²)/(2 b_eff), so b_eff = (v² + v_c²)/(2 d) meets the line exactly.
        d = stop_s - STOP_MARGIN_M - s
        if d < 0.05:
            d = 0.05
        b_eff = (v * v + STOP_TAPER_MPS * STOP_TAPER_MPS) / (2.0 * d)
        d_early = max(d - v * (lag_s + 0.5 * params[P_PERIOD]), 0.05)
        b_early = (v * v + STOP_TAPER_MPS * STOP_TAPER_MPS) / (2.0 * d_early)
        if b_eff > 2.0 * b:
            b_eff = 2.0 * b  # harder only through the AEB; yellow lights are run if too close
        if b_early > 0.6 * b or d < 3.0:
            a_stop = -b_eff * min(1.0, v / STOP_TAPER_MPS)
            if d > STOP_ZONE_M and v < 2.0 and b_eff < 0.5 * b:
                # stopped (or stopping) well short of the line: creep up to it
                a_stop = min(0.3 * amax, 0.5)
            if a_stop < acc:
                acc = a_stop
    # speed bounds ahead (curves, lower limits): the allowed speed here is the one from which
    # braking at PLAN_DECEL_FRACTION × b, starting once the command has taken effect, meets
    # every bound; the command tracks it from the predicted speed within the horizon h
    seg_start = route.seg_start_m
    n = seg_start.shape[0]
    k = seg + 1
    b_plan = PLAN_DECEL_FRACTION * b
    v_allow = INF
    while k < n and seg_start[k] < s + lookahead_m:
        vb = segment_speed_bound(k, seg_limit_mps, seg_curvature_1pm, sf, alat)
        if vb < v_p:
            room = seg_start[k] - s - lead_m
            va = math.sqrt(vb * vb + 2.0 * b_plan * room) if room > 0.0 else vb
            if va < v_allow:
                v_allow = va
        k += 1
    if v_allow < v_p:
        a_prev = (v_allow - v_p) / h
        if a_prev < acc:
            acc = a_prev
    if acc > amax:
        acc = amax
    if acc < -max_brake:
        acc = -max_brake
    return acc


@njit(cache=True, _nrt=False)
def final_approach_command(u, s, v, a, stop_line, amax, b, max_brake, hold_accel):
    """The autopilot's held command ``u`` (m/s²) bounded, every tick, for the final approach
    to a required stop line at ``stop_line`` (m) from s (m), v (m/s), acceleration a (m/s²);
    ``amax``, ``b``: the level's acceleration bound and comfortable deceleration, ``max_brake``
    the vehicle's.

    The plan of :func:`autopilot_command` re-solved from the current state instead of held
    over a decision period: with x the room left to the stopping point (STOP_MARGIN_M before
    the line), braking at (v² + v_c²)/(2x) above v_c = STOP_TAPER_MPS reaches v_c with
    v_c²/b_eff to spare, and below v_c the deceleration tapers as a = −v²/x — the exponential
    release a = −κv with κ = v/x, whose remaining distance v/κ is exactly x: the car comes to
    rest at the stopping point with a → 0 (no stopping jerk) instead of creeping past it.
    It bounds braking below v_c, and any command within STOP_ZONE_M of the stopping point
    (where it also caps acceleration at the creep value).

    Returns (command m/s², hold): ``hold`` — the car is at rest for the stop (below
    STOP_HOLD_MPS, not accelerating, and |a| ≤ ``hold_accel``, ½·b·dt/τ, so that the brakes
    taking over within one tick is half the jerk of a step of b through the lag τ at most).
    """
    x = stop_line - STOP_MARGIN_M - s
    in_zone = x <= STOP_ZONE_M
    if v >= STOP_TAPER_MPS and not in_zone:
        return u, False
    if u < 0.0 and v < STOP_TAPER_MPS:
        u *= v / STOP_TAPER_MPS  # the autopilot releases the brake before standstill
    if in_zone:
        creep = min(0.3 * amax, 0.5)
        if u > creep:
            u = creep
    if in_zone or u < 0.0:
        if x <= 1e-3:
            need = -2.0 * b  # at (or past) the stopping point: stop now
        elif v >= STOP_TAPER_MPS:
            need = -(v * v + STOP_TAPER_MPS * STOP_TAPER_MPS) / (2.0 * x)
        else:
            need = -v * v / x
        if need < -max_brake:
            need = -max_brake
        if need < u:
            u = need
    return u, v < STOP_HOLD_MPS and u <= 0.0 and abs(a) <= hold_accel


@njit(cache=True, _nrt=False)
def wrist_coefficients(wrist, kalman):
    """The wrist model's and the Kalman filter's entries as one tuple of 25 floats.

    Order: wrist A00, A01, A10, A11, B0, B1, C0, C1, D; filter F (row-major, 9), B (3), H (3),
    D. Scalars rather than arrays: the loop reads them without reference counting.
    """
    A = wrist.A
    B = wrist.B
    C = wrist.C
    F = kalman.F
    Bk = kalman.B
    H = kalman.H
    return (
        A[0, 0], A[0, 1], A[1, 0], A[1, 1], B[0], B[1], C[0], C[1], wrist.D,
        F[0, 0], F[0, 1], F[0, 2], F[1, 0], F[1, 1], F[1, 2], F[2, 0], F[2, 1], F[2, 2],
        Bk[0], Bk[1], Bk[2], H[0], H[1], H[2], kalman.D,
    )  # fmt: skip


@njit(cache=True, inline="always")
def wrist_axis_step(w_x, kf_x, ax, ucar, imu_error, car_error, c, k0, k1, k2):
    """One tick of one axis: true wrist (exact ZOH), wrist IMU, car IMU, Kalman filter.

    ``w_x[ax]`` = [x_m, xdot_mps] (true wrist), ``kf_x[ax]`` = [x̂, x̂dot, b̂] (estimate), both
    updated in place. ``imu_error`` = bias + noise of the wrist IMU, ``car_error`` = noise of
    the car IMU (m/s²); ``c``: :func:`wrist_coefficients`; (k0, k1, k2) is this step's Kalman
    gain (designed with filterpy, envs.infant.kalman). Same algebra as
    envs.infant.kalman.kalman_step,
    written on scalars for the loop. Returns (true α_wrist, estimated α_wrist, wrist IMU
    reading) in m/s².
    """
    x0 = w_x[ax, 0]
    x1 = w_x[ax, 1]
    n0 = c[0] * x0 + c[1] * x1 + c[4] * ucar
    n1 = c[2] * x0 + c[3] * x1 + c[5] * ucar
    w_x[ax, 0] = n0
    w_x[ax, 1] = n1
    wtrue = c[6] * n0 + c[7] * n1 + c[8] * ucar
    z = wtrue + imu_error
    u = ucar + car_error
    e0 = kf_x[ax, 0]
    e1 = kf_x[ax, 1]
    e2 = kf_x[ax, 2]
    p0 = c[9] * e0 + c[10] * e1 + c[11] * e2 + c[18] * u
    p1 = c[12] * e0 + c[13] * e1 + c[14] * e2 + c[19] * u
    p2 = c[15] * e0 + c[16] * e1 + c[17] * e2 + c[20] * u
    D = c[24]
    innov = z - D * u - (c[21] * p0 + c[22] * p1 + c[23] * p2)
    p0 += k0 * innov
    p1 += k1 * innov
    p2 += k2 * innov
    kf_x[ax, 0] = p0
    kf_x[ax, 1] = p1
    kf_x[ax, 2] = p2
    west = D * u + c[21] * p0 + c[22] * p1
    return wtrue, west, z


@njit(cache=True, _nrt=False)
def wrist_fault_tick(
    w_x, kf_x, buf, fx, frng, rng, imu_bias, c, gains, gi, u_x, u_y, u_z, g, t, tick, out, row
):
    """One tick of the wrist, both IMUs and the filter with wearable faults (envs.faults).

    The true wrist moves as in :func:`wrist_axis_step` and the sensor noise is drawn from the
    same stream in the same order. The wrist IMU reading (bias + drift + noise, clipped at the
    saturation) and the car IMU reading enter a delay line; the filter predicts with the car
    reading ``fault_car_latency_ticks`` old and updates with the wrist reading
    ``fault_wrist_latency_ticks`` old, unless that sample is lost (a dropout burst or the
    disconnect window) or not yet arrived: then it only predicts, and the age of its last
    wrist sample (``fx[F_AGE]``, s) grows. Gain ``gains[gi]`` is used for an update.
    Writes the true per-axis wrist accelerations to ``out[row]``. Returns (|true α_wrist|,
    |estimated α_wrist|, |wrist IMU reading|, whether the filter updated).
    """
    dt = g.dt_s
    n_buf = buf.shape[0]
    lat_w = int(g.fault_wrist_latency_ticks)
    lat_c = int(g.fault_car_latency_ticks)
    if t >= fx[F_DROP_UNTIL] and g.fault_dropout_rate_hz > 0.0:
        if rng_uniform(frng, 0) < 1.0 - math.exp(-g.fault_dropout_rate_hz * dt):
            fx[F_DROP_UNTIL] = t + g.fault_dropout_burst_s
    t1 = t + dt
    lost = t < fx[F_DROP_UNTIL]
    if g.fault_disconnect_end_s > 0.0:
        if g.fault_disconnect_start_s < t1 <= g.fault_disconnect_end_s:
            lost = True
    update = (not lost) and tick >= lat_w
    slot = tick % n_buf
    zslot = (tick - lat_w) % n_buf
    uslot = (tick - lat_c) % n_buf
    sat = g.fault_saturation_mps2
    drift = g.fault_bias_drift_mps2_per_sqrt_s * math.sqrt(dt)
    k0 = gains[gi, 0]
    k1 = gains[gi, 1]
    k2 = gains[gi, 2]
    D = c[24]
    wt2 = 0.0
    ws2 = 0.0
    wi2 = 0.0
    for ax in range(3):
        if ax == 0:
            ucar = u_x
        elif ax == 1:
            ucar = u_y
        else:
            ucar = u_z
        n_imu, n_car = rng_normal_pair(rng, R_SENSOR)
        x0 = w_x[ax, 0]
        x1 = w_x[ax, 1]
        n0 = c[0] * x0 + c[1] * x1 + c[4] * ucar
        n1 = c[2] * x0 + c[3] * x1 + c[5] * ucar
        w_x[ax, 0] = n0
        w_x[ax, 1] = n1
        wtrue = c[6] * n0 + c[7] * n1 + c[8] * ucar
        if drift > 0.0:
            d0, _ = rng_normal_pair(frng, 0)
            fx[F_DRIFT_X + ax] += drift * d0
        zr = wtrue + imu_bias[ax] + fx[F_DRIFT_X + ax] + g.imu_noise_mps2 * n_imu
        if zr > sat:
            zr = sat
        elif zr < -sat:
            zr = -sat
        buf[slot, ax] = zr
        buf[slot, 3 + ax] = ucar + g.car_noise_mps2 * n_car
        u = buf[uslot, 3 + ax] if tick >= lat_c else 0.0
        e0 = kf_x[ax, 0]
        e1 = kf_x[ax, 1]
        e2 = kf_x[ax, 2]
        p0 = c[9] * e0 + c[10] * e1 + c[11] * e2 + c[18] * u
        p1 = c[12] * e0 + c[13] * e1 + c[14] * e2 + c[19] * u
        p2 = c[15] * e0 + c[16] * e1 + c[17] * e2 + c[20] * u
        if update:
            innov = buf[zslot, ax] - D * u - (c[21] * p0 + c[22] * p1 + c[23] * p2)
            p0 += k0 * innov
            p1 += k1 * innov
            p2 += k2 * innov
        kf_x[ax, 0] = p0
        kf_x[ax, 1] = p1
        kf_x[ax, 2] = p2
        west = D * u + c[21] * p0 + c[22] * p1
        out[row, O_WTRUE_X + ax] = wtrue
        wt2 += wtrue * wtrue
        ws2 += west * west
        wi2 += zr * zr
    if update:
        fx[F_AGE] = lat_w * dt
    else:
        fx[F_AGE] += dt
    return math.sqrt(wt2), math.sqrt(ws2), math.sqrt(wi2), update


# ============================================================================================
# traffic
# ============================================================================================
@njit(cache=True, _nrt=False)
def count_active(veh):
    n = 0
    for k in range(1, veh.shape[0]):
        if veh[k, V_ACTIVE] > 0.5:
            n += 1
    return n


@njit(cache=True, _nrt=False)
def rebuild_order(veh, order, rank):
    n = 0
    for k in range(veh.shape[0]):
        if veh[k, V_ACTIVE] > 0.5:
            order[n] = k
            n += 1
        else:
            rank[k] = -1
    sort_vehicles(veh, order, rank, n)
    return n


@njit(cache=True, _nrt=False)
def try_spawn(veh, g, rng, route, drivers, ego_s, t):
    """Spawn one vehicle ahead of (or behind) the ego if a slot and a safe gap exist."""
    slot = -1
    for k in range(1, veh.shape[0]):
        if veh[k, V_ACTIVE] < 0.5:
            slot = k
            break
    if slot < 0:
        return
    behind = rng_uniform(rng, R_TRAFFIC) < 0.25
    if behind:
        s_new = ego_s - g.window_behind_m + 10.0
    else:
        lo = ego_s + 150.0
        s_new = lo + rng_uniform(rng, R_TRAFFIC) * (g.window_ahead_m - 150.0)
    if s_new < 0.0 or s_new > route.length_m - 50.0:
        return
    seg = seg_at(s_new, route.seg_start_m, route.seg_end_m, 0)
    lane = 0.0
    if route.seg_lanes[seg] == 2 and rng_uniform(rng, R_TRAFFIC) < 0.4:
        lane = 1.0
        end = lanes_end_s(s_new, seg, route.seg_start_m, route.seg_lanes, LANE_END_PERCEPTION_M)
        if end < INF * 0.5:
            lane = 0.0  # not in a left lane that ends before it could merge
    # safe gap to neighbours in that lane
    near_v = -1.0
    for k in range(veh.shape[0]):
        if veh[k, V_ACTIVE] > 0.5 and veh[k, V_LANE] == lane:
            d = veh[k, V_S] - s_new
            if abs(d) < 30.0 or abs(d) < g.vehicle_length_m + 10.0:
                return
            if 0.0 < d < 80.0:
                near_v = veh[k, V_V]
    di = int(rng_uniform(rng, R_TRAFFIC) * drivers.shape[0]) % drivers.shape[0]
    veh[slot, V_ACTIVE] = 1.0
    veh[slot, V_S] = s_new
    veh[slot, V_LANE] = lane
    veh[slot, V_V0F] = drivers[di, 0]
    veh[slot, V_T] = drivers[di, 1]
    veh[slot, V_S0] = drivers[di, 2]
    veh[slot, V_AMAX] = drivers[di, 3]
    veh[slot, V_B] = drivers[di, 4]
    veh[slot, V_SEG] = seg
    v0 = segment_speed_bound(
        seg, route.seg_limit_mps, route.seg_curvature_1pm, drivers[di, 0], g.traffic_lat_accel_mps2
    )
    if near_v >= 0.0 and near_v < v0:
        v0 = near_v
    v_new = 0.8 * v0
    # both it and the vehicles around it must be able to stop behind their leads
    B = g.max_brake_mps2
    for k in range(veh.shape[0]):
        if k != slot and veh[k, V_ACTIVE] > 0.5 and veh[k, V_LANE] == lane:
            d = veh[k, V_S] - s_new
            if d > 0.0:
                need = braking_gap_m(v_new, veh[k, V_V], B, TRAFFIC_REACTION_S)
                if d - g.vehicle_length_m < need + SAFE_MARGIN_M:
                    veh[slot, V_ACTIVE] = 0.0
                    return
            else:
                need = braking_gap_m(veh[k, V_V], v_new, B, TRAFFIC_REACTION_S)
                if -d - g.vehicle_length_m < need + SAFE_MARGIN_M:
                    veh[slot, V_ACTIVE] = 0.0
                    return
    veh[slot, V_V] = v_new
    veh[slot, V_A] = 0.0
    jct_s = route.jct_s_m
    j = 0
    while j < jct_s.shape[0] and jct_s[j] < s_new:
        j += 1
    veh[slot, V_JCT] = j
    veh[slot, V_CLEARED] = 0.0
    veh[slot, V_WAIT] = 0.0
    veh[slot, V_NEXT_LC] = t + rng_uniform(rng, R_TRAFFIC)
    veh[slot, V_IN_COLL] = 0.0


@njit(cache=True, _nrt=False)
def traffic_accel(veh, k, order, rank, n_active, g, t, route, trip):
    """IDM acceleration of traffic vehicle k with stop lines, curves ahead and lane ends."""
    s = veh[k, V_S]
    v = veh[k, V_V]
    seg = int(veh[k, V_SEG])
    alat = g.traffic_lat_accel_mps2
    seg_start_m = route.seg_start_m
    seg_limit_mps = route.seg_limit_mps
    seg_curvature_1pm = route.seg_curvature_1pm
    v0 = segment_speed_bound(seg, seg_limit_mps, seg_curvature_1pm, veh[k, V_V0F], alat)
    lead = leader_of(veh, order, rank, n_active, k, veh[k, V_LANE])
    acc = accel_behind(veh, k, lead, g.vehicle_length_m, v0)
    emergency = False
    if lead >= 0:
        gap = veh[lead, V_S] - s - g.vehicle_length_m
        need = braking_gap_m(v, veh[lead, V_V], g.max_brake_mps2, TRAFFIC_REACTION_S)
        emergency = gap < need + SAFE_MARGIN_M and v > 0.0
    j = int(veh[k, V_JCT])
    stop_s = junction_stop_line(
        s,
        v,
        t,
        j,
        veh[k, V_CLEARED],
        route.jct_s_m,
        route.jct_control,
        trip.signals,
        trip.dwell_s,
        veh[k, V_B],
    )
    if stop_s < INF * 0.5:
        a2 = idm_accel(
            v, v0, stop_s - STOP_MARGIN_M - s, v, veh[k, V_T], 1.0, veh[k, V_AMAX], veh[k, V_B]
        )
        if a2 < acc:
            acc = a2
    if veh[k, V_LANE] > 0.5:
        end = lanes_end_s(s, seg, seg_start_m, route.seg_lanes, LANE_END_PERCEPTION_M)
        if end < INF * 0.5:
            a3 = idm_accel(v, v0, end - s, v, veh[k, V_T], 1.0, veh[k, V_AMAX], veh[k, V_B])
            if a3 < acc:
                acc = a3
    n = seg_start_m.shape[0]
    if seg + 1 < n:
        vb = segment_speed_bound(seg + 1, seg_limit_mps, seg_curvature_1pm, veh[k, V_V0F], alat)
        if vb < v:
            d = max(seg_start_m[seg + 1] - s, 1.0)
            need = (v * v - vb * vb) / (2.0 * d)
            if need > 0.5 * veh[k, V_B] and -need < acc:
                acc = -need
    if emergency or acc < -g.max_brake_mps2:
        acc = -g.max_brake_mps2  # every vehicle brakes at most as hard as the ego can
    return acc


@njit(cache=True, _nrt=False)
def advance_junction(veh, k, s_new, v, dt, jct_s, dwell):
    """Stop-sign/yield dwell bookkeeping for vehicle k now at s_new (m), v (m/s) after dt (s);
    ``jct_s``: stop lines (m), ``dwell``: required standstill (s). True when it crossed one."""
    j = int(veh[k, V_JCT])
    if j >= jct_s.shape[0]:
        return False
    if dwell[j] > 0.0 and veh[k, V_CLEARED] < 0.5:
        if jct_s[j] - s_new < STOP_ZONE_M + 1.0 and v < 0.3:
            veh[k, V_WAIT] += dt
            if veh[k, V_WAIT] >= dwell[j]:
                veh[k, V_CLEARED] = 1.0
    if s_new > jct_s[j]:
        veh[k, V_JCT] = j + 1
        veh[k, V_CLEARED] = 0.0
        veh[k, V_WAIT] = 0.0
        return True
    return False


@njit(cache=True, _nrt=False)
def traffic_bookkeeping(
    veh,
    ego,
    rng,
    order,
    rank,
    n_active,
    g,
    t,
    dt_tr,
    route,
    trip,
):
    """At traffic ticks: segments, junction dwell and turning off, order, MOBIL, collisions."""
    veh_len = g.vehicle_length_m
    seg_start_m = route.seg_start_m
    seg_end_m = route.seg_end_m
    seg_lanes = route.seg_lanes
    jct_s = route.jct_s_m
    dwell_s = trip.dwell_s
    n_jct = jct_s.shape[0]
    despawned = False
    for q in range(n_active):
        k = order[q]
        if k == 0:
            continue
        veh[k, V_SEG] = seg_at(veh[k, V_S], seg_start_m, seg_end_m, veh[k, V_SEG])
        if advance_junction(veh, k, veh[k, V_S], veh[k, V_V], dt_tr, jct_s, dwell_s):
            if rng_uniform(rng, R_TRAFFIC) < g.leave_prob:
                veh[k, V_ACTIVE] = 0.0  # turned off the route
                despawned = True
    if despawned:
        n_active = rebuild_order(veh, order, rank)
    else:
        sort_vehicles(veh, order, rank, n_active)
    # lane changes (MOBIL), each vehicle about once a second
    for q in range(n_active):
        k = order[q]
        if k == 0 or veh[k, V_NEXT_LC] > t:
            continue
        veh[k, V_NEXT_LC] = t + 1.0
        sk = int(veh[k, V_SEG])
        if seg_lanes[sk] < 2:
            if veh[k, V_LANE] > 0.5:
                veh[k, V_LANE] = 0.0  # lane ended at a segment boundary: squeeze in
            continue
        jk = int(veh[k, V_JCT])
        if jk < n_jct and jct_s[jk] - veh[k, V_S] < 30.0:
            continue
        tgt = 1.0 - veh[k, V_LANE]
        v0k = traffic_v0(
            veh, k, route.seg_limit_mps, route.seg_curvature_1pm, g.traffic_lat_accel_mps2
        )
        gain = mobil_gain(veh, order, rank, n_active, k, tgt, v0k, g.traffic_politeness, g, route)
        end = lanes_end_s(veh[k, V_S], sk, seg_start_m, seg_lanes, LANE_END_LC_M)
        th = g.traffic_lc_threshold_mps2
        if tgt > 0.5:
            ok = end >= INF * 0.5 and gain > th + g.keep_right_bias_mps2
        else:
            ok = gain > th - g.keep_right_bias_mps2 or (end < INF * 0.5 and gain > -1e8)
        if ok:
            veh[k, V_LANE] = tgt
    # collisions among traffic, and traffic running into the ego from behind
    for q in range(n_active):
        k = order[q]
        if k == 0:
            continue
        ld = leader_of(veh, order, rank, n_active, k, veh[k, V_LANE])
        hit = ld >= 0 and veh[ld, V_S] - veh[k, V_S] < veh_len
        if hit and veh[k, V_IN_COLL] < 0.5:
            if ld == 0:
                ego[E_COLL] += 1.0
            else:
                ego[E_TR_COLL] += 1.0
            veh[k, V_IN_COLL] = 1.0
        elif not hit:
            veh[k, V_IN_COLL] = 0.0
    return n_active


# ============================================================================================
# the main loop
# ============================================================================================
@njit(cache=True)
def run(
    state: KernelState,
    params: np.ndarray,
    g: np.void,
    route: RouteArrays,
    trip: TripArrays,
    quarter_car: LTIArrays,
    wrist: LTIArrays,
    kalman: KalmanArrays,
    out: np.ndarray,
    stop_s: float,
    max_ticks: int,
    external: int,
) -> tuple[int, int]:
    """Advance the world until the ego reaches ``stop_s`` (m, a checkpoint), ``max_ticks``
    ticks have run (external controller period), the trip time reaches ``g.timeout_s``, or
    the route ends. Writes one row of ``out`` (columns O_*) per tick. Returns (ticks written,
    stop reason STOP_*).

    ``state`` is advanced in place; ``params``: the level's autopilot parameters
    (envs.vehicle.profiles.PARAM_NAMES order); ``g``: the globals record (GLOBALS_DTYPE).
    ``external``: 0 → the built-in autopilot decides the command every P_u; 1 → the command is
    ``ego[E_EXT_U]``, held (the seat's external controller).
    """
    ego = state.ego
    veh = state.veh
    rng = state.rng
    order = state.order
    rank = state.rank
    qc_x = state.qc_x
    w_x = state.w_x
    kf_x = state.kf_x
    fault_buf = state.fault_buf
    fault_x = state.fault_x
    fault_rng = state.fault_rng
    faults_on = g.faults_on > 0.5
    # route and trip arrays as locals: each read of a NamedTuple member costs a reference count
    seg_start_m = route.seg_start_m
    seg_end_m = route.seg_end_m
    seg_limit_mps = route.seg_limit_mps
    seg_curvature_1pm = route.seg_curvature_1pm
    seg_lanes = route.seg_lanes
    jct_s = route.jct_s_m
    jct_maneuver = route.jct_maneuver
    road_z = trip.road_z_m
    imu_bias = trip.imu_bias_mps2
    kf_gains = kalman.gains
    qc_A = quarter_car.A
    qc_B = quarter_car.B
    qc_C = quarter_car.C
    qc_D = quarter_car.D
    wk = wrist_coefficients(wrist, kalman)
    dwell = trip.dwell_s
    dt = g.dt_s
    tau = g.actuator_lag_s
    ed = math.exp(-dt / tau)
    # traffic's decision period: ten ticks at 100 Hz, never longer than TRAFFIC_DECISION_S
    substeps = max(1, int(TRAFFIC_DECISION_S / dt + 1e-9))
    veh_len = g.vehicle_length_m
    route_len = route.length_m
    n_jct = jct_s.shape[0]
    n_out = 0
    reason = STOP_PERIOD
    n_active = rebuild_order(veh, order, rank)
    tick_in_call = 0
    while True:
        t = ego[E_T]
        s = ego[E_S]
        v = ego[E_V]
        if s >= stop_s:
            reason = STOP_CHECKPOINT
            break
        if s >= route_len:
            reason = STOP_ROUTE_END
            break
        if t >= g.timeout_s:
            reason = STOP_TIMEOUT
            break
        if tick_in_call >= max_ticks:
            reason = STOP_PERIOD
            break
        if n_out >= out.shape[0]:
            reason = STOP_TIMEOUT
            break
        seg = seg_at(s, seg_start_m, seg_end_m, ego[E_SEG])
        ego[E_SEG] = seg
        veh[0, V_SEG] = seg
        lane = ego[E_LANE]
        # the ego's driving parameters mirrored into row 0 (traffic's MOBIL sees the ego)
        veh[0, V_V0F] = params[P_SPEED]
        veh[0, V_T] = params[P_T]
        veh[0, V_S0] = params[P_GAP]
        veh[0, V_AMAX] = params[P_AMAX]
        veh[0, V_B] = params[P_B]

        # ---- traffic: spawn/despawn every 0.5 s --------------------------------------------
        if t >= ego[E_NEXT_SPAWN] and g.external_traffic < 0.5:
            ego[E_NEXT_SPAWN] = t + 0.5
            for k in range(1, veh.shape[0]):
                if veh[k, V_ACTIVE] > 0.5:
                    if veh[k, V_S] < s - g.window_behind_m or veh[k, V_S] > route_len:
                        veh[k, V_ACTIVE] = 0.0
            if count_active(veh) < g.target_vehicles:
                try_spawn(veh, g, rng, route, trip.drivers, s, t)
            n_active = rebuild_order(veh, order, rank)

        # ---- ego: lead vehicle, stop line -------------------------------------------------
        lead, lead_gap, lead_v, stop_line = perceive(
            veh, order, rank, n_active, s, v, t, lane, seg, params[P_B], g, route, trip
        )
        j_ego = int(veh[0, V_JCT])

        # ---- ego decision (built-in autopilot) -------------------------------------------
        decide = False
        if external == 0:
            if t >= ego[E_NEXT_DEC] - 1e-9:
                decide = True
            elif stop_line < INF * 0.5:
                # event-triggered update between decisions: the held command cannot stop us
                room = stop_line - STOP_MARGIN_M - s
                if v > 0.5 and ego[E_U] > -v * v / (2.0 * max(room, 0.3)) + 0.5 * params[P_B]:
                    if room < v * params[P_PERIOD] * 2.0:
                        decide = True
        if decide:
            ego[E_U] = autopilot_command(
                s,
                v,
                params,
                lead_gap,
                lead_v,
                route,
                seg,
                stop_line,
                g.lookahead_m,
                g.max_brake_mps2,
                tau,
                ego[E_A],
            )
            if t >= ego[E_NEXT_DEC] - 1e-9:
                ego[E_NEXT_DEC] = t + max(params[P_PERIOD], dt)
        elif external == 1:
            ego[E_U] = ego[E_EXT_U]
        u = ego[E_U]
        hold = False
        if external == 0:
            if stop_line < INF * 0.5:
                # the final approach to a required stop, re-planned every tick
                u, hold = final_approach_command(
                    u, s, v, ego[E_A], stop_line, params[P_AMAX], params[P_B],
                    g.max_brake_mps2, 0.5 * params[P_B] * dt / tau,
                )
            elif u < 0.0 and v < STOP_TAPER_MPS:
                u *= v / STOP_TAPER_MPS  # the autopilot releases the brake before standstill
        # ego lane change decision (MOBIL at the level's parameters), at decision instants
        if (decide or (external == 1 and tick_in_call == 0)) and ego[E_LC_ACTIVE] < 0.5:
            lanes_here = seg_lanes[seg]
            near_jct = False
            j = j_ego
            if j < n_jct and jct_s[j] - s < 40.0:
                near_jct = True
            if lanes_here == 2 and not near_jct and v > 3.0:
                end = lanes_end_s(s, seg, seg_start_m, seg_lanes, LANE_END_LC_M)
                v0_ego = segment_speed_bound(
                    seg, seg_limit_mps, seg_curvature_1pm, params[P_SPEED], params[P_ALAT]
                )
                target = -1.0
                if lane < 0.5 and params[P_LC] > 0.5 and end >= INF * 0.5:
                    gain = mobil_gain(
                        veh, order, rank, n_active, 0, 1.0, v0_ego, params[P_POL], g, route
                    )
                    if gain > params[P_OVT] + g.keep_right_bias_mps2:
                        target = 1.0
                elif lane > 0.5:
                    gain = mobil_gain(
                        veh, order, rank, n_active, 0, 0.0, v0_ego, params[P_POL], g, route
                    )
                    if end < INF * 0.5 and gain > -INF * 0.5:
                        target = 0.0  # mandatory: the lane ends
                    elif gain > params[P_OVT] - g.keep_right_bias_mps2:
                        if rng_uniform(rng, R_EGO) < params[P_KEEPR]:
                            target = 0.0
                if target >= 0.0:
                    ego[E_LC_ACTIVE] = 1.0
                    ego[E_LC_Y0] = ego[E_Y]
                    ego[E_LC_Y1] = target * g.lane_width_m
                    ego[E_LC_T0] = t
                    ego[E_LC_DUR] = params[P_LCDUR]
                    ego[E_LANE] = target
                    veh[0, V_LANE] = target
                    lane = target
                    # the new lane's lead, seen at any distance for the rest of this tick
                    new_lead, new_gap, new_v = perceive_lead(
                        veh, order, rank, n_active, s, lane, veh_len, INF
                    )
                    lead = new_lead
                    lead_gap = new_gap
                    if new_lead >= 0:
                        lead_v = new_v

        # ---- safety layer: AEB on time-to-collision ------------------------------------
        ttc = INF
        # braking distance: can the ego, its brake building up through the actuator lag
        # (effective speed v + (a + B)τ), still stop behind the lead braking at B?
        too_close = False
        if lead >= 0 and v > 0.0:
            B = g.max_brake_mps2
            v_eff = v + (ego[E_A] + B) * tau
            gap_true = veh[lead, V_S] - s - veh_len
            need = braking_gap_m(v_eff, veh[lead, V_V], B, dt) + 0.3 * params[P_GAP]
            too_close = gap_true < need
        if too_close and lead_gap >= INF * 0.5:
            u = -g.max_brake_mps2  # beyond the preview, the AEB's own sensor sees it
            if ego[E_IN_AEB] < 0.5:
                ego[E_AEB] += 1.0
                ego[E_IN_AEB] = 1.0
        elif lead_gap < INF * 0.5:
            closing = v - lead_v
            if closing > 0.01:
                ttc = max(lead_gap, 0.0) / closing
            if ttc < ego[E_MIN_TTC]:
                ego[E_MIN_TTC] = ttc
            if ttc < g.aeb_ttc_s or lead_gap < 0.3 * params[P_GAP] or too_close:
                u = -g.max_brake_mps2
                if ego[E_IN_AEB] < 0.5:
                    ego[E_AEB] += 1.0
                    ego[E_IN_AEB] = 1.0
            else:
                ego[E_IN_AEB] = 0.0
        else:
            ego[E_IN_AEB] = 0.0

        # ---- ego longitudinal: exact first-order lag with held u ----------------------
        a0 = ego[E_A]
        da = a0 - u
        a1 = u + da * ed
        v1 = v + u * dt + da * tau * (1.0 - ed)
        s1 = s + v * dt + 0.5 * u * dt * dt + da * tau * (dt - tau * (1.0 - ed))
        if v1 < 0.0 or hold:
            # standstill: the brakes hold the car (no creeping backwards; at a stop line,
            # when final_approach_command says so: the tapered brake has brought a to ≈ 0)
            s1 = s + 0.5 * v * dt
            v1 = 0.0
            a1 = 0.0
        elif s1 < s:
            # the speed dipped below zero within the tick and came back (a lagged brake
            # released at standstill): the brakes hold the car there instead
            s1 = s
        a_long = a1
        # the wrist sees the tick's mean acceleration (exact Δv/dt): its ZOH input then errs
        # only to second order in the tick for the smooth lagged acceleration
        a_mean = (v1 - v) / dt
        ego[E_S] = s1
        ego[E_V] = v1
        ego[E_A] = a1

        # ---- ego lateral: lane-change manoeuvre and curvature ---------------------------
        ydd = 0.0
        if ego[E_LC_ACTIVE] > 0.5:
            tau_lc = (t + dt - ego[E_LC_T0]) / ego[E_LC_DUR]
            dy = ego[E_LC_Y1] - ego[E_LC_Y0]
            if tau_lc >= 1.0:
                ego[E_Y] = ego[E_LC_Y1]
                ego[E_LC_ACTIVE] = 0.0
            else:
                x = tau_lc
                ego[E_Y] = ego[E_LC_Y0] + dy * (10 * x**3 - 15 * x**4 + 6 * x**5)
                ydd = dy * (60 * x - 180 * x**2 + 120 * x**3) / (ego[E_LC_DUR] ** 2)
        # the path's curvature eases into the road's over CURVE_EASING_M (clothoid-like),
        # dκ/ds = (κ_road − κ)/L: no step in lateral acceleration at curve entry
        kappa_road = seg_curvature_1pm[seg_at(s1, seg_start_m, seg_end_m, seg)]
        w_ease = 1.0 - math.exp(-(s1 - s) / CURVE_EASING_M)
        kappa = ego[E_KAPPA] + (kappa_road - ego[E_KAPPA]) * w_ease
        ego[E_KAPPA] = kappa
        a_lat = v1 * v1 * kappa + ydd
        vv = max(v1, 1.0)
        kappa_path = kappa + ydd / (vv * vv)
        steer = math.atan(g.wheelbase_m * kappa_path) * g.steering_ratio

        # ---- vertical: quarter car on the road profile (ZOH of road height) -------------
        a_vert = 0.0
        if g.roughness_on > 0.5:
            pos = s1 / g.road_dx_m
            i0 = int(pos)
            if i0 >= road_z.shape[0] - 1:
                i0 = road_z.shape[0] - 2
            fr = pos - i0
            zr = road_z[i0] * (1.0 - fr) + road_z[i0 + 1] * fr
            lti_step(qc_x, zr, qc_A, qc_B)
            a_vert = lti_output(qc_x, zr, qc_C, qc_D)

        # ---- wrist (true), IMUs and Kalman filter, per axis ------------------------------
        kstep = int(ego[E_KF_STEP])
        gi = kstep if kstep < kf_gains.shape[0] else kf_gains.shape[0] - 1
        wt2 = 0.0
        ws2 = 0.0
        wi2 = 0.0
        if faults_on:
            w_true, w_sensed, w_imu, updated = wrist_fault_tick(
                w_x, kf_x, fault_buf, fault_x, fault_rng, rng, imu_bias, wk, kf_gains, gi,
                a_mean, a_lat, a_vert, g, t, int(ego[E_TICK]), out, n_out,
            )
            if updated:  # the gain sequence advances with the filter's updates
                ego[E_KF_STEP] = kstep + 1
            wt2 = w_true * w_true
            ws2 = w_sensed * w_sensed
            wi2 = w_imu * w_imu
            out[n_out, O_WAGE] = fault_x[F_AGE]
        else:
            ego[E_KF_STEP] = kstep + 1
            out[n_out, O_WAGE] = 0.0
        for ax in range(3 if not faults_on else 0):
            if ax == 0:
                ucar = a_mean
            elif ax == 1:
                ucar = a_lat
            else:
                ucar = a_vert
            n_imu, n_car = rng_normal_pair(rng, R_SENSOR)
            wtrue, west, z = wrist_axis_step(
                w_x,
                kf_x,
                ax,
                ucar,
                imu_bias[ax] + g.imu_noise_mps2 * n_imu,
                g.car_noise_mps2 * n_car,
                wk,
                kf_gains[gi, 0],
                kf_gains[gi, 1],
                kf_gains[gi, 2],
            )
            out[n_out, O_WTRUE_X + ax] = wtrue
            wt2 += wtrue * wtrue
            ws2 += west * west
            wi2 += z * z

        # ---- traffic: accelerations then ballistic update ---------------------------------
        veh[0, V_S] = s1
        veh[0, V_V] = v1
        veh[0, V_A] = a1
        veh[0, V_LANE] = ego[E_LANE]
        traffic_tick = int(ego[E_TICK]) % substeps == 0 and g.external_traffic < 0.5
        if traffic_tick:
            for q in range(n_active):
                k = order[q]
                if k != 0:
                    veh[k, V_A] = traffic_accel(veh, k, order, rank, n_active, g, t, route, trip)
        # traffic kinematics every tick with the acceleration held between traffic ticks
        for q in range(n_active):
            k = order[q]
            if k == 0:
                continue
            vk = veh[k, V_V]
            ak = veh[k, V_A]
            vn = vk + ak * dt
            if vn < 0.0:
                veh[k, V_S] += 0.5 * vk * dt
                vn = 0.0
            else:
                veh[k, V_S] += vk * dt + 0.5 * ak * dt * dt
            veh[k, V_V] = vn
        advance_junction(veh, 0, s1, v1, dt, jct_s, dwell)
        # the ego's own collisions, every tick
        if lead >= 0:
            hit = veh[lead, V_S] - s1 < veh_len and veh[lead, V_LANE] == ego[E_LANE]
            if hit and ego[E_IN_COLL] < 0.5:
                ego[E_COLL] += 1.0
                ego[E_IN_COLL] = 1.0
            elif not hit:
                ego[E_IN_COLL] = 0.0
        if traffic_tick:
            n_active = traffic_bookkeeping(
                veh,
                ego,
                rng,
                order,
                rank,
                n_active,
                g,
                t,
                dt * substeps,
                route,
                trip,
            )

        # ---- turn signal ------------------------------------------------------------------
        sig_on = 1.0 if ego[E_LC_ACTIVE] > 0.5 else 0.0
        jn = int(veh[0, V_JCT])
        if jn < n_jct and jct_maneuver[jn] != M_STRAIGHT and jct_s[jn] - s1 < TURN_SIGNAL_BEFORE_M:
            sig_on = 1.0
        if (
            jn > 0
            and jct_maneuver[jn - 1] != M_STRAIGHT
            and s1 - jct_s[jn - 1] < TURN_SIGNAL_AFTER_M
        ):
            sig_on = 1.0

        # ---- outputs ------------------------------------------------------------------------
        t1 = t + dt
        ego[E_T] = t1
        ego[E_YDD] = ydd
        ego[E_TICK] += 1.0
        out[n_out, O_T] = t1
        out[n_out, O_S] = s1
        out[n_out, O_V] = v1
        out[n_out, O_ALONG] = a_long
        out[n_out, O_ALAT] = a_lat
        out[n_out, O_AVERT] = a_vert
        out[n_out, O_U] = u
        out[n_out, O_WTRUE] = math.sqrt(wt2)
        out[n_out, O_WSENSED] = math.sqrt(ws2)
        out[n_out, O_WIMU] = math.sqrt(wi2)
        out[n_out, O_Y] = ego[E_Y]
        out[n_out, O_LANE] = ego[E_LANE]
        out[n_out, O_GAP] = lead_gap if lead_gap < INF * 0.5 else np.inf
        out[n_out, O_STEER] = steer
        out[n_out, O_TURNSIG] = sig_on
        n_out += 1
        tick_in_call += 1
    return n_out, reason
