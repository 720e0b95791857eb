"""The compiled 100 Hz loop (numba): each tick the traffic window, the ego's perception and
command, its motion, the quarter car, the wrist and its sensors, then traffic's motion.

This is the one place written by hand for speed (``docs/architecture.md#performance-intent``):
the loop advances the whole world tick by tick without returning to Python, until the ego
crosses a checkpoint, the external controller's period ends, the ego makes no forward progress
for ``g.deadlock_window_s`` (a deadlock) or the section reaches its time wall. State
lives in flat float64 arrays (so a snapshot is a copy of a few arrays); every random draw comes
from xorshift streams whose states are part of that state (:mod:`envs.kernel.layout`). The
steps live by concern: :mod:`~envs.kernel.road`, :mod:`~envs.kernel.traffic`,
:mod:`~envs.kernel.autopilot`, :mod:`~envs.kernel.ego`, :mod:`~envs.kernel.sensing`.

Reference counting: numba counts references to arrays each time a function binds one to a
variable (an argument, a NamedTuple member, an inlined call's parameter), with atomic
operations that can dominate a tick. The steps allocate nothing and are compiled with
``_nrt=False`` (no reference counting inside them, so they take the NamedTuples
:class:`~envs.kernel.layout.KernelState`, :class:`~envs.kernel.layout.TripArrays`,
:class:`envs.maps.route.RouteArrays` whole and read their members freely; the
``inline="always"`` ones become part of their caller at numba's level). Only :func:`run`, which
needs the runtime for the inlined ``envs.linear`` kernels of the quarter car, counts
references, and it reads the members it uses every tick into locals once before the loop.

Calls: a call passes each NamedTuple flattened into its arrays' pointers, shapes and strides
(``KernelState`` + ``TripArrays`` + ``KalmanArrays`` are some 200 scalars), which per tick cost
as much as the tick itself. The steps run every tick are therefore also ``forceinline=True``:
LLVM inlines them into :func:`run` (they stay compiled without reference counting), and the
loop runs as fast as when it was written as one function. Steps run at decisions or traffic
ticks only are plain calls.

Models (sources): the ego's longitudinal and lateral motion :mod:`envs.kernel.ego`; traffic
IDM and MOBIL :mod:`envs.kernel.traffic`; the quarter car (exact ZOH, envs.vehicle.roughness),
wrist and Kalman filter (envs.infant.wrist, envs.infant.kalman; python-control, filterpy) —
the loop only applies their matrices and gains.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from envs.kernel.autopilot import aeb_command, ego_command, ego_lane_decision, perceive
from envs.kernel.ego import ego_collision, ego_lateral, ego_longitudinal, turn_signal
from envs.kernel.layout import (
    E_LANE,
    E_NEXT_SPAWN,
    E_PROG_S,
    E_PROG_T,
    E_S,
    E_SEG,
    E_T,
    E_TICK,
    E_V,
    E_Y,
    E_YDD,
    INF,
    O_ALAT,
    O_ALONG,
    O_AVERT,
    O_GAP,
    O_LANE,
    O_S,
    O_STEER,
    O_T,
    O_TURNSIG,
    O_U,
    O_V,
    O_WIMU,
    O_WSENSED,
    O_WTRUE,
    O_Y,
    P_AMAX,
    P_B,
    P_GAP,
    P_SPEED,
    P_T,
    STOP_CHECKPOINT,
    STOP_DEADLOCK,
    STOP_PERIOD,
    STOP_ROUTE_END,
    STOP_TIMEOUT,
    V_A,
    V_AMAX,
    V_B,
    V_S0,
    V_SEG,
    V_T,
    V_V0F,
    KernelState,
    ShieldArrays,
    TripArrays,
)
from envs.kernel.road import road_height_m, seg_at
from envs.kernel.sensing import wrist_coefficients, wrist_tick
from envs.kernel.shield import shield_bank_tick, shield_tick
from envs.kernel.traffic import (
    TRAFFIC_DECISION_S,
    rebuild_order,
    traffic_bookkeeping,
    traffic_motion_step,
    traffic_window_step,
)
from envs.linear import LTIArrays, lti_output, lti_step
from envs.maps.route import RouteArrays

if TYPE_CHECKING:
    from envs.infant.kalman import KalmanArrays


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
    shield: ShieldArrays,
) -> tuple[int, int]:
    """Advance the world until the ego reaches ``stop_s`` (m, a checkpoint), ``max_ticks``
    ticks have run (external controller period), the ego has not advanced
    ``g.deadlock_progress_m`` (m) past ``ego[E_PROG_S]`` within ``g.deadlock_window_s`` (s) of
    ``ego[E_PROG_T]`` (a deadlock; the anchor moves on each time it has), the trip time
    reaches ``g.timeout_s`` (the section's time wall), or the route ends. Writes one row of
    ``out`` (columns O_*) per tick. Returns (ticks written, stop reason STOP_*).

    ``state`` is advanced in place; ``params``: the level's autopilot parameters
    (envs.vehicle.profiles.PARAM_NAMES order); ``g``: the globals record (GLOBALS_DTYPE).
    ``external``: 0 → the built-in autopilot decides the command every P_u; 1 → the command is
    ``ego[E_EXT_U]``, held (the seat's external controller). ``shield``: the comfort shield's
    prediction, used when ``g.shield_on`` (:mod:`envs.kernel.shield`; it filters either
    command before the AEB).
    """
    ego = state.ego
    veh = state.veh
    order = state.order
    rank = state.rank
    qc_x = state.qc_x
    kf_x = state.kf_x
    shield_x = state.shield_x
    sh_rows = shield.rows
    sh_bank_a = shield.bank_a
    sh_bank_b = shield.bank_b
    shield_on = g.shield_on > 0.5
    shield_bank = g.shield_robust > 0.5
    # route and trip arrays as locals: each read of a NamedTuple member costs a reference count
    seg_start_m = route.seg_start_m
    seg_end_m = route.seg_end_m
    seg_curvature_1pm = route.seg_curvature_1pm
    jct_s = route.jct_s_m
    jct_maneuver = route.jct_maneuver
    road_z = trip.road_z_m
    qc_A = quarter_car.A
    qc_B = quarter_car.B
    qc_C = quarter_car.C
    qc_D = quarter_car.D
    wk = wrist_coefficients(wrist, kalman)
    dt = g.dt_s
    tau = g.actuator_lag_s
    ed = math.exp(-dt / tau)
    # traffic's decision period: ten ticks at 100 Hz, never longer than TRAFFIC_DECISION_S
    substeps = max(1, int(TRAFFIC_DECISION_S / dt + 1e-9))
    veh_len = g.vehicle_length_m
    route_len = route.length_m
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
        if s - ego[E_PROG_S] >= g.deadlock_progress_m:
            ego[E_PROG_S] = s
            ego[E_PROG_T] = t
        elif t - ego[E_PROG_T] >= g.deadlock_window_s:
            reason = STOP_DEADLOCK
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

        # traffic window: vehicles leave behind the ego and spawn, every 0.5 s
        if t >= ego[E_NEXT_SPAWN] and g.external_traffic < 0.5:
            n_active = traffic_window_step(state, g, route, trip, s, t)

        # the ego: perception, command, lane change at decision instants, AEB
        lead, lead_gap, lead_v, stop_line = perceive(
            veh, order, rank, n_active, s, v, t, lane, seg, params[P_B], g, route, trip
        )
        u, hold, decide = ego_command(
            ego, params, g, route, external, s, v, t, seg, lead_gap, lead_v, stop_line
        )
        if shield_on and not hold:
            lead_a = veh[lead, V_A] if lead >= 0 else 0.0
            u = shield_tick(ego, kf_x, shield_x, sh_rows, g, params, route, u, t, s, v, seg,
                            lead_gap, lead_v, lead_a, stop_line)
        if decide or (external == 1 and tick_in_call == 0):
            lane, lead, lead_gap, lead_v = ego_lane_decision(
                state, params, g, route, n_active, s, v, t, seg, lane, lead, lead_gap, lead_v
            )
        u = aeb_command(ego, veh, params, g, lead, lead_gap, lead_v, s, v, u)

        # the ego's motion
        s1, v1, a_long, a_mean = ego_longitudinal(ego, s, v, u, hold, dt, tau, ed)
        if shield_bank:
            shield_bank_tick(shield_x, sh_bank_a, sh_bank_b, a_mean)
        ydd, a_lat, steer = ego_lateral(
            ego, g, seg_start_m, seg_end_m, seg_curvature_1pm, s, s1, v1, seg, t
        )

        # vertical: quarter car on the road profile (ZOH of road height)
        a_vert = 0.0
        if g.roughness_on > 0.5:
            z_road = road_height_m(road_z, s1, g.road_dx_m)
            lti_step(qc_x, z_road, qc_A, qc_B)
            a_vert = lti_output(qc_x, z_road, qc_C, qc_D)

        # the wrist (true), both IMUs and the Kalman filter
        wt2, ws2, wi2 = wrist_tick(state, trip, kalman, wk, g, a_mean, a_lat, a_vert, t, out, n_out)

        # traffic: accelerations, motion, collisions (the ego's every tick), bookkeeping
        traffic_tick = int(ego[E_TICK]) % substeps == 0 and g.external_traffic < 0.5
        traffic_motion_step(state, n_active, g, route, trip, t, traffic_tick)
        ego_collision(ego, veh, lead, veh_len)
        if traffic_tick:
            n_active = traffic_bookkeeping(state, n_active, g, t, dt * substeps, route, trip)
        sig_on = turn_signal(ego, veh, jct_s, jct_maneuver, s1)

        # outputs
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
