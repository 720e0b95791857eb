"""One MPC step's numbers, computed from a :class:`envs.longitudinal.LongitudinalContext`.

Both MPCs solve the same problem; only how they treat the position-dependent speed bound and
the lateral axis differs. Positions inside the problem are relative to the ego's current
position (m), times relative to now (s), so the solvers see well-scaled numbers.

Speed bound profile (DESIGN.md §3 "Cruise autopilot"): on each preview segment
b_i = min(posted limit × speed_factor, sqrt(curve_lat_accel / |κ_i|)). The MPCs bound the
speed by the *braking envelope* of that profile,

    v_env(s) = min( b_i for the segment containing s,
                    sqrt(b_j² + 2 d (start_j − s)) for segments j ahead,
                    sqrt(2 d max(stop − margin − s, 0)) for stop lines ahead ),

with d the level's planned braking deceleration (``params.comfort_decel_mps2``). Inside a
segment v_env ≤ b_i, so respecting v_env respects the limit profile, and limits, curves and
stop lines beyond the horizon are already honoured at its end (the horizon alone would brake
too late for them).

ETA requirement: for each next checkpoint i with remaining distance D_i and remaining time
T_i, the position at the horizon end T_H must be at least s + D_i · min(1, T_H / T_i) —
the distance the constant average speed D_i/T_i covers in T_H, or the checkpoint itself when
it is due inside the horizon or already late; the most demanding checkpoint counts.

Lead vehicle: its rear is predicted at constant speed (braking to standstill instead when it
is braking now, which is never less conservative).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers.mpc.model import NX, A, LinearModel, S, V
from controllers.mpc.options import MpcOptions
from envs.longitudinal import LongitudinalContext

#: a stopped car may creep this far (m) past the stop bound it already sits on
STOP_CREEP_M = 0.01
#: speeds below this (m/s) do not steepen the envelope's slope further
ENVELOPE_SLOPE_SPEED_FLOOR_MPS = 1.0
#: numbers above this are "no bound" for the solvers
BIG = 1e9


def segment_speed_bounds_mps(ctx: LongitudinalContext) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(start_m, end_m, bound_mps) of the preview segments: limit × factor and curve speed."""
    start = np.asarray(ctx.seg_start_m, dtype=np.float64)
    end = np.asarray(ctx.seg_end_m, dtype=np.float64)
    limit = np.asarray(ctx.seg_limit_mps, dtype=np.float64) * ctx.params.speed_factor
    kappa = np.abs(np.asarray(ctx.seg_curvature_1pm, dtype=np.float64))
    with np.errstate(divide="ignore"):
        curve = np.where(
            kappa > 1e-9, np.sqrt(ctx.params.curve_lat_accel_mps2 / np.maximum(kappa, 1e-12)), np.inf
        )
    return start, end, np.minimum(limit, curve)


def stop_points_m(ctx: LongitudinalContext, margin_m: float) -> np.ndarray:
    """Absolute positions the ego's front must not pass: stop line − margin, for lines ahead."""
    stops = np.asarray(ctx.stop_s_m, dtype=np.float64)
    stops = stops[stops > ctx.position_m]
    return stops - margin_m


def speed_envelope(
    s_m: np.ndarray,
    start_m: np.ndarray,
    end_m: np.ndarray,
    bound_mps: np.ndarray,
    stop_points: np.ndarray,
    decel_mps2: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Braking envelope v_env(s) (m/s) and its slope dv_env/ds (1/s) at positions ``s_m``.

    See the module docstring. Beyond the last preview segment its bound continues; before the
    first, the first segment's. Past a stop point the envelope is 0.
    """
    q = np.asarray(s_m, dtype=np.float64)[:, None]
    n_q = q.shape[0]
    d2 = 2.0 * decel_mps2
    parts = []
    slopes = []
    if bound_mps.size:
        inside = (q >= start_m) & (q < end_m)
        v_in = np.where(inside, bound_mps, np.inf).min(axis=1)
        v_in = np.where(q[:, 0] >= end_m.max(), bound_mps[np.argmax(end_m)], v_in)
        v_in = np.where(q[:, 0] < start_m.min(), bound_mps[np.argmin(start_m)], v_in)
        parts.append(v_in[:, None])
        slopes.append(np.zeros((n_q, 1)))
        ahead = start_m > q
        finite = np.isfinite(bound_mps)
        v_b = np.sqrt(np.where(finite, bound_mps, 0.0) ** 2 + d2 * np.maximum(start_m - q, 0.0))
        v_b = np.where(ahead & finite, v_b, np.inf)
        parts.append(v_b)
        slopes.append(-decel_mps2 / np.maximum(v_b, ENVELOPE_SLOPE_SPEED_FLOOR_MPS))
    if stop_points.size:
        v_s = np.sqrt(d2 * np.maximum(stop_points - q, 0.0))
        parts.append(v_s)
        slopes.append(-decel_mps2 / np.maximum(v_s, ENVELOPE_SLOPE_SPEED_FLOOR_MPS))
    if not parts:
        return np.full(n_q, np.inf), np.zeros(n_q)
    v_all = np.concatenate(parts, axis=1)
    g_all = np.concatenate(slopes, axis=1)
    idx = np.argmin(v_all, axis=1)
    rows = np.arange(n_q)
    v_env = v_all[rows, idx]
    slope = np.where(np.isfinite(v_env), g_all[rows, idx], 0.0)
    return v_env, slope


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


@dataclass
class StepProblem:
    """Numbers of one MPC step (relative positions, SI units). See the module docstring."""

    time_s: float
    position_m: float  # absolute position the relative coordinates start from
    n: int
    dt_s: float
    model: LinearModel
    x0: np.ndarray  # [0, v, a, x_w, ẋ_w] (lon axis)
    lat0: np.ndarray  # lateral wrist [x_w, ẋ_w]
    level: float
    weights: dict[str, float]
    u_lo: float  # command bounds (m/s²), widened so the jerk bound stays feasible
    u_hi: float
    du_max: float  # jerk bound × lag: |u − a| ≤ du_max (m/s²)
    headway_s: float
    lead_gap_m: float  # now (m); inf with no lead
    standstill_gap_m: float
    lead_speed_mps: float
    gap_rhs: np.ndarray  # (N,) s_k + T_h v_k ≤ gap_rhs_k (relative m); +BIG with no lead
    stop_rel: float  # s_k ≤ stop_rel (hard; +BIG with no stop line)
    s_req_rel: float  # s_N + σ ≥ s_req_rel (−BIG with no checkpoint ahead)
    v_ref: float  # terminal reference speed (m/s)
    s_lin: np.ndarray  # (N,) linearisation positions of k = 1..N (relative m)
    env_v: np.ndarray  # (N,) envelope at s_lin (m/s)
    env_slope: np.ndarray  # (N,) its slope (1/s)
    wake_bound: float  # |wrist accel| ≤ wake_bound (m/s²), soft
    seg_start: np.ndarray  # relative
    seg_end: np.ndarray
    seg_bound: np.ndarray
    seg_kappa: np.ndarray
    stop_points: np.ndarray  # relative
    decel_mps2: float
    feasible: bool  # hard constraints satisfiable (exact check, see :func:`hard_feasible`)

    def envelope_at(self, s_rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Envelope and slope at relative positions ``s_rel``."""
        return speed_envelope(
            s_rel, self.seg_start, self.seg_end, self.seg_bound, self.stop_points, self.decel_mps2
        )

    def curvature_at(self, s_rel: np.ndarray) -> np.ndarray:
        """Signed preview curvature (1/m) at relative positions (0 outside the preview)."""
        q = np.asarray(s_rel, dtype=np.float64)[:, None]
        inside = (q >= self.seg_start) & (q < self.seg_end)
        return np.where(inside, self.seg_kappa, 0.0).sum(axis=1)


def hard_feasible(model: LinearModel, x0: np.ndarray, n: int, u_lo: float, du_max: float,
                  stop_rel: float) -> bool:
    """Whether some command sequence meets the hard constraints (bounds, jerk, stop line).

    Positions are increasing in every past command and the jerk bound's lower limit rises
    with the acceleration, so braking as hard as allowed at every step gives the least
    position at every step; the speed is clamped at 0 as the real car stops (it cannot
    reverse to make up a stop line). Feasible iff that trajectory stays behind the bound.
    """
    if stop_rel >= BIG:
        return True
    x = x0.copy()
    for _ in range(n):
        u = max(u_lo, x[A] - du_max)
        x = model.a_d @ x + model.b_d * u
        if x[V] < 0.0:
            x[V] = 0.0
            x[A] = max(x[A], 0.0)
        if x[S] > stop_rel + 1e-6:
            return False
    return True


def build_step_problem(
    ctx: LongitudinalContext,
    options: MpcOptions,
    model: LinearModel,
    s_lin_abs: np.ndarray | None,
) -> StepProblem:
    """The numbers of this step; ``s_lin_abs`` (N,) are the previous plan's shifted positions."""
    n = options.horizon_steps
    dt = options.period_s
    params = ctx.params
    s0 = float(ctx.position_m)
    v0 = float(ctx.speed_mps)
    a0 = float(ctx.accel_mps2)
    wrist_state = np.asarray(ctx.wrist_state, dtype=np.float64)
    x0 = np.zeros(NX)
    x0[V] = v0
    x0[A] = a0
    x0[3:] = wrist_state[0]
    lat0 = wrist_state[1].copy() if wrist_state.shape[0] > 1 else np.zeros(2)

    du_max = options.jerk_max_mps3 * model.actuator_lag_s
    u_hi = max(float(params.max_accel_mps2), a0 - du_max)
    u_lo = min(-options.max_decel_mps2, a0 + du_max)

    times = dt * np.arange(1, n + 1)
    lead = lead_positions_m(ctx, times)
    gap_rhs = np.where(np.isfinite(lead), lead - ctx.standstill_gap_m, BIG)

    stops = stop_points_m(ctx, options.stop_margin_m)
    if stops.size:
        lines = stops + options.stop_margin_m
        bounds = np.minimum(lines, np.maximum(stops, s0 + STOP_CREEP_M))
        stop_rel = float(bounds.min() - s0)
    else:
        stop_rel = BIG

    s_req = eta_required_position_m(ctx, n * dt)
    s_req_rel = s_req - s0 if np.isfinite(s_req) else -BIG

    if s_lin_abs is None:
        roll = model.rollout(x0, np.full(n, a0))
        s_lin = np.maximum.accumulate(np.maximum(roll[1:, S], 0.0))
    else:
        s_lin = np.maximum(np.asarray(s_lin_abs, dtype=np.float64) - s0, 0.0)
    if stop_rel < BIG:
        s_lin = np.minimum(s_lin, stop_rel)

    start, end, bound = segment_speed_bounds_mps(ctx)
    stop_pts_rel = stops - s0
    decel = float(params.comfort_decel_mps2)
    env_v, env_slope = speed_envelope(s_lin, start - s0, end - s0, bound, stop_pts_rel, decel)
    v_ref = float(env_v[-1]) if np.isfinite(env_v[-1]) else v0
    feasible = hard_feasible(model, x0, n, u_lo, du_max, stop_rel)
    return StepProblem(
        time_s=float(ctx.time_s),
        position_m=s0,
        n=n,
        dt_s=dt,
        model=model,
        x0=x0,
        lat0=lat0,
        level=float(ctx.level),
        weights=options.weights_at(ctx.level),
        u_lo=u_lo,
        u_hi=u_hi,
        du_max=du_max,
        headway_s=float(params.time_headway_s),
        lead_gap_m=float(ctx.lead_gap_m),
        standstill_gap_m=float(ctx.standstill_gap_m),
        lead_speed_mps=float(ctx.lead_speed_mps),
        gap_rhs=gap_rhs,
        stop_rel=stop_rel,
        s_req_rel=float(s_req_rel),
        v_ref=v_ref,
        s_lin=s_lin,
        env_v=np.minimum(env_v, BIG),
        env_slope=env_slope,
        wake_bound=float(ctx.wake_threshold_mps2) * options.wake_margin,
        seg_start=start - s0,
        seg_end=end - s0,
        seg_bound=bound,
        seg_kappa=np.asarray(ctx.seg_curvature_1pm, dtype=np.float64),
        stop_points=stop_pts_rel,
        decel_mps2=decel,
        feasible=feasible,
    )


def safe_braking_command(problem: StepProblem, max_decel_mps2: float) -> float:
    """Braking law for when no plan is available (m/s²; never positive).

    Decelerates by the largest of what the nearest stop bound needs (v²/2d over the distance
    left after the lag's travel), what matching the lead's speed before the standstill gap
    needs ((v − v_L)²/2 over the spare gap), and the planned deceleration when the ego is above
    the envelope or inside the time headway; capped at ``max_decel_mps2``. With nothing to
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
    env_now, _ = problem.envelope_at(np.zeros(1))
    if v > env_now[0]:
        need = max(need, problem.decel_mps2)
    return -min(need, max_decel_mps2)
