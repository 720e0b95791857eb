"""Nonlinear MPC in CasADi with both horizontal axes (registry: ``mpc-casadi``).

Same longitudinal model, cost and constraints as :mod:`controllers.mpc.osqp_mpc`, plus:

* the lateral axis: the car's lateral acceleration a_lat,k = v_k² κ(s_k) along the predicted
  path (κ from the preview's piecewise-constant curvature, each step smoothed into a
  linear ramp (option ``curve_transition_m``),
  :func:`controllers.mpc.problem.curvature_profile`) drives a second wrist
  model (same mass–spring–damper, exact ZOH with a_lat held over the period);
* the wrist cost and the wake bound act on the combined horizontal wrist acceleration:
  cost w_wrist Δt (α_lon² + α_lat²), constraint sqrt(α_lon² + α_lat² + ε²) ≤ W + σ_w
  (ε = 0.05 m/s²; with α_lat = 0 this is the linear MPC's |α_lon| ≤ W + σ_w to < 1e-3 m/s²);
* both speed envelopes are evaluated at the predicted positions themselves, not linearised:
  v_k ≤ v_lim(s_k) + r_k (hard; r_k ≥ 0 only where braking as hard as allowed cannot keep
  it) and v_k ≤ v_env(s_k) + σ_c (soft) (:func:`controllers.mpc.problem.speed_envelope`,
  written in CasADi over a fixed number of preview-segment slots).

Decision variables per stage k = 0..N−1: u_k, x_{k+1} = [s, v, a, x_w, ẋ_w, y_w, ẏ_w],
σ_c, σ_0, σ_w; plus σ_e. The NLP is built once per model (lag/wrist/period; in practice
once per controller) as an SX expression graph; every step only the parameter vector and the
bounds change, and the solve is warm-started from the previous primal/dual solution shifted
one period.

Solver (chosen by measurement, ``sleepcruise bench mpc`` and closed-loop trips): CasADi
``sqpmethod`` with the ``osqp`` QP plugin (tolerances 1e-4, no polishing), at most
``max_sqp_iter`` SQP iterations, warm-started. qrqp (``solver="sqp-qrqp"``) is faster per
QP, but when it hits its iteration cap it returns steps that break even the slacks' bounds,
so the SQP stalls (the car stays at rest at high levels); fatrop (the same NLP in stage
order) and ipopt converge but need tens of interior-point iterations per step; CasADi's JIT
takes minutes to compile this NLP and barely shortens a solve. A Gauss–Newton-type Hessian
(``hess_lag``) keeps every QP convex: the cost's own (constant) Hessian plus the curvature
of the convex constraint rows (envelopes, wake bound) plus a proximal 1e-3·I; the v²κ
dynamics' curvature, of either sign, is left out. An SQP iterate that did not converge is
used only if it meets every constraint to 1e-3.

Restarts: at a trip's start and after a fallback or a standstill hold the solve starts from
a consistent point, not from a stale iterate: the linear MPC's plan for the same step
(:class:`controllers.mpc.osqp_mpc.OsqpMPC`, option ``restart="linear"``; or the last plan
shifted, ``restart="hold"``) rolled out from the current state through the NLP's own model,
both axes, with the slacks set so the soft rows hold. Failures are reported as
``"<category>: <detail>"`` (``infeasible``, ``iteration_limit``, ``time_limit``,
``numerical``); a solve over the shared ``time_budget_s`` is a ``time_limit`` failure
(sqpmethod has no time limit of its own: the budget is checked when it returns).
Snapshots drop the built CasADi functions (``_unpicklable_attrs``); they are rebuilt on the
next solve.
"""

from __future__ import annotations

from time import perf_counter
from typing import Any, Literal

import casadi as ca
import numpy as np
from pydantic import Field

from controllers.mpc.base import MpcBase, Plan
from controllers.mpc.model import NX, A, LinearModel, S, V
from controllers.mpc.options import MpcOptions
from controllers.mpc.osqp_mpc import OsqpMPC, OsqpOptions
from controllers.mpc.problem import (
    BIG,
    STOP_CRAWL_SPEED_MPS,
    STOP_SMOOTH_M,
    StepProblem,
    curvature_profile,
)

NXC = NX + 2  # longitudinal states + lateral wrist [y_w, ẏ_w]
NV = 1 + NXC + 3  # per stage: u, x_{k+1}, σ_c, σ_0, σ_w
NG = NXC + 7  # per stage: dynamics, jerk, limit, comfort, v ≥ 0, gap, stop, wake
#: smoothing of the wrist-acceleration magnitude sqrt(α_lon² + α_lat² + ε²) (m/s²): at the
#: wake bound (≈ 1.6 m/s²) it shifts the bound by ε²/(2·1.6) < 1e-3 m/s²
WAKE_EPS_MPS2 = 0.05
#: numbers standing for ±∞ inside the CasADi parameters (kept moderate for the arithmetic)
CA_BIG = 1e6
SolverName = Literal["sqp-qrqp", "sqp-osqp", "ipopt"]
SOLVERS: tuple[str, ...] = ("sqp-qrqp", "sqp-osqp", "ipopt")
#: proximal term added to the SQP's Hessian approximation: makes every QP strictly convex
#: (positions and speeds carry no cost curvature of their own, and at standstill before a
#: stop line the active constraints are degenerate); it changes the steps, not the solution
HESSIAN_PROX = 1e-3
#: cap on qrqp's active-set iterations per QP: warm-started QPs need a handful; when the car
#: comes to rest before a stop line the active set is degenerate and qrqp can cycle for
#: thousands of iterations (seconds) — capped, the SQP iterate is still used if it meets every
#: constraint to ACCEPT_VIOLATION, else the controller falls back
QRQP_MAX_ITER = 60
#: SQP exits whose iterate is used when it meets every constraint to ACCEPT_VIOLATION (the
#: real-time-iteration practice: a feasible, nearly converged plan beats a fallback)
ACCEPTABLE_STATUSES = ("Search_Direction_Becomes_Too_Small", "Maximum_Iterations_Exceeded")
ACCEPT_VIOLATION = 1e-3
PARAM_WEIGHTS = (
    "jerk",
    "wrist",
    "terminal_speed",
    "eta_slack",
    "soft_l1",
    "soft_l2",
    "wake_l1",
    "wake_l2",
)


def _envelope_sx(
    s: ca.SX,
    start: ca.SX,
    end: ca.SX,
    bound: ca.SX,
    stop_point: ca.SX | None,
    decel: ca.SX,
) -> ca.SX:
    """CasADi twin of :func:`controllers.mpc.problem.speed_envelope` (same formula)."""
    out = CA_BIG
    if stop_point is not None:
        x = stop_point - s
        soft = ca.fmax(x, 0.0) + STOP_SMOOTH_M * ca.log1p(ca.exp(-ca.fabs(x) / STOP_SMOOTH_M))
        out = ca.sqrt(2.0 * decel * soft + STOP_CRAWL_SPEED_MPS**2)
    for i in range(start.numel()):
        inside = ca.logic_and(s >= start[i], s < end[i])
        out = ca.fmin(out, ca.if_else(inside, bound[i], CA_BIG))
        root = ca.sqrt(bound[i] ** 2 + 2.0 * decel * ca.fmax(start[i] - s, 0.0))
        out = ca.fmin(out, ca.if_else(s < start[i], root, CA_BIG))
    return out


def _curvature_sx(s: ca.SX, start: ca.SX, end: ca.SX, kappa: ca.SX, transition_m: float) -> ca.SX:
    """CasADi twin of :func:`controllers.mpc.problem.curvature_profile`."""
    out = 0.0
    for i in range(start.numel()):
        up = ca.fmin(ca.fmax((s - start[i]) / transition_m + 0.5, 0.0), 1.0)
        down = ca.fmin(ca.fmax((s - end[i]) / transition_m + 0.5, 0.0), 1.0)
        out += (up - down) * kappa[i]
    return out


class CasadiOptions(MpcOptions):
    """:class:`MpcOptions` plus the NLP solver's: ``solver`` (one of :data:`SOLVERS`),
    ``max_sqp_iter`` (SQP iterations per step), ``segment_slots`` (preview segments the NLP
    sees individually; farther ones are merged conservatively) and ``solver_options`` (CasADi
    ``nlpsol`` options merged over the chosen ones; not settable from a spec string)."""

    solver: SolverName = "sqp-osqp"
    restart: Literal["linear", "hold"] = "linear"
    max_sqp_iter: int = Field(4, ge=1, le=100)
    segment_slots: int = Field(8, ge=2, le=32)
    solver_options: dict[str, Any] = Field(default_factory=dict)


class CasadiMPC(MpcBase):
    """Nonlinear MPC (see module docstring). Options: :class:`CasadiOptions`."""

    name = "mpc-casadi"
    options_model = CasadiOptions
    _unpicklable_attrs = ("_solvers", "_linear")

    def __init__(self, options: CasadiOptions | None = None, **kwargs: Any) -> None:
        self._solvers: dict[tuple, ca.Function] | None = {}
        self._linear: OsqpMPC | None = None
        super().__init__(options, **kwargs)
        opts = self.options
        assert isinstance(opts, CasadiOptions)
        self.solver_options = dict(opts.solver_options)
        self.solver_name = opts.solver
        self.max_sqp_iter = opts.max_sqp_iter
        self.segment_slots = opts.segment_slots

    def _reset_warm_start(self) -> None:
        self._last_w: np.ndarray | None = None
        self._last_lam_g: np.ndarray | None = None
        self._last_lam_x: np.ndarray | None = None

    # -- layout ------------------------------------------------------------------------------
    def _index(self) -> None:
        n = self.horizon_steps
        base = np.arange(n) * NV
        self.iu = base
        self.ix = base[:, None] + 1 + np.arange(NXC)[None, :]  # x_{k+1}
        self.isc = base + 1 + NXC
        self.is0 = self.isc + 1
        self.isw = self.isc + 2
        self.ise = n * NV
        self.nw = n * NV + 1
        gb = np.arange(n) * NG
        self.g_dyn = gb[:, None] + np.arange(NXC)[None, :]
        self.g_jerk = gb + NXC
        self.g_limit = gb + NXC + 1
        self.g_comfort = gb + NXC + 2
        self.g_vmin = gb + NXC + 3
        self.g_gap = gb + NXC + 4
        self.g_stop = gb + NXC + 5
        self.g_wake = gb + NXC + 6
        self.g_eta = n * NG
        self.ng = n * NG + 1
        m = self.segment_slots
        self.np_ = 0
        layout = {}
        for name, size in (
            ("x0", NXC),
            ("seg_start", m),
            ("seg_end", m),
            ("seg_bound", m),
            ("k_start", m),
            ("k_end", m),
            ("kappa", m),
            ("stop_point", 1),
            ("decel", 1),
            ("decel_lim", 1),
            ("headway", 1),
            ("v_ref", 1),
            ("weights", len(PARAM_WEIGHTS)),
        ):
            layout[name] = slice(self.np_, self.np_ + size)
            self.np_ += size
        self.p_slices = layout

    def _build(self, model: LinearModel) -> ca.Function:
        """The NLP solver for ``model`` (built once, cached by the model's key)."""
        self._index()
        n = self.horizon_steps
        dt = self.period_s
        w = ca.SX.sym("w", self.nw)
        p = ca.SX.sym("p", self.np_)
        ps = {k: p[v] for k, v in self.p_slices.items()}
        wt = dict(zip(PARAM_WEIGHTS, ca.vertsplit(ps["weights"]), strict=True))
        a_d = ca.DM(model.a_d)
        b_d = ca.DM(model.b_d)
        la_d = ca.DM(model.lat_a_d)
        lb_d = ca.DM(model.lat_b_d)
        c_lon = ca.DM(model.wrist_row).T
        c_lat = ca.DM(model.lat_row).T
        feed = model.lat_feedthrough
        tau = model.actuator_lag_s
        jerk_factor = tau * (1.0 - np.exp(-2.0 * dt / tau)) / 2.0
        s_sym = ca.SX.sym("s")
        kappa_fn = ca.Function(
            "kappa",
            [s_sym, p],
            [
                _curvature_sx(
                    s_sym, ps["k_start"], ps["k_end"], ps["kappa"], self.options.curve_transition_m
                )
            ],
        )

        def kappa_of(s_expr: ca.SX) -> ca.SX:
            return kappa_fn(s_expr, p)

        g = []
        f = 0.0
        x_prev = ps["x0"]
        for k in range(n):
            o = k * NV
            u = w[o]
            x = w[o + 1 : o + 1 + NXC]
            sc, s0, sw = w[o + 1 + NXC], w[o + 2 + NXC], w[o + 3 + NXC]
            lon_prev, lat_prev = x_prev[:NX], x_prev[NX:]
            kappa_prev = kappa_of(lon_prev[S])
            a_lat_prev = lon_prev[V] ** 2 * kappa_prev
            lon_next = a_d @ lon_prev + b_d * u
            lat_next = la_d @ lat_prev + lb_d * a_lat_prev
            g.append(x - ca.vertcat(lon_next, lat_next))
            g.append(u - lon_prev[A])
            f += wt["jerk"] * jerk_factor * ((u - lon_prev[A]) / tau) ** 2
            s_k, v_k = x[S], x[V]
            kappa_k = kappa_of(s_k) if feed else 0.0
            alpha_lon = c_lon @ x[:NX]
            alpha_lat = c_lat @ x[NX:] + feed * v_k**2 * kappa_k
            seg = (ps["seg_start"], ps["seg_end"], ps["seg_bound"])
            g.append(v_k - _envelope_sx(s_k, *seg, None, ps["decel_lim"]))
            g.append(v_k - _envelope_sx(s_k, *seg, ps["stop_point"], ps["decel"]) - sc)
            g.append(v_k + s0)
            g.append(s_k + ps["headway"] * v_k)
            g.append(s_k)
            g.append(ca.sqrt(alpha_lon**2 + alpha_lat**2 + WAKE_EPS_MPS2**2) - sw)
            f += wt["wrist"] * dt * (alpha_lon**2 + alpha_lat**2)
            f += wt["soft_l1"] * (sc + s0) + wt["soft_l2"] * (sc**2 + s0**2)
            f += wt["wake_l1"] * sw + wt["wake_l2"] * sw**2
            x_prev = x
        se = w[self.ise]
        g.append(x_prev[S] + se)
        f += wt["eta_slack"] * se**2 + wt["terminal_speed"] * (x_prev[V] - ps["v_ref"]) ** 2
        g_all = ca.vertcat(*g)
        nlp = {"x": w, "p": p, "f": f, "g": g_all}
        opts: dict[str, Any] = {"print_time": False}
        if self.solver_name == "ipopt":
            opts.update(
                {
                    "ipopt": {
                        "print_level": 0,
                        "sb": "yes",
                        "max_iter": 200,
                        "tol": 1e-6,
                        "warm_start_init_point": "yes",
                        "warm_start_bound_push": 1e-6,
                        "warm_start_mult_bound_push": 1e-6,
                        "mu_init": 1e-3,
                    }
                }
            )
            opts.update(self.solver_options)
            return ca.nlpsol("mpc_ipopt", "ipopt", nlp, opts)
        lam_f = ca.SX.sym("lam_f")
        lam_g = ca.SX.sym("lam_g", self.ng)
        # Gauss–Newton-type Hessian: the cost's (convex quadratic) plus the curvature of the
        # convex constraint rows — the speed envelope (concave pieces, so −v_env'' ≥ 0) and,
        # in the physical wrist form where α is linear in the variables, the wake row's
        # sqrt(α_lon² + α_lat²). The dynamics' v²κ curvature (either sign) is left out, so
        # every QP stays convex.
        rows = [self.g_limit, self.g_comfort] + ([self.g_wake] if not feed else [])
        rows_idx = np.concatenate(rows)
        lagr = lam_f * f + ca.dot(lam_g[rows_idx.tolist()], g_all[rows_idx.tolist()])
        hess = ca.hessian(lagr, w)[0] + HESSIAN_PROX * ca.SX.eye(self.nw)
        opts["hess_lag"] = ca.Function(
            "gn_hess", [w, p, lam_f, lam_g], [hess], ["x", "p", "lam_f", "lam_g"], ["hess"]
        )
        opts.update(
            {
                "max_iter": self.max_sqp_iter,
                "tol_pr": 1e-5,
                "tol_du": 1e-4,
                "min_step_size": 1e-10,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "error_on_fail": False,
            }
        )
        if self.solver_name == "sqp-qrqp":
            opts["qpsol"] = "qrqp"
            opts["qpsol_options"] = {
                "print_iter": False,
                "print_header": False,
                "print_info": False,
                "error_on_fail": False,
                "max_iter": QRQP_MAX_ITER,
            }
        else:
            opts["qpsol"] = "osqp"
            opts["qpsol_options"] = {
                "osqp": {
                    "verbose": False,
                    "eps_abs": 1e-4,
                    "eps_rel": 1e-4,
                    "polish": False,
                    "max_iter": 4000,
                },
                "error_on_fail": False,
                "warm_start_primal": True,
                "warm_start_dual": True,
            }
        opts.update(self.solver_options)
        return ca.nlpsol("mpc_sqp", "sqpmethod", nlp, opts)

    # -- one step ----------------------------------------------------------------------------
    def _pack_segments(self, problem: StepProblem) -> dict[str, np.ndarray]:
        m = self.segment_slots
        nl = problem.nonlinear
        order = np.argsort(problem.seg_start)
        st, en, bd = problem.seg_start[order], problem.seg_end[order], problem.seg_bound[order]
        ks, ke, kp = nl.kappa_start[order], nl.kappa_end[order], nl.seg_kappa[order]
        if st.size > m:
            rest = slice(m - 1, None)
            worst = m - 1 + int(np.argmax(np.abs(kp[rest])))
            st = np.append(st[: m - 1], st[rest].min())
            en = np.append(en[: m - 1], np.inf)
            bd = np.append(bd[: m - 1], bd[rest].min())
            ks = np.append(ks[: m - 1], ks[rest].min())
            ke = np.append(ke[: m - 1], np.inf)
            kp = np.append(kp[: m - 1], kp[worst])
        pad = m - st.size
        out = {
            "seg_start": np.append(st, np.full(pad, np.inf)),
            "seg_end": np.append(en, np.full(pad, np.inf)),
            "seg_bound": np.append(bd, np.full(pad, np.inf)),
            "k_start": np.append(ks, np.full(pad, np.inf)),
            "k_end": np.append(ke, np.full(pad, np.inf)),
            "kappa": np.append(kp, np.zeros(pad)),
        }
        return {k: np.clip(v, -CA_BIG, CA_BIG) for k, v in out.items()}

    def _params(self, problem: StepProblem) -> np.ndarray:
        p = np.zeros(self.np_)
        sl = self.p_slices
        p[sl["x0"]] = np.concatenate([problem.x0, problem.nonlinear.lat0])
        for k, v in self._pack_segments(problem).items():
            p[sl[k]] = v
        p[sl["stop_point"]] = min(problem.stop_point, CA_BIG)
        p[sl["decel"]] = problem.decel_mps2
        p[sl["decel_lim"]] = problem.decel_limit_mps2
        p[sl["headway"]] = problem.headway_s
        p[sl["v_ref"]] = problem.v_ref
        p[sl["weights"]] = [problem.weights[k] for k in PARAM_WEIGHTS]
        return p

    def _bounds(self, problem: StepProblem) -> tuple[np.ndarray, ...]:
        lbx = np.full(self.nw, -np.inf)
        ubx = np.full(self.nw, np.inf)
        lbx[self.iu] = problem.u_lo
        ubx[self.iu] = problem.u_hi
        for cols in (self.isc, self.is0, self.isw):
            lbx[cols] = 0.0
        lbx[self.ise] = 0.0
        lbg = np.full(self.ng, -np.inf)
        ubg = np.zeros(self.ng)
        lbg[self.g_dyn.ravel()] = 0.0
        lbg[self.g_jerk] = -problem.du_max
        ubg[self.g_jerk] = problem.du_max
        ubg[self.g_limit] = np.where(problem.limit_on, problem.nonlinear.lim_relax, np.inf)
        ubg[self.g_comfort] = np.where(problem.comfort_on, 0.0, np.inf)
        lbg[self.g_vmin] = np.where(problem.vmin_on, 0.0, -np.inf)
        ubg[self.g_vmin] = np.inf
        ubg[self.g_wake] = problem.wake_bound
        ubg[self.g_gap] = np.where(problem.gap_rhs >= BIG, np.inf, problem.gap_rhs)
        ubg[self.g_stop] = np.where(problem.stop_on, problem.stop_rel, np.inf)
        lbg[self.g_eta] = -np.inf if problem.s_req_rel <= -BIG else problem.s_req_rel
        ubg[self.g_eta] = np.inf
        return lbx, ubx, lbg, ubg

    def _initial_guess(self, problem: StepProblem) -> np.ndarray:
        """The last solve's solution shifted one period (after a success), else the
        consistent restart point of :meth:`_rollout_guess`."""
        w0 = np.zeros(self.nw)
        if self._last_w is not None:
            old = self._last_w
            x_old = old[self.ix]
            x_new = np.empty_like(x_old)
            x_new[:-1] = x_old[1:]
            x_new[-1] = x_old[-1]
            x_new[-1, :NX] = problem.model.step(x_old[-1, :NX], old[self.iu[-1]])
            x_new[:, S] -= x_old[0, S]
            w0[self.ix] = x_new
            for cols in (self.iu, self.isc, self.is0, self.isw):
                w0[cols[:-1]] = old[cols[1:]]
                w0[cols[-1]] = old[cols[-1]]
            w0[self.ise] = old[self.ise]
            return w0
        return self._rollout_guess(problem)

    def _command_guess(self, problem: StepProblem) -> np.ndarray:
        """Commands u_0..u_{N−1} (m/s²) to restart from: the linear MPC's plan for the same
        step (option ``restart="linear"``), else the last applied plan shifted to now (its
        last command held) or, without one, holding the current acceleration; clipped
        in turn to the command and jerk bounds along the lag's response."""
        n = self.horizon_steps
        u = np.full(n, float(problem.x0[A]))
        plan = self._plan
        if self._linear is not None:
            # the linear MPC's plan on the same step: robust, and close to the NLP's
            self._linear._prepare(problem)
            lin = self._linear._solve(problem)
            if lin is not None and np.all(np.isfinite(lin.u_mps2)):
                plan = lin
        if plan is not None:
            i = int(round((problem.time_s - plan.time_s) / self.period_s))
            if 0 <= i < n:
                rest = plan.u_mps2[i:]
                u[: rest.size] = rest
                u[rest.size :] = rest[-1]
        e = float(problem.model.a_d[A, A])
        a = float(problem.x0[A])
        du = problem.du_max
        for k in range(n):
            u[k] = min(max(u[k], problem.u_lo, a - du), problem.u_hi, a + du)
            a = e * a + (1.0 - e) * u[k]
        return u

    def _rollout_guess(self, problem: StepProblem) -> np.ndarray:
        """A consistent start (after a fallback, a hold or at a trip's start): the command
        guess rolled out from the current state through the NLP's own model, both axes, and
        the soft rows' slacks set so they hold — never a stale, possibly infeasible iterate."""
        n = self.horizon_steps
        model = problem.model
        nl = problem.nonlinear
        u = self._command_guess(problem)
        lon = model.rollout(problem.x0, u)  # x_0..x_N
        kappa = curvature_profile(
            lon[:, S], nl.kappa_start, nl.kappa_end, nl.seg_kappa, nl.curve_transition_m
        )
        a_lat = lon[:, V] ** 2 * kappa
        lat = np.empty((n + 1, 2))
        lat[0] = nl.lat0
        for k in range(n):
            lat[k + 1] = model.lat_a_d @ lat[k] + model.lat_b_d * a_lat[k]
        w0 = np.zeros(self.nw)
        w0[self.iu] = u
        w0[self.ix[:, :NX]] = lon[1:]
        w0[self.ix[:, NX:]] = lat[1:]
        alpha = lon[1:] @ model.wrist_row
        alpha_lat = lat[1:] @ model.lat_row + model.lat_feedthrough * a_lat[1:]
        mag = np.sqrt(alpha**2 + alpha_lat**2 + WAKE_EPS_MPS2**2)
        w0[self.isw] = np.maximum(mag - problem.wake_bound, 0.0)
        w0[self.is0] = np.maximum(-lon[1:, V], 0.0)
        w0[self.ise] = max(problem.s_req_rel - lon[-1, S], 0.0)
        return w0

    def _shift_duals(self, lam: np.ndarray, blocks: list[np.ndarray]) -> np.ndarray:
        out = lam.copy()
        for rows in blocks:
            out[rows[:-1]] = lam[rows[1:]]
        return out

    def _time_budget_s(self) -> float | None:
        """The shared option ``time_budget_s`` (s; 0 or absent: none)."""
        budget = getattr(self.options, "time_budget_s", None)
        return float(budget) if budget else None

    def _classify(self, status: str, elapsed_s: float) -> str:
        """Failure category of a solver exit: ``time_limit`` (over the budget),
        ``iteration_limit``, ``infeasible`` or ``numerical``."""
        budget = self._time_budget_s()
        low = status.lower()
        if budget is not None and elapsed_s > budget:
            return "time_limit"
        if "infeasib" in low:
            return "infeasible"
        if "maximum_iter" in low or "max_iter" in low:
            return "iteration_limit"
        if "time" in low or "cpu" in low:
            return "time_limit"
        return "numerical"

    def _reset_solver(self) -> None:
        """Start of a trip: drop the built CasADi solvers (CasADi's sqpmethod keeps memory
        between calls, so a reused object would not repeat a trip bit for bit); they are
        rebuilt on the first solve."""
        self._solvers = None
        if self._linear is not None:
            self._linear.reset()

    def _prepare(self, problem: StepProblem) -> None:
        key = problem.model.key
        if self._solvers is None:  # dropped by a snapshot: rebuilt here
            self._solvers = {}
        if self.options.restart == "linear" and self._linear is None:
            shared = {k: getattr(self.options, k) for k in MpcOptions.model_fields}
            self._linear = OsqpMPC(OsqpOptions(**shared))
        if key not in self._solvers:
            self._solvers[key] = self._build(problem.model)
            self._reset_warm_start()

    def _solve(self, problem: StepProblem) -> Plan | None:
        solver = self._solvers[problem.model.key]
        p = self._params(problem)
        lbx, ubx, lbg, ubg = self._bounds(problem)
        args: dict[str, Any] = {
            "x0": self._initial_guess(problem),
            "p": p,
            "lbx": lbx,
            "ubx": ubx,
            "lbg": lbg,
            "ubg": ubg,
        }
        if self._last_lam_g is not None and self._last_lam_x is not None:
            g_blocks = [
                self.g_dyn,
                self.g_jerk,
                self.g_limit,
                self.g_comfort,
                self.g_vmin,
                self.g_gap,
                self.g_stop,
                self.g_wake,
            ]
            x_blocks = [self.ix, self.iu, self.isc, self.is0, self.isw]
            args["lam_g0"] = self._shift_duals(self._last_lam_g, g_blocks)
            args["lam_x0"] = self._shift_duals(self._last_lam_x, x_blocks)
        t0 = perf_counter()
        res = solver(**args)
        elapsed = perf_counter() - t0
        stats = solver.stats()
        status = str(stats.get("return_status", "unknown"))
        w_opt = np.asarray(res["x"]).ravel()
        ok = bool(stats.get("success", False))
        if not ok and status in ACCEPTABLE_STATUSES and np.all(np.isfinite(w_opt)):
            g_val = np.asarray(res["g"]).ravel()
            viol = np.max(np.maximum(np.maximum(lbg - g_val, g_val - ubg), 0.0))
            ok = bool(viol <= ACCEPT_VIOLATION)
            status = f"{status} (accepted)" if ok else status
        budget = self._time_budget_s()
        if budget is not None and elapsed > budget:
            ok = False
        if not ok:
            category = self._classify(status, elapsed)
            self._last_failure = f"{category}: casadi {self.solver_name}: {status}"
            self._reset_warm_start()
            return None
        self._last_w = w_opt
        self._last_lam_g = np.asarray(res["lam_g"]).ravel()
        self._last_lam_x = np.asarray(res["lam_x"]).ravel()
        x = np.empty((self.horizon_steps + 1, NX))
        x[0] = problem.x0
        x[1:] = w_opt[self.ix[:, :NX]]
        return Plan(
            time_s=problem.time_s,
            position_m=problem.position_m,
            u_mps2=w_opt[self.iu].copy(),
            x=x,
            iterations=int(stats.get("iter_count", -1)),
            status=status,
        )
