"""The comfort shield on the low-level seat, compiled: the seated controller's acceleration
command in, the closest command that keeps the infant's wrist below the wake bound out
(docs/model.md#comfort-shield).

A safety filter in the sense of model-predictive safety certification, applied to comfort:
the shield does not drive, it certifies the command it is given and changes it only when the
prediction says it would wake the infant. It runs every ``g.shield_period_s`` and whenever the
seated command changes (:func:`shield_tick`), from what any controller may see: the car's own
speed and acceleration, the Kalman filter's estimate of the wrist (never the true wrist), the
map preview and the perceived lead and stop line.

**Comfort set.** With the command u held, the wrist's longitudinal acceleration at the
prediction samples is affine in u, α_k(u) = f_k + g_k u, for every wrist model j of the
shield (:class:`envs.sim.comfort_shield.ShieldArrays`: the nominal one from the Kalman
estimate, plus the robust variant's corner models from their own wrist states), so
|α_k(u)| ≤ B (B = ``margin`` × wake threshold) is an interval of u per sample and the comfort
set is their intersection [L, H]. ``preempt_stops`` adds u ≤ U_pre: after holding u for one
period the car can still stop before a required stop line braking at the comfortable
deceleration d_c (the deceleration whose lagged step keeps the wrist at B), and so can
the point where the lead would stop braking at ``g.shield_lead_decel_mps2`` (less its
standstill gap).

The lateral axis is bounded through the speed: no faster than sqrt(B/|κ|) in a curve,
and braking to it before each curve ahead (:func:`curve_upper_bound`); the longitudinal
bound is what the lateral and vertical estimates leave of B (:func:`longitudinal_budget_mps2`).

**Hard set.** u ∈ [−max_brake, U_hard]. Braking harder never breaks a stop line, a gap or a
speed bound, so only softening a command needs a check: the shield may soften the seated
command only as far as the least braking that still stops before a required stop line, slows
to every lower speed bound ahead by its start and stops before where the lead would stop,
braking as hard as it does now or ``lead_decel`` (:func:`hard_upper_bound`), and never into
acceleration; the seated command itself always counts as hard-admissible (it may know
reasons the shield does not model). The AEB acts after the shield. The robust variant falls
back to the nominal model alone where the corner models' bound cannot be met.

**Output.** The projection of the seated command on comfort ∩ hard (least squares in one
dimension). If the two do not meet, the hard set's point nearest the comfort set; if the
wrist bound alone cannot be met, the hard-admissible command whose worst predicted
|α| is least (a convex piecewise-linear function of u: ternary search). Both count as
infeasible decisions. Why hand-written and not OSQP: the problem has one variable and closed-
form constraints, and it must run inside the 100 Hz loop without returning to Python.
"""

from __future__ import annotations

import math

from numba import njit

from envs.kernel.autopilot import STOP_TAPER_MPS
from envs.kernel.layout import (
    E_A,
    E_SH_DEC,
    E_SH_INF,
    E_SH_INT,
    E_SH_NEXT,
    E_SH_U,
    E_SH_UNOM,
    INF,
    P_ALAT,
    P_AMAX,
    P_GAP,
    P_SPEED,
)
from envs.kernel.road import STOP_MARGIN_M, segment_speed_bound

#: a command changed by more than this (m/s²) counts as an intervention
INTERVENTION_TOL_MPS2 = 1e-6
#: iterations of the bisections and of the ternary search (interval / 2^30, or × (2/3)^40)
BISECT_ITERATIONS = 30
TERNARY_ITERATIONS = 40
#: a curve's bound holds from this far before its segment starts (m): the curvature ramps in
CURVE_ENTRY_M = 5.0
#: the longitudinal axis keeps at least this share of the wrist bound, whatever the others use
LONG_BUDGET_FLOOR = 0.3
#: braking toward a curve is planned at this share of the comfortable deceleration
PLAN_FRACTION = 0.7
#: below this speed (m/s) the stop preemption rests: the autopilot's final approach tapers
PREEMPT_MIN_SPEED_MPS = STOP_TAPER_MPS


@njit(cache=True, _nrt=False)
def lag_state_after(v, a, u, h, tau):
    """(s, v, a) change of a car at speed ``v`` (m/s), acceleration ``a`` (m/s²) after ``h``
    seconds of the command ``u`` held through the first-order lag ``tau`` (exact)."""
    e = math.exp(-h / tau)
    d = a - u
    ds = v * h + 0.5 * u * h * h + d * tau * (h - tau * (1.0 - e))
    v_h = v + u * h + d * tau * (1.0 - e)
    a_h = u + d * e
    return ds, v_h, a_h


@njit(cache=True, _nrt=False)
def stop_distance_m(v, a, decel, tau):
    """Upper bound (m) on the distance a car at ``v`` (m/s), acceleration ``a`` needs to stop
    under the braking command −``decel`` held through the lag ``tau``: the speed it still
    gains before the lag has turned (at most (a + decel)·τ) then constant braking."""
    if v <= 0.0:
        return 0.0
    extra = a + decel
    v_eff = v + (extra * tau if extra > 0.0 else 0.0)
    return v_eff * v_eff / (2.0 * decel)


@njit(cache=True, _nrt=False)
def least_braking_mps2(v, a, room_m, tau, max_brake):
    """The largest held command u ∈ [−max_brake, 0) (m/s²) that stops a car at ``v``, ``a``
    within ``room_m`` (:func:`stop_distance_m`); −max_brake when even that does not."""
    if v <= 0.0:
        return 0.0
    if room_m <= 0.0 or stop_distance_m(v, a, max_brake, tau) > room_m:
        return -max_brake
    lo = 1e-3  # decelerations: lo fails (or is tiny), hi = max_brake meets the room
    hi = max_brake
    for _ in range(BISECT_ITERATIONS):
        mid = 0.5 * (lo + hi)
        if stop_distance_m(v, a, mid, tau) <= room_m:
            hi = mid
        else:
            lo = mid
    return -hi


@njit(cache=True, _nrt=False)
def hard_upper_bound(u_nom, s, v, a, params, route, seg, lead_gap, lead_v, lead_a, stop_line,
                     lookahead_m, max_brake, tau, lead_decel):
    """U_hard (m/s²): the most the shield may raise the seated command ``u_nom`` to.

    The least of: the least braking that stops before a required stop line (STOP_MARGIN_M
    before it); for every lower speed bound ahead within ``lookahead_m``, the constant
    deceleration that reaches it by its start (from the speed the lag still adds), and the
    current segment's bound (no acceleration above it); the least braking that stops the car
    before the point where the lead would stop (its standstill gap behind it), the lead
    braking as hard as it brakes now or ``lead_decel``, whichever is harder. Never above
    max(``u_nom``, 0): the shield may soften braking, never turn it into acceleration; never
    below ``u_nom``: the seated command is hard-admissible.
    """
    bound = INF
    if stop_line < INF * 0.5:
        room = stop_line - STOP_MARGIN_M - s
        u = least_braking_mps2(v, a, room, tau, max_brake)
        if u < bound:
            bound = u
    sf = params[P_SPEED]
    alat = params[P_ALAT]
    v_here = segment_speed_bound(seg, route.seg_limit_mps, route.seg_curvature_1pm, sf, alat)
    if v >= v_here:
        u = (v_here - v) / tau
        if u < bound:
            bound = u
    v_p = v + (a * tau if a > 0.0 else 0.0)
    seg_start = route.seg_start_m
    k = seg + 1
    while k < seg_start.shape[0] and seg_start[k] < s + lookahead_m:
        vb = segment_speed_bound(k, route.seg_limit_mps, route.seg_curvature_1pm, sf, alat)
        if vb < v_p:
            room = seg_start[k] - s
            u = -(v_p * v_p - vb * vb) / (2.0 * max(room, 0.5))
            if u < bound:
                bound = u
        k += 1
    if lead_gap < INF * 0.5:
        b_lead = -lead_a if -lead_a > lead_decel else lead_decel
        room = lead_gap - params[P_GAP] + lead_v * lead_v / (2.0 * b_lead)
        u = least_braking_mps2(v, a, room, tau, max_brake)
        if u < bound:
            bound = u
    cap = u_nom if u_nom > 0.0 else 0.0
    if bound > cap:
        bound = cap
    amax = params[P_AMAX]
    if bound > amax:
        bound = amax
    return bound if bound > u_nom else u_nom


@njit(cache=True, _nrt=False)
def curve_upper_bound(s, v, a, route, seg, lookahead_m, bound_lat, decel, tau):
    """U_curve (m/s²): the comfort bound of the lateral axis, through the speed. In a curve of
    curvature κ the wrist's lateral acceleration is about v²|κ|, so the comfortable curve
    speed is v_c = sqrt(``bound_lat``/|κ|): no acceleration above it in the current segment
    ((v_c − v)/τ), and for every curve ahead within ``lookahead_m`` no acceleration above the
    speed from which braking at PLAN_FRACTION × ``decel`` (the comfortable deceleration)
    meets v_c CURVE_ENTRY_M before it starts (the curvature ramps in)."""
    bound = INF
    seg_start = route.seg_start_m
    kappa = route.seg_curvature_1pm
    k_here = abs(kappa[seg])
    if k_here > 1e-6:
        u = (math.sqrt(bound_lat / k_here) - v) / tau
        if u < bound:
            bound = u
    v_p = v + (a * tau if a > 0.0 else 0.0)
    d2 = 2.0 * PLAN_FRACTION * decel
    k = seg + 1
    while k < seg_start.shape[0] and seg_start[k] < s + lookahead_m:
        kk = abs(kappa[k])
        if kk > 1e-6:
            vc = math.sqrt(bound_lat / kk)
            if vc < v_p:
                room = seg_start[k] - CURVE_ENTRY_M - s
                v_allow = math.sqrt(vc * vc + d2 * room) if room > 0.0 else vc
                u = (v_allow - v_p) / tau
                if u < bound:
                    bound = u
        k += 1
    return bound


@njit(cache=True, _nrt=False)
def longitudinal_budget_mps2(kf_x, g):
    """The wrist bound left to the longitudinal axis (m/s²): sqrt(B² − α_y² − α_z²) with the
    other axes' accelerations from the Kalman estimate (the wake test is on the magnitude),
    at least LONG_BUDGET_FLOOR × B."""
    b = g.shield_bound_mps2
    cx = g.shield_wrist_cx
    cv = g.shield_wrist_cv
    other = 0.0
    for ax in range(1, 3):
        al = cx * kf_x[ax, 0] + cv * kf_x[ax, 1]
        other += al * al
    rest = b * b - other
    floor = LONG_BUDGET_FLOOR * b
    return math.sqrt(rest) if rest > floor * floor else floor


@njit(cache=True, _nrt=False, inline="always")
def _model_state(j, kf_x, shield_x):
    """Wrist model j's [x_w, ẋ_w]: the Kalman estimate for the nominal model 0, the corner
    model's own state for j ≥ 1."""
    if j == 0:
        return kf_x[0, 0], kf_x[0, 1]
    return shield_x[j, 0], shield_x[j, 1]


@njit(cache=True, _nrt=False)
def comfort_interval(a, kf_x, shield_x, rows, bound, n_models):
    """[L, H] (m/s²) of held commands u with |α_k(u)| ≤ ``bound`` at every prediction sample
    of the first ``n_models`` wrist models, and whether some sample is out of bound whatever
    u (``False``: the interval is empty by a constant row). Model 0 starts from the Kalman estimate
    ``kf_x[0]``, model j ≥ 1 from ``shield_x[j]``; ``rows[j, k]`` = (coefficients of a,
    x_w, ẋ_w, u)."""
    lo = -INF
    hi = INF
    ok = True
    for j in range(n_models):
        xw, vw = _model_state(j, kf_x, shield_x)
        for k in range(rows.shape[1]):
            f = rows[j, k, 0] * a + rows[j, k, 1] * xw + rows[j, k, 2] * vw
            gk = rows[j, k, 3]
            if gk > 1e-12:
                lk = (-bound - f) / gk
                hk = (bound - f) / gk
            elif gk < -1e-12:
                lk = (bound - f) / gk
                hk = (-bound - f) / gk
            else:
                if abs(f) > bound:
                    ok = False
                continue
            if lk > lo:
                lo = lk
            if hk < hi:
                hi = hk
    return lo, hi, ok


@njit(cache=True, _nrt=False)
def worst_wrist_mps2(u, a, kf_x, shield_x, rows, n_models):
    """max over the first ``n_models`` models and the samples of |α_k(u)| (m/s²) under the
    held command ``u``."""
    worst = 0.0
    for j in range(n_models):
        xw, vw = _model_state(j, kf_x, shield_x)
        for k in range(rows.shape[1]):
            f = rows[j, k, 0] * a + rows[j, k, 1] * xw + rows[j, k, 2] * vw + rows[j, k, 3] * u
            if abs(f) > worst:
                worst = abs(f)
    return worst


@njit(cache=True, _nrt=False)
def least_violation_command(lo, hi, a, kf_x, shield_x, rows, n_models):
    """The command in [lo, hi] whose worst predicted |α| is least (ternary search: the
    worst |α| is convex in u)."""
    for _ in range(TERNARY_ITERATIONS):
        m1 = lo + (hi - lo) / 3.0
        m2 = hi - (hi - lo) / 3.0
        if worst_wrist_mps2(m1, a, kf_x, shield_x, rows, n_models) <= worst_wrist_mps2(
            m2, a, kf_x, shield_x, rows, n_models
        ):
            hi = m2
        else:
            lo = m1
    return 0.5 * (lo + hi)


@njit(cache=True, _nrt=False)
def preempt_upper_bound(s, v, a, stop_line, period_s, tau, comfort_decel, max_brake, u_nom):
    """U_pre (m/s²): the largest command ≤ ``u_nom`` after which, held for ``period_s``, a
    required stop line can still be met braking at ``comfort_decel``; INF without a stop
    line or below PREEMPT_MIN_SPEED_MPS (the final approach is the hard bound's), −max_brake
    when even braking as hard as allowed for the period does not make it."""
    if stop_line >= INF * 0.5 or v < PREEMPT_MIN_SPEED_MPS:
        return INF
    # the autopilot's final approach below STOP_TAPER_MPS brakes as v²/x: to start it at no
    # more than comfort_decel it needs STOP_TAPER_MPS²/comfort_decel, of which braking to
    # zero would take half
    room = (stop_line - STOP_MARGIN_M - s
            - STOP_TAPER_MPS * STOP_TAPER_MPS / (2.0 * comfort_decel))
    if _stops_in(u_nom, v, a, room, period_s, tau, comfort_decel):
        return INF
    lo = -max_brake
    if not _stops_in(lo, v, a, room, period_s, tau, comfort_decel):
        return -max_brake
    hi = u_nom
    for _ in range(BISECT_ITERATIONS):
        mid = 0.5 * (lo + hi)
        if _stops_in(mid, v, a, room, period_s, tau, comfort_decel):
            lo = mid
        else:
            hi = mid
    return lo


@njit(cache=True, _nrt=False)
def _stops_in(u, v, a, room_m, period_s, tau, comfort_decel):
    """Whether, after ``u`` held for ``period_s``, braking at ``comfort_decel`` stops the car
    within ``room_m``."""
    ds, v_h, a_h = lag_state_after(v, a, u, period_s, tau)
    return ds + stop_distance_m(v_h, a_h, comfort_decel, tau) <= room_m


@njit(cache=True, _nrt=False)
def comfort_upper_bound(s, v, a, g, params, route, seg, lead_gap, lead_v, stop_line, u_nom):
    """The comfort set's upper bounds besides the wrist's: the curves ahead
    (:func:`curve_upper_bound`) and, with ``g.shield_preempt``, braking early enough for a
    comfortable stop at a required stop line or where the lead would stop
    (:func:`preempt_upper_bound`; −max_brake when even braking as hard as allowed is too
    late)."""
    tau = g.actuator_lag_s
    bound = curve_upper_bound(s, v, a, route, seg, g.lookahead_m, g.shield_bound_mps2,
                              g.shield_comfort_decel_mps2, tau)
    if g.shield_preempt > 0.5:
        stop_at = stop_line
        if lead_gap < INF * 0.5:  # where the lead would stop, braking at lead_decel
            lead_stop = (s + lead_gap - params[P_GAP] + STOP_MARGIN_M
                         + lead_v * lead_v / (2.0 * g.shield_lead_decel_mps2))
            if lead_stop < stop_at:
                stop_at = lead_stop
        u_pre = preempt_upper_bound(s, v, a, stop_at, g.shield_period_s, tau,
                                    g.shield_comfort_decel_mps2, g.max_brake_mps2, u_nom)
        if u_pre < bound:
            bound = u_pre
    return bound


@njit(cache=True, _nrt=False)
def shield_command(ego, kf_x, shield_x, rows, g, params, route, u_nom, s, v, seg, lead_gap,
                   lead_v, lead_a, stop_line):
    """One shield decision: the command (m/s²) that replaces ``u_nom`` (see the module
    docstring); counts the decision, an intervention and an infeasible decision in ``ego``.

    The comfort set is [L, H] of the wrist bound with H lowered to the other comfort bounds
    (:func:`comfort_upper_bound`) but never below L: where they ask for more braking than the
    wrist allows, the shield brakes as hard as the wrist allows."""
    a = ego[E_A]
    tau = g.actuator_lag_s
    max_brake = g.max_brake_mps2
    budget = longitudinal_budget_mps2(kf_x, g)
    u_hard = hard_upper_bound(u_nom, s, v, a, params, route, seg, lead_gap, lead_v, lead_a,
                              stop_line, g.lookahead_m, max_brake, tau, g.shield_lead_decel_mps2)
    n_models = rows.shape[0]
    lo_c, hi_c, ok = comfort_interval(a, kf_x, shield_x, rows, budget, n_models)
    if n_models > 1 and not (ok and lo_c <= hi_c and lo_c <= u_hard):
        # the robust set cannot be met within the hard set: bound the nominal model alone
        n_models = 1
        lo_c, hi_c, ok = comfort_interval(a, kf_x, shield_x, rows, budget, 1)
    u_other = comfort_upper_bound(s, v, a, g, params, route, seg, lead_gap, lead_v, stop_line,
                                  u_nom)
    infeasible = False
    if ok and lo_c <= hi_c:
        if u_other < hi_c:
            hi_c = u_other if u_other >= lo_c else lo_c
        lo = max(lo_c, -max_brake)
        hi = min(hi_c, u_hard)
        if lo <= hi:
            u = min(max(u_nom, lo), hi)
        else:  # comfort and hard do not meet: the hard set's point nearest comfort
            infeasible = True
            u = u_hard if u_hard < lo else -max_brake
    else:  # no command meets the wrist bound: the least violation the hard set allows,
        # braking earlier where the other comfort bounds ask for it
        infeasible = True
        u = least_violation_command(-max_brake, u_hard, a, kf_x, shield_x, rows, n_models)
        if -max_brake < u_other < u:  # a comfortable stop still within reach
            u = u_other
    ego[E_SH_DEC] += 1.0
    if abs(u - u_nom) > INTERVENTION_TOL_MPS2:
        ego[E_SH_INT] += 1.0
    if infeasible:
        ego[E_SH_INF] += 1.0
    return u


@njit(cache=True, _nrt=False, forceinline=True)
def shield_tick(ego, kf_x, shield_x, rows, g, params, route, u, t, s, v, seg, lead_gap, lead_v,
                lead_a, stop_line):
    """The shield's part of a tick: a decision every ``g.shield_period_s`` and whenever the
    seated command ``u`` changes, else the last decision's command held."""
    if t >= ego[E_SH_NEXT] - 1e-9 or u != ego[E_SH_UNOM]:
        ego[E_SH_UNOM] = u
        ego[E_SH_U] = shield_command(ego, kf_x, shield_x, rows, g, params, route, u, s, v, seg,
                                     lead_gap, lead_v, lead_a, stop_line)
        ego[E_SH_NEXT] = t + g.shield_period_s
    return ego[E_SH_U]


@njit(cache=True, _nrt=False, forceinline=True)
def shield_bank_tick(shield_x, bank_a, bank_b, a_car):
    """Advance the robust variant's corner wrist models (j ≥ 1) one tick under the car's
    acceleration ``a_car`` (m/s², exact ZOH per model)."""
    for j in range(1, shield_x.shape[0]):
        x0 = shield_x[j, 0]
        x1 = shield_x[j, 1]
        shield_x[j, 0] = bank_a[j, 0, 0] * x0 + bank_a[j, 0, 1] * x1 + bank_b[j, 0] * a_car
        shield_x[j, 1] = bank_a[j, 1, 0] * x0 + bank_a[j, 1, 1] * x1 + bank_b[j, 1] * a_car
