"""What the road says at a position: car following, segments, speed bounds, lane ends, signals,
stop lines and the road's height.

Car following is the IDM (Treiber, Hennecke & Helbing 2000); the route's segments, junctions
and signal timings are the arrays of :class:`envs.maps.route.RouteArrays` and
:class:`envs.kernel.layout.TripArrays`, passed under those fields' names. Positions are arc
lengths along the route (m), speeds m/s, accelerations m/s², times trip time (s).
"""

from __future__ import annotations

import math

from numba import njit

from envs.kernel.layout import INF, J_SIGNAL

STOP_MARGIN_M = 0.5  # stop this far before the line (the line is the obstacle's rear)
STOP_ZONE_M = 5.0  # standing this close to the line counts as stopped at it (m)
LANE_END_PERCEPTION_M = 200.0  # a vehicle in the left lane sees the lane's end this far ahead
LANE_END_LC_M = 150.0  # no lane change to the left this close before its end (m)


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


@njit(cache=True, _nrt=False, forceinline=True)
def road_height_m(road_z_m, s, road_dx_m):
    """Road height (m) at s (m): linear between the points of the ``road_dx_m`` (m) grid."""
    pos = s / road_dx_m
    i0 = int(pos)
    if i0 >= road_z_m.shape[0] - 1:
        i0 = road_z_m.shape[0] - 2
    fr = pos - i0
    return road_z_m[i0] * (1.0 - fr) + road_z_m[i0 + 1] * fr
