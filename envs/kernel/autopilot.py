"""The ego's perception and its command: what it sees, the built-in cruise autopilot, its lane
changes and the AEB.

Perception (:func:`perceive`) is the one the loop uses and, through :func:`perceive_on`, the
seat's context for external controllers. The autopilot follows the lead by IDM, stops
comfortably at required stop lines, previews lower speed bounds ahead and plans from the state
predicted through the actuator lag and its decision period; it changes lanes by MOBIL at the
level's parameters (Kesting, Treiber & Helbing 2007). The AEB brakes at the vehicle's limit on a
short time-to-collision or a gap the ego could no longer brake for. ``params`` are the level's
autopilot parameters (columns ``P_*``). Units: m, m/s, m/s², s.
"""

from __future__ import annotations

import math

from numba import njit

from envs.kernel.layout import (
    E_A,
    E_AEB,
    E_EXT_U,
    E_IN_AEB,
    E_LANE,
    E_LC_ACTIVE,
    E_LC_DUR,
    E_LC_T0,
    E_LC_Y0,
    E_LC_Y1,
    E_MIN_TTC,
    E_NEXT_DEC,
    E_S,
    E_SEG,
    E_T,
    E_U,
    E_V,
    E_Y,
    INF,
    P_ALAT,
    P_AMAX,
    P_B,
    P_GAP,
    P_KEEPR,
    P_LC,
    P_LCDUR,
    P_OVT,
    P_PERIOD,
    P_POL,
    P_SPEED,
    P_T,
    R_EGO,
    V_CLEARED,
    V_JCT,
    V_LANE,
    V_S,
    V_V,
    rng_uniform,
)
from envs.kernel.road import (
    LANE_END_LC_M,
    LANE_END_PERCEPTION_M,
    STOP_MARGIN_M,
    STOP_ZONE_M,
    braking_gap_m,
    idm_accel,
    junction_stop_line,
    lanes_end_s,
    seg_at,
    segment_speed_bound,
)
from envs.kernel.traffic import leader_of, mobil_gain

PLAN_DECEL_FRACTION = 0.7  # preview plans its braking at this fraction of b
STOP_TAPER_MPS = 1.5  # below this speed the stopping deceleration tapers (m/s)
STOP_HOLD_MPS = 0.1  # at a stop line the brakes may take over below this speed (m/s)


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


@njit(cache=True, _nrt=False, forceinline=True)
def ego_command(ego, params, g, route, external, s, v, t, seg, lead_gap, lead_v, stop_line):
    """The ego's longitudinal command this tick at s (m), v (m/s), time t (s), segment ``seg``,
    seeing the lead at ``lead_gap`` (m) with speed ``lead_v`` and the stop line ``stop_line``
    (m, INF: none).

    ``external`` 0: the built-in autopilot decides (:func:`autopilot_command`) every decision
    period and between decisions when the held command could not stop it at the line, and the
    final approach to a stop is re-planned every tick (:func:`final_approach_command`);
    1: the command is ``ego[E_EXT_U]``, held. The held command stays in ``ego[E_U]``.
    Returns (command m/s², hold: the brakes take over at a stop, decided: the autopilot
    decided this tick).
    """
    dt = g.dt_s
    tau = g.actuator_lag_s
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
    return u, hold, decide


@njit(cache=True, _nrt=False)
def ego_lane_decision(state, params, g, route, n_active, s, v, t, seg, lane, lead, gap, lead_v):
    """At a decision instant, whether the ego starts a lane change (MOBIL at the level's
    parameters; keep right with probability P_KEEPR; mandatory where the left lane ends), at
    s (m), v (m/s), time t (s), in ``lane``, segment ``seg``.

    A change starts the quintic manoeuvre (``E_LC_*``, run by :func:`envs.kernel.ego.ego_lateral`)
    and the new lane's lead is seen at any distance for the rest of the tick. Returns (lane,
    lead row or −1, lead gap m, lead speed m/s), the given ones when nothing changes.
    """
    ego = state.ego
    veh = state.veh
    order = state.order
    rank = state.rank
    if ego[E_LC_ACTIVE] >= 0.5:
        return lane, lead, gap, lead_v
    seg_lanes = route.seg_lanes
    jct_s = route.jct_s_m
    lanes_here = seg_lanes[seg]
    near_jct = False
    j = int(veh[0, V_JCT])
    if j < jct_s.shape[0] and jct_s[j] - s < 40.0:
        near_jct = True
    if lanes_here == 2 and not near_jct and v > 3.0:
        end = lanes_end_s(s, seg, route.seg_start_m, seg_lanes, LANE_END_LC_M)
        v0_ego = segment_speed_bound(
            seg, route.seg_limit_mps, route.seg_curvature_1pm, params[P_SPEED], params[P_ALAT]
        )
        target = -1.0
        if lane < 0.5 and params[P_LC] > 0.5 and end >= INF * 0.5:
            gain = mobil_gain(veh, order, rank, n_active, 0, 1.0, v0_ego, params[P_POL], g, route)
            if gain > params[P_OVT] + g.keep_right_bias_mps2:
                target = 1.0
        elif lane > 0.5:
            gain = mobil_gain(veh, order, rank, n_active, 0, 0.0, v0_ego, params[P_POL], g, route)
            if end < INF * 0.5 and gain > -INF * 0.5:
                target = 0.0  # mandatory: the lane ends
            elif gain > params[P_OVT] - g.keep_right_bias_mps2:
                if rng_uniform(state.rng, R_EGO) < params[P_KEEPR]:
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
                veh, order, rank, n_active, s, lane, g.vehicle_length_m, INF
            )
            lead = new_lead
            gap = new_gap
            if new_lead >= 0:
                lead_v = new_v
    return lane, lead, gap, lead_v


@njit(cache=True, _nrt=False, forceinline=True)
def aeb_command(ego, veh, params, g, lead, lead_gap, lead_v, s, v, u):
    """The safety layer over the command ``u`` (m/s²): full braking when the time to collision
    with the perceived lead falls below ``aeb_ttc_s``, the gap below 0.3 × the level's gap, or
    the ego could no longer stop behind the lead (its own sensor sees one beyond the preview).
    Counts activations and tracks the trip's least time to collision. Returns the command."""
    tau = g.actuator_lag_s
    ttc = INF
    # braking distance: can the ego, its brake building up through the actuator lag
    # (effective speed v + (a + B)τ), still stop behind the lead braking at B?
    too_close = False
    if lead >= 0 and v > 0.0:
        B = g.max_brake_mps2
        v_eff = v + (ego[E_A] + B) * tau
        gap_true = veh[lead, V_S] - s - g.vehicle_length_m
        need = braking_gap_m(v_eff, veh[lead, V_V], B, g.dt_s) + 0.3 * params[P_GAP]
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
    return u
