"""One MPC step's numbers, computed from a :class:`envs.vehicle.longitudinal.LongitudinalContext`.

Both MPCs solve the same problem; only how they treat the position-dependent speed bound and
the lateral axis differs. :class:`StepProblem` holds what both use; its :attr:`linear`
(:class:`LinearRows`, ``mpc-osqp``: the envelopes linearised along the previous plan) and
:attr:`nonlinear` (:class:`NonlinearPreview`, ``mpc-casadi``: the lateral wrist and the
curvature preview) parts what one solver uses. Positions inside the problem are relative to
the ego's current position (m), times relative to now (s), so the solvers see well-scaled
numbers.

Speed bound profile (``docs/model.md``, cruise autopilot): on each preview segment
b_i = min(posted limit × speed_factor, sqrt(curve_lat_accel / |κ_i|)). The MPCs bound the
speed by *braking envelopes* of that profile,

    v_env(s; d) = min( b_i for the segment containing s,
                       sqrt(b_j² + 2 d (start_j − s)) for segments j ahead,
                       sqrt(2 d (p − s) + v_c²) toward the stop point p ahead ),

(each bound held from 2 m before its segment to 5 m past it, :func:`extend_segments`), twice:

* the **limit envelope**, d = ``max_decel_mps2``, without the stop point (a stop line has its
  own hard row) — a hard constraint: inside a segment it is b_i itself, so keeping it keeps
  the limit profile; where the car cannot keep it even braking as hard as allowed (a level
  change that lowers the bound under the car, a limit that appears too close), the bound is
  relaxed to exactly what braking as hard as allowed achieves (:func:`greedy_braking`), so
  the QP stays feasible and the violation is the least possible;
* the **comfort envelope**, d = the level's ``comfort_decel_mps2`` — soft (L1 + L2 slack): it
  brakes early enough for curves, limits and stop lines beyond the horizon, and the ETA
  pressure of a high level may trade it for a later, harder braking.

The gap to the lead is hard in the same relaxed way ("soft only if infeasible"); a stop line
is hard without relaxation — when braking as hard as allowed cannot stop before it, the step
is infeasible and the controller falls back (:mod:`controllers.mpc.base`).

ETA requirement: for each next checkpoint i with remaining distance D_i and remaining time
T_i, the position at the horizon end T_H must be at least s + D_i · min(1, T_H / T_i) —
the distance the constant average speed D_i/T_i covers in T_H, or the checkpoint itself when
it is due inside the horizon or already late; the most demanding checkpoint counts. It is
capped at the position the comfort envelope, the acceleration bound, the stop bound and the
lead allow, so the slack measures lateness the controller could avoid and its pull stays
bounded.

Lead vehicle: its rear is predicted at constant speed (braking to standstill instead when it
is braking now, which is never less conservative).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from numba import njit

from controllers.mpc.model import NX, A, LinearModel, S, V, rollout_into
from controllers.mpc.options import MpcOptions
from envs.vehicle.longitudinal import LongitudinalContext

#: a stopped car may creep this far (m) past the stop bound it already sits on
STOP_CREEP_M = 0.01
#: crawl speed (m/s) the comfort envelope's braking curve toward a stop point ends at, see
#: :func:`speed_envelope` (the stop line's hard row makes the final stop)
STOP_CRAWL_SPEED_MPS = 1.0
#: width (m) over which that curve's end at the stop point is smoothed
STOP_SMOOTH_M = 0.5
#: a segment's bound holds this far past its end (m): about a car length
RELEASE_LOOKBACK_M = 5.0
#: ... and from this far before its start (m): one control period's travel at 20 m/s, so
#: the sample before a lower bound already keeps it (bounds are imposed at sample instants)
ENTRY_LOOKAHEAD_M = 2.0
#: numbers above this are "no bound" for the solvers
BIG = 1e9
#: margin (m/s or m) a relaxed hard bound keeps above what hard braking achieves
RELAX_TOL = 1e-3
#: standstill hold: a car this slow (m/s) and this little accelerating (m/s²) with at most
#: this much room (m) to its stop bound or a standing lead over the whole horizon is held
#: (see :attr:`StepProblem.pinned`)
PIN_SPEED_MPS = 0.1
PIN_ACCEL_MPS2 = 0.2
PIN_ROOM_M = 1.0
#: rows within this (m/s or m) of being reachable stay on; positions checked for the minimum
#: of an envelope over the reachable range
ACTIVITY_MARGIN = 0.05
ACTIVITY_GRID = 33
#: ``blocking="graded"``: this many single periods first (the first second of the plan that
#: the next decisions act on), then blocks growing by :data:`BLOCK_GROWTH` per block
FINE_STEPS = 5
BLOCK_GROWTH = 1.3
BlockingName = Literal["graded", "full"]


def input_blocks(n: int, blocking: str) -> np.ndarray:
    """Block lengths L_1..L_M (periods, sum n): ``"full"`` all 1; ``"graded"``
    :data:`FINE_STEPS` ones, then lengths 2, 2.6, 3.4 … (rounded; ×:data:`BLOCK_GROWTH`),
    the last block taking the rest if less than half a block would be left."""
    if blocking == "full":
        return np.ones(n, dtype=np.int64)
    if blocking != "graded":
        raise ValueError(f"blocking = {blocking!r}: allowed one of ('graded', 'full')")
    out = [1] * min(FINE_STEPS, n)
    rest = n - len(out)
    length = 2.0
    while rest > 0:
        b = min(max(int(round(length)), 1), rest)
        if rest - b < 0.5 * b * BLOCK_GROWTH:
            b = rest
        out.append(b)
        rest -= b
        length *= BLOCK_GROWTH
    return np.asarray(out, dtype=np.int64)


def segment_speed_bounds_mps(ctx: LongitudinalContext) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(start_m, end_m, bound_mps) of the preview segments: limit × factor and curve speed."""
    start = np.asarray(ctx.seg_start_m, dtype=np.float64)
    end = np.asarray(ctx.seg_end_m, dtype=np.float64)
    limit = np.asarray(ctx.seg_limit_mps, dtype=np.float64) * ctx.params.speed_factor
    kappa = np.abs(np.asarray(ctx.seg_curvature_1pm, dtype=np.float64))
    with np.errstate(divide="ignore"):
        curve = np.where(
            kappa > 1e-9,
            np.sqrt(ctx.params.curve_lat_accel_mps2 / np.maximum(kappa, 1e-12)),
            np.inf,
        )
    return start, end, np.minimum(limit, curve)


def softplus_m(x_m: np.ndarray) -> np.ndarray:
    """max(x, 0) smoothed over :data:`STOP_SMOOTH_M` (m): w·log(1 + e^{x/w}), stable form."""
    w = STOP_SMOOTH_M
    return np.maximum(x_m, 0.0) + w * np.log1p(np.exp(-np.abs(x_m) / w))


def speed_envelope(
    s_m: np.ndarray,
    start_m: np.ndarray,
    end_m: np.ndarray,
    bound_mps: np.ndarray,
    stop_point_m: float,
    decel_mps2: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Braking envelope v_env(s) (m/s) and its slope dv_env/ds (1/s) at positions ``s_m``.

    Segments are [start, end) with their bounds (see :func:`extend_segments` for the lookahead,
    lookback and the open ends); ``stop_point_m`` is the nearest stop point (+inf if none).
    Braking curves toward a lower bound ahead are sqrt(b² + 2 d (start − s)); toward the stop
    point sqrt(2 d sp(p − s) + v_c²) with v_c = :data:`STOP_CRAWL_SPEED_MPS` and sp the
    :func:`softplus_m`: it brakes at d down to a crawl and leaves the final stop to the stop
    line's own hard row, so it stays smooth and gently sloped where the car stops (a curve
    that ends at 0 with an unbounded slope makes an active-set QP solver cycle there).
    """
    q = np.ascontiguousarray(s_m, dtype=np.float64).reshape(-1)
    v_env = np.empty(q.shape[0])
    slope = np.empty(q.shape[0])
    _envelope_into(
        q,
        np.ascontiguousarray(start_m, dtype=np.float64),
        np.ascontiguousarray(end_m, dtype=np.float64),
        np.ascontiguousarray(bound_mps, dtype=np.float64),
        float(stop_point_m),
        float(decel_mps2),
        v_env,
        slope,
    )
    return v_env, slope


@njit(cache=True)
def _envelope_into(
    q: np.ndarray,
    start: np.ndarray,
    end: np.ndarray,
    bound: np.ndarray,
    stop_point: float,
    decel: float,
    v_out: np.ndarray,
    g_out: np.ndarray,
) -> None:
    """:func:`speed_envelope` compiled: per position the least of the segment bound it lies
    in, the braking curves toward the finite bounds ahead and toward the stop point (the
    first least in that order, as ``argmin``), and that part's slope (0 where unbounded)."""
    d2 = 2.0 * decel
    vc = STOP_CRAWL_SPEED_MPS
    w = STOP_SMOOTH_M
    has_stop = np.isfinite(stop_point)
    for m in range(q.shape[0]):
        qm = q[m]
        best = np.inf
        g = 0.0
        for k in range(bound.shape[0]):  # inside a segment
            if qm >= start[k] and qm < end[k] and bound[k] < best:
                best = bound[k]
                g = 0.0
        for k in range(bound.shape[0]):  # braking toward a finite bound ahead
            # (a curve is never below its own bound, sqrt(b² + y) ≥ b exactly in IEEE
            # arithmetic: a bound not below the best cannot win and is skipped)
            if start[k] > qm and bound[k] < best and np.isfinite(bound[k]):
                root = np.sqrt(bound[k] * bound[k] + d2 * max(start[k] - qm, 0.0))
                if root < best:
                    best = root
                    g = -decel / max(root, 1e-9)
        if has_stop:
            x = stop_point - qm
            # the smoothed curve is never below its unsmoothed form (monotone rounding):
            # skip the transcendental functions where that form cannot win
            if np.sqrt(d2 * max(x, 0.0) + vc * vc) >= best:
                v_out[m] = best
                g_out[m] = g if np.isfinite(best) else 0.0
                continue
            sp = max(x, 0.0) + w * np.log1p(np.exp(-abs(x) / w))
            root_s = np.sqrt(d2 * sp + vc * vc)
            if root_s < best:
                best = root_s
                g = -decel * 0.5 * (1.0 + np.tanh(0.5 * x / w)) / root_s
        v_out[m] = best
        g_out[m] = g if np.isfinite(best) else 0.0


def extend_segments(
    start_m: np.ndarray, end_m: np.ndarray, bound_mps: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Segment intervals as the envelope uses them: each bound holds from
    :data:`ENTRY_LOOKAHEAD_M` before its start until the car's rear has left the segment
    (:data:`RELEASE_LOOKBACK_M` past its end, which also covers the position error of the
    linearisation at a step up); the first segment extends backwards and the last (farthest)
    forwards without end."""
    start = start_m - ENTRY_LOOKAHEAD_M
    end = end_m + RELEASE_LOOKBACK_M
    if start.size:
        start[np.argmin(start_m)] = -np.inf
        end[np.argmax(end_m)] = np.inf
    return start, end


def curvature_profile(
    s_m: np.ndarray,
    start_m: np.ndarray,
    end_m: np.ndarray,
    kappa_1pm: np.ndarray,
    transition_m: float = 10.0,
) -> np.ndarray:
    """Signed curvature (1/m) with each segment's step smoothed into a linear ramp of
    ``transition_m`` centred on its ends (a clothoid's linear curvature change).

    The preview gives piecewise-constant curvature; a step in κ(s) makes v²κ(s) jump where the
    predicted position crosses it, which a Newton-type solver cannot see coming. The ramp
    keeps the same integral of κ over s.
    """
    q = np.asarray(s_m, dtype=np.float64)[:, None]
    up = np.clip((q - start_m) / transition_m + 0.5, 0.0, 1.0)
    down = np.clip((q - end_m) / transition_m + 0.5, 0.0, 1.0)
    return ((up - down) * kappa_1pm).sum(axis=1)


def lead_positions_m(ctx: LongitudinalContext, times_s: np.ndarray) -> np.ndarray:
    """Lead's rear relative to the ego's current front (m) at ``times_s``; +inf with no lead."""
    if not np.isfinite(ctx.lead_gap_m):
        return np.full(times_s.shape, np.inf)
    v_l = max(float(ctx.lead_speed_mps), 0.0)
    a_l = min(float(ctx.lead_accel_mps2), 0.0)
    if a_l < 0.0:
        t_stop = v_l / -a_l
        t = np.minimum(times_s, t_stop)
        return ctx.lead_gap_m + v_l * t + 0.5 * a_l * t**2
    return ctx.lead_gap_m + v_l * times_s


def eta_required_position_m(ctx: LongitudinalContext, horizon_s: float) -> float:
    """Absolute position the horizon end must reach to keep the next ETAs (−inf if none)."""
    dist = np.asarray(ctx.checkpoint_s_m, dtype=np.float64) - ctx.position_m
    t_rem = np.asarray(ctx.checkpoint_eta_s, dtype=np.float64) - ctx.time_s
    valid = dist > 0.0
    if not np.any(valid):
        return -np.inf
    frac = np.minimum(1.0, horizon_s / np.maximum(t_rem[valid], 1e-6))
    return float(ctx.position_m + np.max(dist[valid] * frac))


class LinearRows(NamedTuple):
    """``mpc-osqp``'s part: both envelopes linearised at the previous plan's shifted
    positions ŝ_k, and braking as hard as allowed (to relax the limit rows). Shapes (N,).
    A NamedTuple of arrays, so the compiled step of :mod:`controllers.mpc.osqp_mpc` takes it
    as it is."""

    s_lin: np.ndarray  # linearisation positions of k = 1..N (relative m)
    env_v: np.ndarray  # comfort envelope at s_lin (m/s)
    env_slope: np.ndarray  # its slope (1/s)
    lim_v: np.ndarray  # limit envelope at s_lin (m/s)
    lim_slope: np.ndarray  # its slope (1/s)
    s_greedy: np.ndarray  # braking as hard as allowed: positions (relative m)
    v_greedy: np.ndarray  # ... and speeds (m/s)


@dataclass
class NonlinearPreview:
    """``mpc-casadi``'s part: the lateral wrist, the limit rows' relaxation at the predicted
    positions, and the preview's curvature (:func:`curvature_profile`)."""

    lat0: np.ndarray  # lateral wrist [x_w, ẋ_w] now
    lim_relax: np.ndarray  # (N,) v_k − v_lim(s_k) ≤ lim_relax_k (≥ 0)
    seg_kappa: np.ndarray  # signed curvature (1/m) of the segments as given
    kappa_start: np.ndarray  # relative, as given (no lookback)
    kappa_end: np.ndarray
    curve_transition_m: float


@dataclass
class StepProblem:
    """Numbers of one MPC step (relative positions, SI units). See the module docstring."""

    time_s: float
    position_m: float  # absolute position the relative coordinates start from
    n: int
    dt_s: float
    model: LinearModel
    x0: np.ndarray  # [0, v, a, x_w, ẋ_w] (lon axis)
    level: float
    weights: dict[str, float]
    u_lo: float  # command bounds (m/s²), widened so the jerk bound stays feasible
    u_hi: float
    du_max: float  # jerk bound × lag: |u − a| ≤ du_max (m/s²)
    headway_s: float
    lead_gap_m: float  # now (m); inf with no lead
    standstill_gap_m: float
    lead_speed_mps: float
    gap_rhs: np.ndarray  # (N,) s_k + T_h v_k ≤ gap_rhs_k (relative m, relaxed); BIG: no lead
    stop_rel: float  # s_k ≤ stop_rel (hard; +BIG with no stop line)
    s_req_rel: float  # s_N + σ ≥ s_req_rel (−BIG with no checkpoint ahead)
    v_ref: float  # terminal reference speed (m/s)
    wake_bound: float  # |wrist accel| ≤ wake_bound (m/s²), soft
    seg_start: np.ndarray  # relative, extended (:func:`extend_segments`)
    seg_end: np.ndarray
    seg_bound: np.ndarray
    stop_point: float  # relative nearest stop point (stop line − margin); inf if none
    decel_mps2: float  # comfort envelope's deceleration
    decel_limit_mps2: float  # limit envelope's deceleration
    feasible: bool  # the stop line can be kept (braking as hard as allowed, speed clamped)
    limit_on: np.ndarray  # (N,) bool: rows that can bind (others get infinite bounds)
    comfort_on: np.ndarray
    stop_on: np.ndarray
    vmin_on: np.ndarray
    #: standstill with at most PIN_ROOM_M to go before a stop bound or a standing lead over
    #: the whole horizon: the only plan is to stay, and its QP is degenerate (every position
    #: row active at once), so the controllers hold instead of solving
    pinned: bool
    linear: LinearRows
    nonlinear: NonlinearPreview


def greedy_braking(
    model: LinearModel, x0: np.ndarray, n: int, u_lo: float, du_max: float
) -> np.ndarray:
    """States x_1..x_N (N, 5) when braking as hard as allowed at every step.

    u_k = max(u_lo, a_k − du_max): positions, speeds and accelerations are increasing in every
    past command, and the jerk bound's lower limit rises with the acceleration, so this is
    the least s, v and a reachable at every step (no speed clamp: the prediction model's).
    """
    out = np.empty((n + 1, NX))
    _greedy_into(model.a_d, model.b_d, np.asarray(x0, dtype=np.float64), n, u_lo, du_max, out)
    return out[1:]


@njit(cache=True)
def _greedy_into(
    a_d: np.ndarray, b_d: np.ndarray, x0: np.ndarray, n: int, u_lo: float, du_max: float,
    out: np.ndarray,
) -> None:
    """:func:`greedy_braking`'s commands and rollout, compiled, into ``out`` (N+1, 5)."""
    e = a_d[A, A]
    a = x0[A]
    u = np.empty(n)
    for k in range(n):
        u[k] = max(u_lo, a - du_max)
        a = e * a + (1.0 - e) * u[k]
    rollout_into(a_d, b_d, x0, u, out)


def limit_row_rhs(
    lim_v: np.ndarray,
    slope: np.ndarray,
    s_lin: np.ndarray,
    s_greedy: np.ndarray,
    v_greedy: np.ndarray,
) -> np.ndarray:
    """Right-hand side of the linearised limit rows v_k − h_k s_k ≤ rhs_k for slopes h_k:
    the tangent through (ŝ_k, v_lim(ŝ_k)), relaxed to what hard braking achieves."""
    return np.maximum(lim_v - slope * s_lin, v_greedy - slope * s_greedy + RELAX_TOL)


#: weights by (overrides, level): a level is set per section, so a trip sees a handful
_WEIGHTS_CACHE: dict[tuple, dict[str, float]] = {}


#: the last options object seen and its overrides' key (options are frozen)
_LAST_OPTIONS: list = [None, ()]


def _weights_cached(options: MpcOptions, level: float) -> dict[str, float]:
    """``options.weights_at(level)`` (a fresh dict), memoised."""
    last = _LAST_OPTIONS
    if last[0] is not options:
        last[0], last[1] = options, tuple(sorted(options.weights.items()))
    key = (last[1], level)
    w = _WEIGHTS_CACHE.get(key)
    if w is None:
        if len(_WEIGHTS_CACHE) > 4096:
            _WEIGHTS_CACHE.clear()
        w = _WEIGHTS_CACHE[key] = options.weights_at(level)
    return dict(w)


def build_step_problem(
    ctx: LongitudinalContext,
    options: MpcOptions,
    model: LinearModel,
    s_lin_abs: np.ndarray | None,
) -> StepProblem:
    """The numbers of this step; ``s_lin_abs`` (N,) are the previous plan's shifted positions.

    The arrays are computed in one compiled pass (:func:`_step_arrays`, which takes the
    records :class:`EgoStep`, :class:`Obstacles`, :class:`RoutePreview`); the formulas are
    those of the module docstring and of the helpers above (:func:`lead_positions_m`,
    :func:`eta_required_position_m`, :func:`segment_speed_bounds_mps`,
    :func:`extend_segments`, :func:`speed_envelope`, :func:`greedy_braking`).
    """
    n = options.horizon_steps
    dt = options.period_s
    params = ctx.params
    s0 = float(ctx.position_m)
    v0 = float(ctx.speed_mps)
    a0 = float(ctx.accel_mps2)
    if options.oracle:
        if ctx.wrist_state_true is None:
            raise ValueError(
                "oracle = True: the context carries no true wrist state (wrist_state_true); "
                "seat the MPC through a backend that honours wants_true_state"
            )
        wrist_state = np.asarray(ctx.wrist_state_true, dtype=np.float64)
    else:  # the Kalman estimate, as every other controller sees it
        wrist_state = np.asarray(ctx.wrist_state, dtype=np.float64)
    x0 = np.zeros(NX)
    x0[V] = v0
    x0[A] = a0
    x0[3:] = wrist_state[0]
    lat0 = wrist_state[1].copy() if wrist_state.shape[0] > 1 else np.zeros(2)

    du_max = options.jerk_max_mps3 * model.actuator_lag_s
    u_hi = max(float(params.max_accel_mps2), a0 - du_max)
    u_lo = min(-options.max_decel_mps2, a0 + du_max)

    stop_rel, stop_point = BIG, np.inf
    stop_s = ctx.stop_s_m
    lines = [x for x in np.asarray(stop_s, dtype=np.float64).tolist() if x > s0] if len(
        stop_s) else []
    if lines:
        near = min(lines)  # bounds and stops are increasing in the line's position
        stop_rel = min(near, max(near - options.stop_margin_m, s0 + STOP_CREEP_M)) - s0
        stop_point = near - options.stop_margin_m - s0

    headway = float(params.time_headway_s)
    decel = float(params.comfort_decel_mps2)
    decel_lim = float(options.max_decel_mps2)
    has_plan = s_lin_abs is not None
    s_lin_in = _NO_PLAN if s_lin_abs is None else np.asarray(s_lin_abs, dtype=np.float64)
    # the fields of EgoStep, Obstacles and RoutePreview, in order (:func:`_step_arrays`)
    ego = (
        n, dt, x0, model.a_d, model.b_d, u_lo, u_hi, du_max, float(params.max_accel_mps2), s0,
        float(ctx.time_s), has_plan, s_lin_in,
    )
    ahead = (
        float(ctx.lead_gap_m), float(ctx.lead_speed_mps), float(ctx.lead_accel_mps2),
        float(ctx.standstill_gap_m), headway, stop_rel, stop_point,
    )
    route = (
        np.asarray(ctx.checkpoint_s_m, dtype=np.float64),
        np.asarray(ctx.checkpoint_eta_s, dtype=np.float64),
        np.asarray(ctx.seg_start_m, dtype=np.float64),
        np.asarray(ctx.seg_end_m, dtype=np.float64),
        np.asarray(ctx.seg_limit_mps, dtype=np.float64),
        np.asarray(ctx.seg_curvature_1pm, dtype=np.float64),
        float(params.speed_factor), float(params.curve_lat_accel_mps2), decel, decel_lim,
    )
    seg, rows, flags, scalars = _step_arrays(ego, ahead, route)
    start, end, bound, kappa_start, kappa_end = seg
    gap_rhs, s_lin, env_v, env_slope, lim_v, lim_slope, s_g, v_g, lim_relax = rows
    limit_on, comfort_on, stop_on, vmin_on = flags
    feasible, pinned, s_req_rel, v_ref = scalars.tolist()
    level = float(ctx.level)
    return StepProblem(
        time_s=float(ctx.time_s),
        position_m=s0,
        n=n,
        dt_s=dt,
        model=model,
        x0=x0,
        level=level,
        weights=_weights_cached(options, level),
        u_lo=u_lo,
        u_hi=u_hi,
        du_max=du_max,
        headway_s=headway,
        lead_gap_m=float(ctx.lead_gap_m),
        standstill_gap_m=float(ctx.standstill_gap_m),
        lead_speed_mps=float(ctx.lead_speed_mps),
        gap_rhs=gap_rhs,
        stop_rel=float(stop_rel),
        s_req_rel=s_req_rel,
        v_ref=v_ref,
        wake_bound=float(ctx.wake_threshold_mps2) * options.wake_margin,
        seg_start=start,
        seg_end=end,
        seg_bound=bound,
        stop_point=float(stop_point),
        decel_mps2=decel,
        decel_limit_mps2=decel_lim,
        feasible=feasible > 0.5,
        limit_on=limit_on,
        comfort_on=comfort_on,
        stop_on=stop_on,
        vmin_on=vmin_on,
        pinned=pinned > 0.5,
        linear=LinearRows(
            s_lin=s_lin,
            env_v=env_v,
            env_slope=env_slope,
            lim_v=lim_v,
            lim_slope=lim_slope,
            s_greedy=s_g,
            v_greedy=v_g,
        ),
        nonlinear=NonlinearPreview(
            lat0=lat0,
            lim_relax=lim_relax,
            seg_kappa=np.asarray(ctx.seg_curvature_1pm, dtype=np.float64),
            kappa_start=kappa_start,
            kappa_end=kappa_end,
            curve_transition_m=options.curve_transition_m,
        ),
    )


_NO_PLAN = np.zeros(0)


class EgoStep(NamedTuple):
    """The ego now and its prediction model, as :func:`_step_arrays` reads them."""

    n: int  # horizon periods N
    dt_s: float  # period
    x0: np.ndarray  # (5,) [0, v, a, x_w, ẋ_w]
    a_d: np.ndarray  # (5, 5) exact ZOH model (:mod:`controllers.mpc.model`)
    b_d: np.ndarray  # (5,)
    u_lo_mps2: float  # command bounds
    u_hi_mps2: float
    du_max_mps2: float  # |u − a| ≤ du_max (jerk bound × lag)
    max_accel_mps2: float  # the car's acceleration limit (the reachable position)
    s0_m: float  # absolute position the relative coordinates start from
    time_s: float  # trip time now
    has_plan: bool  # whether ``s_lin_prev_m`` holds a previous plan
    s_lin_prev_m: np.ndarray  # (N,) previous plan's shifted positions (absolute); else empty


class Obstacles(NamedTuple):
    """The lead vehicle and the stop bound ahead (relative positions)."""

    lead_gap_m: float  # now; inf with no lead
    lead_speed_mps: float
    lead_accel_mps2: float
    standstill_gap_m: float
    headway_s: float  # time headway T_h
    stop_rel_m: float  # hard stop bound; BIG with no stop line
    stop_point_m: float  # stop line − margin; inf if none


class RoutePreview(NamedTuple):
    """The next checkpoints and the preview segments (absolute positions, as the context
    gives them) with the parameters their speed bounds use."""

    checkpoint_s_m: np.ndarray
    checkpoint_eta_s: np.ndarray
    seg_start_m: np.ndarray
    seg_end_m: np.ndarray
    seg_limit_mps: np.ndarray
    seg_kappa_1pm: np.ndarray  # signed curvature
    speed_factor: float  # posted limit × speed_factor
    curve_lat_accel_mps2: float  # curve speed sqrt(a_lat / |κ|)
    comfort_decel_mps2: float  # comfort envelope's deceleration
    limit_decel_mps2: float  # limit envelope's deceleration


@njit(cache=True)
def _step_arrays(
    ego: tuple, ahead: tuple, route: tuple
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """:func:`build_step_problem`'s arrays in one compiled pass (same formulas as the numpy
    helpers of this module), packed to keep the call cheap: ``seg`` (5, S) = start, end,
    bound, kappa_start, kappa_end; ``rows`` (9, N) = gap_rhs, s_lin, env_v, env_slope, lim_v,
    lim_slope, s_g, v_g, lim_relax; ``flags`` (4, N) = limit_on, comfort_on, stop_on,
    vmin_on; ``scalars`` = [feasible, pinned, s_req_rel, v_ref].

    The records :class:`EgoStep`, :class:`Obstacles` and :class:`RoutePreview` arrive as
    plain tuples of their fields, in order, and are named again here (a wrong field count
    fails to compile): numba types a plain tuple argument in C, a NamedTuple through Python
    on every call (about 0.25 µs a field)."""
    ego, ahead, route = EgoStep(*ego), Obstacles(*ahead), RoutePreview(*route)
    n, dt, x0, a_d, b_d = ego.n, ego.dt_s, ego.x0, ego.a_d, ego.b_d
    u_lo, u_hi, du_max = ego.u_lo_mps2, ego.u_hi_mps2, ego.du_max_mps2
    max_accel = ego.max_accel_mps2
    s0, time_s, has_plan, s_lin_in = ego.s0_m, ego.time_s, ego.has_plan, ego.s_lin_prev_m
    lead_gap, lead_v, lead_a = ahead.lead_gap_m, ahead.lead_speed_mps, ahead.lead_accel_mps2
    standstill_gap, headway = ahead.standstill_gap_m, ahead.headway_s
    stop_rel, stop_point = ahead.stop_rel_m, ahead.stop_point_m
    cp_s, cp_eta = route.checkpoint_s_m, route.checkpoint_eta_s
    seg_start_abs, seg_end_abs = route.seg_start_m, route.seg_end_m
    seg_limit, seg_kappa = route.seg_limit_mps, route.seg_kappa_1pm
    speed_factor, curve_lat = route.speed_factor, route.curve_lat_accel_mps2
    decel, decel_lim = route.comfort_decel_mps2, route.limit_decel_mps2
    rows = np.empty((9, n))
    flags = np.empty((4, n), dtype=np.bool_)
    times = dt * np.arange(1, n + 1)
    # lead (lead_positions_m) → gap rows
    gap_rhs = np.full(n, BIG)
    if math.isfinite(lead_gap):
        v_l = max(lead_v, 0.0)
        a_l = min(lead_a, 0.0)
        for k in range(n):
            if a_l < 0.0:
                t = min(times[k], v_l / -a_l)
                gap_rhs[k] = lead_gap + v_l * t + 0.5 * a_l * t * t - standstill_gap
            else:
                gap_rhs[k] = lead_gap + v_l * times[k] - standstill_gap
    # ETA requirement (eta_required_position_m), relative
    s_req_rel = -BIG
    horizon = n * dt
    found = False
    best = -np.inf
    for i in range(cp_s.shape[0]):
        dist = cp_s[i] - s0
        if dist > 0.0:
            found = True
            frac = min(1.0, horizon / max(cp_eta[i] - time_s, 1e-6))
            best = max(best, dist * frac)
    if found:
        s_req_rel = (s0 + best) - s0
    # linearisation positions
    s_lin = np.empty(n)
    if not has_plan:
        roll = np.empty((n + 1, NX))
        rollout_into(a_d, b_d, x0, np.full(n, x0[A]), roll)
        run = 0.0
        for k in range(n):
            run = max(run, max(roll[k + 1, S], 0.0))
            s_lin[k] = run
    else:
        for k in range(n):
            s_lin[k] = max(s_lin_in[k] - s0, 0.0)
    if stop_rel < BIG:
        for k in range(n):
            s_lin[k] = min(s_lin[k], stop_rel)
    # segments (segment_speed_bounds_mps, extend_segments)
    ns = seg_start_abs.shape[0]
    bound = np.empty(ns)
    start = np.empty(ns)
    end = np.empty(ns)
    kappa_start = seg_start_abs - s0
    kappa_end = seg_end_abs - s0
    for i in range(ns):
        kap = abs(seg_kappa[i])
        curve = math.sqrt(curve_lat / max(kap, 1e-12)) if kap > 1e-9 else np.inf
        bound[i] = min(seg_limit[i] * speed_factor, curve)
        start[i] = kappa_start[i] - ENTRY_LOOKAHEAD_M
        end[i] = kappa_end[i] + RELEASE_LOOKBACK_M
    if ns:
        start[np.argmin(kappa_start)] = -np.inf
        end[np.argmax(kappa_end)] = np.inf
    env_v = np.empty(n)
    env_slope = np.empty(n)
    _envelope_into(s_lin, start, end, bound, stop_point, decel, env_v, env_slope)
    lim_v = np.empty(n)
    lim_slope = np.empty(n)
    _envelope_into(s_lin, start, end, bound, np.inf, decel_lim, lim_v, lim_slope)
    # braking as hard as allowed (greedy_braking)
    g = np.empty((n + 1, NX))
    _greedy_into(a_d, b_d, x0, n, u_lo, du_max, g)
    s_g = g[1:, S].copy()
    v_g = g[1:, V].copy()
    lim_at_g = np.empty(n)
    dummy = np.empty(n)
    _envelope_into(s_g, start, end, bound, np.inf, decel_lim, lim_at_g, dummy)
    lim_relax = np.zeros(n)
    for k in range(n):
        r = max(v_g[k] - lim_at_g[k], 0.0)
        if r > 0.0:
            lim_relax[k] = r + RELAX_TOL
        if gap_rhs[k] < BIG:
            gap_rhs[k] = max(gap_rhs[k], s_g[k] + headway * v_g[k] + RELAX_TOL)
    feasible = stop_rel >= BIG or np.max(s_g) <= stop_rel + 1e-6
    # rows that can bind (activity)
    v0 = x0[V]
    a0 = x0[A]
    a_up = max(a0, u_hi)
    v_up = v0 + a_up * times
    s_up = v0 * times + 0.5 * a_up * times * times
    grid = np.linspace(min(np.min(s_g), 0.0), s_up[-1], ACTIVITY_GRID)
    gv = np.empty(ACTIVITY_GRID)
    gs = np.empty(ACTIVITY_GRID)
    _envelope_into(grid, start, end, bound, np.inf, decel_lim, gv, gs)
    lim_min = np.min(gv)
    _envelope_into(grid, start, end, bound, stop_point, decel, gv, gs)
    env_min = np.min(gv)
    limit_on = v_up >= lim_min - ACTIVITY_MARGIN
    comfort_on = v_up >= env_min - ACTIVITY_MARGIN
    stop_on = s_up >= stop_rel - ACTIVITY_MARGIN
    vmin_on = v_g <= ACTIVITY_MARGIN
    room = min(stop_rel, gap_rhs[n - 1])
    pinned = v0 <= PIN_SPEED_MPS and abs(a0) <= PIN_ACCEL_MPS2 and room <= PIN_ROOM_M
    # terminal reference speed and the reachable position (caps the ETA requirement)
    v_ref = env_v[n - 1] if math.isfinite(env_v[n - 1]) else v0
    if math.isfinite(stop_point):
        v_ref = min(v_ref, math.sqrt(2.0 * decel * max(stop_point - s_lin[n - 1], 0.0)))
    if gap_rhs[n - 1] < BIG:
        v_gap = (gap_rhs[n - 1] - s_lin[n - 1]) / headway
        v_ref = min(v_ref, max(v_gap, 0.0))
    s_reach = 0.0
    for k in range(n):
        s_reach += max(min(v0 + max_accel * times[k], env_v[k]), 0.0)
    s_reach *= dt
    s_reach = min(s_reach, stop_rel, gap_rhs[n - 1] - headway * lead_v)
    s_req_rel = min(s_req_rel, s_reach)
    for k in range(n):
        env_v[k] = min(env_v[k], BIG)
        lim_v[k] = min(lim_v[k], BIG)
    scalars = np.array([1.0 if feasible else 0.0, 1.0 if pinned else 0.0, s_req_rel, v_ref])
    seg = np.empty((5, ns))
    seg[0] = start
    seg[1] = end
    seg[2] = bound
    seg[3] = kappa_start
    seg[4] = kappa_end
    for i, row in enumerate((gap_rhs, s_lin, env_v, env_slope, lim_v, lim_slope, s_g, v_g,
                             lim_relax)):
        rows[i] = row
    flags[0] = limit_on
    flags[1] = comfort_on
    flags[2] = stop_on
    flags[3] = vmin_on
    return seg, rows, flags, scalars


def warm_up_kernels() -> None:
    """Run the compiled kernels once on dummy data (loads or compiles them now, outside any
    timed decision; numba caches them on disk)."""
    n = 5
    x0 = np.zeros(NX)
    eye = np.eye(NX)
    b = np.zeros(NX)
    seg = np.array([0.0])
    _step_arrays(
        tuple(EgoStep(n, 0.1, x0, eye, b, -6.0, 2.0, 3.5, 1.5, 0.0, 0.0, False, _NO_PLAN)),
        tuple(Obstacles(10.0, 1.0, 0.0, 2.0, 1.5, 5.0, 4.0)),
        tuple(RoutePreview(seg + 100.0, seg + 10.0, seg, seg + 500.0, seg + 10.0, seg, 1.0,
                           2.0, 2.0, 6.0)),
    )
    speed_envelope(np.zeros(1), seg, seg + 1.0, seg + 10.0, np.inf, 2.0)


def safe_braking_command(problem: StepProblem, max_decel_mps2: float) -> float:
    """Braking law for when no plan is available (m/s²; never positive).

    Decelerates by the largest of what the nearest stop bound needs (v²/2d over the distance
    left after the lag's travel), what matching the lead's speed before the standstill gap
    needs ((v − v_L)²/2 over the spare gap), and the planned deceleration when the ego is above
    the limit envelope or inside the time headway; capped at ``max_decel_mps2``. With nothing to
    respect it holds the speed (0).
    """
    v = max(float(problem.x0[V]), 0.0)
    lag_travel = v * problem.model.actuator_lag_s
    need = 0.0
    if problem.stop_rel < BIG:
        room = problem.stop_rel - lag_travel
        need = max(need, v * v / (2.0 * max(room, 0.1)))
    if np.isfinite(problem.lead_gap_m):
        spare = problem.lead_gap_m - problem.standstill_gap_m - lag_travel
        v_lead = max(problem.lead_speed_mps, 0.0)
        if v > v_lead:
            need = max(need, (v - v_lead) ** 2 / (2.0 * max(spare, 0.1)))
        if problem.lead_gap_m < problem.standstill_gap_m + problem.headway_s * v:
            need = max(need, problem.decel_mps2)
    lim_now, _ = speed_envelope(
        np.zeros(1),
        problem.seg_start,
        problem.seg_end,
        problem.seg_bound,
        np.inf,
        problem.decel_limit_mps2,
    )
    if v > lim_now[0]:
        need = max(need, problem.decel_mps2)
    return -min(need, max_decel_mps2)
