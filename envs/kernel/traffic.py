"""Other vehicles per tick: neighbours, IDM accelerations, MOBIL lane changes, spawning and the
window around the ego, junction dwell, collisions.

Traffic follows the IDM (Treiber, Hennecke & Helbing 2000) with stop lines, curves ahead and
lane ends as obstacles, changes lanes by MOBIL (Kesting, Treiber & Helbing 2007) and moves by
a ballistic update every tick with its acceleration held between traffic ticks (every
floor(TRAFFIC_DECISION_S / dt) ticks). Vehicles are the rows of ``veh`` (columns ``V_*``; row 0
mirrors the ego), ``order`` lists the active ones by position and ``rank`` is each one's place
in it (:func:`rebuild_order`). Units: m, m/s, m/s², s.
"""

from __future__ import annotations

from numba import njit

from envs.kernel.layout import (
    E_A,
    E_COLL,
    E_LANE,
    E_NEXT_SPAWN,
    E_S,
    E_TR_COLL,
    E_V,
    INF,
    R_TRAFFIC,
    V_A,
    V_ACTIVE,
    V_AMAX,
    V_B,
    V_CLEARED,
    V_IN_COLL,
    V_JCT,
    V_LANE,
    V_NEXT_LC,
    V_S,
    V_S0,
    V_SEG,
    V_T,
    V_V,
    V_V0F,
    V_WAIT,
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

TRAFFIC_DECISION_S = 0.1  # traffic decides every floor(0.1 s / dt) ticks (at most 0.1 s)
SAFE_MARGIN_M = 1.0  # bumper gap kept beyond the braking-distance difference (m)
TRAFFIC_REACTION_S = 0.1  # longest that traffic holds a command (TRAFFIC_DECISION_S)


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
    """The next vehicle ahead of vehicle i in ``lane`` (−1: none)."""
    r = rank[i]
    for q in range(r + 1, n_active):
        k = order[q]
        if veh[k, V_LANE] == lane:
            return k
    return -1


@njit(cache=True, _nrt=False)
def follower_of(veh, order, rank, i, lane):
    """The next vehicle behind vehicle i in ``lane`` (−1: none)."""
    r = rank[i]
    for q in range(r - 1, -1, -1):
        k = order[q]
        if veh[k, V_LANE] == lane:
            return k
    return -1


@njit(cache=True, _nrt=False)
def gap_between(veh, follower, leader, veh_len):
    """Bumper-to-bumper gap (m) from ``follower`` to ``leader`` (INF if either is −1)."""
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


@njit(cache=True, _nrt=False)
def count_active(veh):
    """Active traffic vehicles (row 0, the ego, not counted)."""
    n = 0
    for k in range(1, veh.shape[0]):
        if veh[k, V_ACTIVE] > 0.5:
            n += 1
    return n


@njit(cache=True, _nrt=False)
def rebuild_order(veh, order, rank):
    """``order``/``rank`` of the active vehicles anew; returns how many are active."""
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
def traffic_bookkeeping(state, n_active, g, t, dt_tr, route, trip):
    """At traffic ticks (``dt_tr`` s apart): segments, junction dwell and turning off, order,
    MOBIL, collisions. Returns the number of active vehicles."""
    veh = state.veh
    ego = state.ego
    rng = state.rng
    order = state.order
    rank = state.rank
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


@njit(cache=True, _nrt=False)
def traffic_window_step(state, g, route, trip, s, t):
    """The traffic window every 0.5 s (the next at ``ego[E_NEXT_SPAWN]``, called then): vehicles
    behind the window around the ego at s (m) or past the route's end leave, and one may spawn
    (:func:`try_spawn`). Returns the number of active vehicles."""
    ego = state.ego
    veh = state.veh
    ego[E_NEXT_SPAWN] = t + 0.5
    for k in range(1, veh.shape[0]):
        if veh[k, V_ACTIVE] > 0.5:
            if veh[k, V_S] < s - g.window_behind_m or veh[k, V_S] > route.length_m:
                veh[k, V_ACTIVE] = 0.0
    if count_active(veh) < g.target_vehicles:
        try_spawn(veh, g, state.rng, route, trip.drivers, s, t)
    return rebuild_order(veh, state.order, state.rank)


@njit(cache=True, _nrt=False, forceinline=True)
def traffic_motion_step(state, n_active, g, route, trip, t, traffic_tick):
    """One tick of traffic after the ego moved: row 0 takes the ego's new state; at a traffic
    tick every vehicle's acceleration (:func:`traffic_accel`, from the state at time t, s);
    then every vehicle's ballistic update with its acceleration held (no reversing), and the
    ego's junction dwell (:func:`advance_junction`)."""
    ego = state.ego
    veh = state.veh
    order = state.order
    dt = g.dt_s
    s1 = ego[E_S]
    v1 = ego[E_V]
    veh[0, V_S] = s1
    veh[0, V_V] = v1
    veh[0, V_A] = ego[E_A]
    veh[0, V_LANE] = ego[E_LANE]
    if traffic_tick:
        for q in range(n_active):
            k = order[q]
            if k != 0:
                veh[k, V_A] = traffic_accel(veh, k, order, state.rank, n_active, g, t, route, trip)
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
    advance_junction(veh, 0, s1, v1, dt, route.jct_s_m, trip.dwell_s)
