"""The compiled world's state by name: every column index, record and code the kernel shares.

The ego's state, the vehicle table and the output columns are float64 arrays whose column
indices (``E_*``, ``V_*``, ``O_*``) are generated from the name tuples :data:`EGO_FIELDS`,
:data:`VEHICLE_FIELDS` and :data:`envs.schema.KERNEL_TICK_FIELDS`; the per-trip globals are one
structured record (:data:`GLOBALS_DTYPE`, from :data:`GLOBAL_FIELDS`, whose fault entries come
from :data:`envs.faults.KERNEL_GLOBAL_FIELDS`); the fault state's columns (``F_*``) from
:data:`FAULT_FIELDS`. The state and a trip's fixed arrays travel as the NamedTuples
:class:`KernelState` and :class:`TripArrays`. Random draws come from xorshift64* streams
(``R_*``) whose states are part of the state (:func:`rng_uniform`, :func:`rng_normal_pair`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from envs.faults import KERNEL_GLOBAL_FIELDS, KERNEL_STATE_FIELDS
from envs.schema import KERNEL_TICK_FIELDS, TICK_COLUMN
from envs.vehicle.profiles import P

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
    "timeout_s",  # absolute trip time at which the current call must stop (the time wall)
    # the deadlock detector: a section ends (STOP_DEADLOCK) when the ego has not advanced
    # deadlock_progress_m within deadlock_window_s of simulated time
    "deadlock_window_s",
    "deadlock_progress_m",
    # wearable faults (envs.faults.kernel_globals): faults_on = 0 runs the fault-free path,
    # then one global per kernel setting of envs.faults.FaultsConfig, in its field order
    "faults_on",
    *KERNEL_GLOBAL_FIELDS,
    # 1: traffic is driven from outside (envs.sim.sumo_backend): no spawning, no traffic
    # accelerations or bookkeeping; rows keep their given acceleration (kinematics only)
    "external_traffic",
    # the comfort shield (envs.kernel.shield; envs.config.ShieldConfig): 1 = on
    "shield_on",
    "shield_period_s",  # decision period
    "shield_bound_mps2",  # wrist bound: wake threshold × margin
    "shield_preempt",  # 1: brake early enough for a comfortable stop at a required stop line
    "shield_comfort_decel_mps2",  # the deceleration whose lagged step keeps the wrist at the bound
    "shield_robust",  # 1: the corner wrist models are advanced every tick
    "shield_lead_decel_mps2",  # the lead's braking the stop preemption assumes
    "shield_wrist_cx",  # the nominal wrist's α = cx·x + cv·ẋ (−k/m, −c/m), for the other axes
    "shield_wrist_cv",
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
    "progress_anchor_m",  # where the ego last advanced deadlock_progress_m (set per section)
    "progress_anchor_s",  # when it was there (trip time)
    "shield_next_s",  # the comfort shield's next periodic decision (trip time)
    "shield_nominal_mps2",  # the seated command at its last decision
    "shield_command_mps2",  # the command it returned then (held until the next decision)
    "shield_decisions",  # its decisions (count)
    "shield_interventions",  # decisions that changed the command (count)
    "shield_infeasible",  # decisions where no command met the comfort bound (count)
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
E_PROG_S = EGO["progress_anchor_m"]
E_PROG_T = EGO["progress_anchor_s"]
E_SH_NEXT = EGO["shield_next_s"]
E_SH_UNOM = EGO["shield_nominal_mps2"]
E_SH_U = EGO["shield_command_mps2"]
E_SH_DEC = EGO["shield_decisions"]
E_SH_INT = EGO["shield_interventions"]
E_SH_INF = EGO["shield_infeasible"]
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
    shield_x: np.ndarray  # (n_models, 2): the comfort shield's corner wrist models [x, ẋ]


class ShieldArrays(NamedTuple):
    """The comfort shield's prediction (envs.sim.comfort_shield.shield_arrays)."""

    rows: np.ndarray  # (n_models, n_samples, 4): α_k = rows·(a, x_w, ẋ_w, u) per model
    bank_a: np.ndarray  # (n_models, 2, 2): each corner model's wrist over one tick (ZOH)
    bank_b: np.ndarray  # (n_models, 2): ... and its input column (the car's acceleration)


class TripArrays(NamedTuple):
    """A trip's fixed arrays beside its route (drawn from the trip seed)."""

    signals: np.ndarray  # (n_jct, 4): green, yellow, red, offset (s)
    dwell_s: np.ndarray  # (n_jct,): required standstill at the line (0: none)
    drivers: np.ndarray  # (n, 5): desired-speed factor, T (s), s0 (m), a, b (m/s²)
    road_z_m: np.ndarray  # road height on a road_dx_m grid
    imu_bias_mps2: np.ndarray  # (3,): wrist IMU bias per axis


# fault state (KernelState.fault_x, all 0 at a trip's start): the age of the filter's last
# wrist sample, then the columns the fault settings keep (envs.faults.KERNEL_STATE_FIELDS)
FAULT_FIELDS = ("wrist_sample_age_s", *KERNEL_STATE_FIELDS)
FAULT = {name: i for i, name in enumerate(FAULT_FIELDS)}
F_AGE = FAULT["wrist_sample_age_s"]
F_DROP_UNTIL = FAULT["dropout_until_s"]  # a dropout burst lasts until this trip time (s)
F_DRIFT_X = FAULT["bias_drift_x_mps2"]  # the wrist IMU bias's drift per axis (y, z follow)
N_FAULT = len(FAULT_FIELDS)
assert FAULT["bias_drift_z_mps2"] == F_DRIFT_X + 2

# stop reasons (STOP_NAMES: their names, as the section table's ``end_reason`` writes them)
STOP_CHECKPOINT = 0
STOP_PERIOD = 1
STOP_TIMEOUT = 2  # the section's time wall
STOP_ROUTE_END = 3
STOP_DEADLOCK = 4  # no forward progress (deadlock_progress_m within deadlock_window_s)
STOP_NAMES = ("checkpoint", "period", "time_wall", "route_end", "deadlock")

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

INF = 1.0e9  # "none" for gaps and stop lines (m)


# random numbers: xorshift64* streams (state in a uint64 array, part of the snapshot)
@njit(cache=True, _nrt=False)
def rng_uniform(rng, k):
    """A uniform draw in [0, 1) from stream ``rng[k]`` (advanced in place)."""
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
