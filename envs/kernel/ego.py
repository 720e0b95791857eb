"""The ego's motion per tick: the lagged longitudinal response, the lane change, the path's
curvature and steering, its own collisions and the turn signal.

* longitudinal: s̈ = a, ȧ = (u − a)/τ with the command u held over the tick, integrated
  exactly (closed form, ``docs/model.md``); the brakes hold the car at standstill;
* lateral: minimum-jerk (quintic) lane change, lateral acceleration v²κ + ÿ, the path's
  curvature easing into the road's over CURVE_EASING_M; steering-wheel angle from a kinematic
  bicycle δ = atan(L κ_path) × steering ratio.

Units: m, m/s, m/s², s, rad; curvature 1/m.
"""

from __future__ import annotations

import math

from numba import njit

from envs.kernel.layout import (
    E_A,
    E_COLL,
    E_IN_COLL,
    E_KAPPA,
    E_LANE,
    E_LC_ACTIVE,
    E_LC_DUR,
    E_LC_T0,
    E_LC_Y0,
    E_LC_Y1,
    E_S,
    E_V,
    E_Y,
    M_STRAIGHT,
    V_JCT,
    V_LANE,
    V_S,
)
from envs.kernel.road import seg_at

CURVE_EASING_M = 4.0  # path-curvature relaxation length (m)
TURN_SIGNAL_BEFORE_M = 30.0  # the signal is on this close before a turning junction (m)
TURN_SIGNAL_AFTER_M = 15.0  # and this far after it (m)


@njit(cache=True, _nrt=False, forceinline=True)
def ego_longitudinal(ego, s, v, u, hold, dt, tau, ed):
    """One tick of the lagged longitudinal motion from s (m), v (m/s) and ``ego[E_A]`` under the
    held command u (m/s²); ``ed`` = exp(−dt/τ). ``hold``: the brakes hold the car (a stop).
    Writes the new s, v, a into ``ego``. Returns (s1 m, v1 m/s, a1 m/s², the tick's mean
    acceleration Δv/dt m/s²)."""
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
    # the wrist sees the tick's mean acceleration (exact Δv/dt): its ZOH input then errs
    # only to second order in the tick for the smooth lagged acceleration
    a_mean = (v1 - v) / dt
    ego[E_S] = s1
    ego[E_V] = v1
    ego[E_A] = a1
    return s1, v1, a1, a_mean


@njit(cache=True, _nrt=False, forceinline=True)
def ego_lateral(ego, g, seg_start_m, seg_end_m, seg_curvature_1pm, s, s1, v1, seg, t):
    """The tick from s to s1 (m) at the new speed v1 (m/s), starting at time t (s) in segment
    ``seg``: the lane change's offset (``ego[E_Y]``, ending the manoeuvre at its duration) and
    the path's curvature easing into the road's (``ego[E_KAPPA]``).
    Returns (lane-change ÿ m/s², lateral acceleration m/s², steering-wheel angle rad)."""
    ydd = 0.0
    if ego[E_LC_ACTIVE] > 0.5:
        tau_lc = (t + g.dt_s - ego[E_LC_T0]) / ego[E_LC_DUR]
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
    return ydd, a_lat, steer


@njit(cache=True, _nrt=False, forceinline=True)
def ego_collision(ego, veh, lead, veh_len):
    """The ego's own collisions, every tick: it overlaps its lead row ``lead`` (−1: none) in
    its lane; counts each start of one (``ego[E_COLL]``)."""
    if lead >= 0:
        hit = veh[lead, V_S] - ego[E_S] < veh_len and veh[lead, V_LANE] == ego[E_LANE]
        if hit and ego[E_IN_COLL] < 0.5:
            ego[E_COLL] += 1.0
            ego[E_IN_COLL] = 1.0
        elif not hit:
            ego[E_IN_COLL] = 0.0


@njit(cache=True, _nrt=False, forceinline=True)
def turn_signal(ego, veh, jct_s_m, jct_maneuver, s1):
    """1 during a lane change or within TURN_SIGNAL_BEFORE_M before / TURN_SIGNAL_AFTER_M after
    a junction where the route turns, at the ego's position s1 (m); else 0."""
    sig_on = 1.0 if ego[E_LC_ACTIVE] > 0.5 else 0.0
    jn = int(veh[0, V_JCT])
    if jn < jct_s_m.shape[0] and jct_maneuver[jn] != M_STRAIGHT:
        if jct_s_m[jn] - s1 < TURN_SIGNAL_BEFORE_M:
            sig_on = 1.0
    if (
        jn > 0
        and jct_maneuver[jn - 1] != M_STRAIGHT
        and s1 - jct_s_m[jn - 1] < TURN_SIGNAL_AFTER_M
    ):
        sig_on = 1.0
    return sig_on
