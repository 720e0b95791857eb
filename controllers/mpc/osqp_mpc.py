"""Linear MPC of the longitudinal axis as a sparse QP solved by OSQP (registry: ``mpc-osqp``).

Decision variables (sparse, non-condensed), N = horizon_s / period_s::

    x_0..x_N   states [s, v, a, x_w, ẋ_w] (s relative to the ego's position now)
    u_0..u_{N−1}   acceleration commands (m/s²)
    σ_c, σ_0, σ_w (k = 1..N)   slacks of the comfort envelope, v ≥ 0, wake bound
    σ_e   ETA slack (m)

Cost (½ zᵀPz + qᵀz), with τ the lag and C the wrist row of :mod:`controllers.mpc.model`::

    Σ_k w_jerk · j_k² · τ(1 − e^{−2Δt/τ})/2     the jerk² integrated exactly over each period,
                                                 j_k = (u_k − a_k)/τ (it decays as e^{−t/τ})
  + Σ_k w_wrist · Δt · (C x_{k+1})²              predicted wrist acceleration²
  + w_eta · σ_e²  +  w_term · (v_N − v_ref)²     schedule: ETA shortfall, terminal speed
  + Σ_k l1 · σ + l2 · σ²                         exact (L1) penalties of the soft constraints

Constraints::

    x_0 = measured;  x_{k+1} = A_d x_k + B_d u_k                    (exact ZOH, hard)
    u_lo ≤ u_k ≤ u_hi;  |u_k − a_k| ≤ j_max τ                       (accel and jerk, hard)
    s_k ≤ stop bound                                                 (stop lines, hard)
    v_k − h_k s_k ≤ v_lim(ŝ_k) − h_k ŝ_k                             (limit envelope, hard*)
    s_k + T_h v_k ≤ s_lead,k − g_0                                   (gap to lead, hard*)
    v_k − g_k s_k − σ_c ≤ v_env(ŝ_k) − g_k ŝ_k                       (comfort envelope, soft)
    v_k + σ_0 ≥ 0                                                    (soft)
    |C x_k| ≤ wake threshold × margin + σ_w                          (soft)
    s_N + σ_e ≥ s_req;  σ ≥ 0
    (* relaxed to what braking as hard as allowed achieves where nothing can keep them)

Both envelopes are linearised at the previous plan's shifted positions ŝ_k (tangent slopes
g_k, h_k ≤ 0), so the QP keeps them to first order in the position error. The problem is set
up once; each step updates q, l, u and the changed matrix values in place (``OSQP.update``:
the envelope slopes when one has moved by more than :data:`SLOPE_TOL`, headway and
level-dependent weights when the level changes) and warm-starts from the previous
primal/dual solution shifted by one period.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp
from pydantic import Field

from controllers.mpc.base import MpcBase, Plan
from controllers.mpc.model import NX, XW, A, LinearModel, S, V
from controllers.mpc.options import MpcOptions
from controllers.mpc.problem import BIG, StepProblem, limit_row_rhs

#: OSQP settings: absolute and relative tolerance 1e-3 keep the first move's error below the
#: car IMU's noise (0.02 m/s²) and the p95 solve time under the 2 ms target in the env
#: (measurements: the README's benchmark table, ``sleepcruise bench mpc``); pass
#: ``osqp_settings={"eps_abs": 1e-4, "eps_rel": 3e-4}`` for a tighter solve. No polishing
#: (it rarely pays here); warm start shifted.
DEFAULT_OSQP_SETTINGS: dict[str, Any] = {
    "eps_abs": 1e-3,
    "eps_rel": 1e-3,
    "eps_prim_inf": 1e-5,
    "eps_dual_inf": 1e-5,
    "max_iter": 4000,
    "polishing": False,
    "warm_starting": True,
    "check_termination": 10,
    "adaptive_rho": True,
    "verbose": False,
    "scaling": 10,
}
OK_STATUSES = ("solved", "solved inaccurate")
#: OSQP status → fallback category (:data:`controllers.mpc.base.FALLBACK_CATEGORIES`); any
#: other failed status counts as ``numerical``
STATUS_CATEGORY: dict[str, str] = {
    "primal infeasible": "infeasible",
    "primal infeasible inaccurate": "infeasible",
    "dual infeasible": "infeasible",
    "dual infeasible inaccurate": "infeasible",
    "maximum iterations reached": "iteration_limit",
    "run time limit reached": "time_limit",
}
#: envelope slopes (1/s) in the matrix are renewed only when one moved by more than this:
#: each renewal makes OSQP refactor its KKT matrix
SLOPE_TOL = 0.05
#: state magnitudes used to scale the QP's variables (s, v, a, x_w, ẋ_w)
STATE_SCALE = np.array([10.0, 10.0, 1.0, 0.01, 0.1])


class _Pattern:
    """Sparse matrix entries keyed by (row, col), accumulated, with positions in CSC data.

    Entries are stored for the scaled variables z = D z̃: a column c is multiplied by D_c
    (and, for a Hessian, row r by D_r too).
    """

    def __init__(
        self, shape: tuple[int, int], col_scale: np.ndarray, *, hessian: bool = False
    ) -> None:
        self.shape = shape
        self.col_scale = col_scale
        self.hessian = hessian
        self.entries: dict[tuple[int, int], float] = {}

    def add(self, r: int, c: int, v: float) -> None:
        v = float(v) * self.col_scale[c]
        if self.hessian:
            v *= self.col_scale[r]
        self.entries[(r, c)] = self.entries.get((r, c), 0.0) + v

    def csc(self) -> tuple[sp.csc_matrix, dict[tuple[int, int], int]]:
        keys = list(self.entries)
        rows = np.array([k[0] for k in keys], dtype=np.int64)
        cols = np.array([k[1] for k in keys], dtype=np.int64)
        order = np.lexsort((rows, cols))
        rows, cols = rows[order], cols[order]
        vals = np.array([self.entries[keys[i]] for i in order])
        indptr = np.zeros(self.shape[1] + 1, dtype=np.int64)
        np.add.at(indptr, cols + 1, 1)
        indptr = np.cumsum(indptr)
        mat = sp.csc_matrix((vals, rows, indptr), shape=self.shape)
        pos = {(int(r), int(c)): i for i, (r, c) in enumerate(zip(rows, cols, strict=True))}
        return mat, pos


class OsqpOptions(MpcOptions):
    """:class:`MpcOptions` plus ``osqp_settings``, OSQP settings merged over
    :data:`DEFAULT_OSQP_SETTINGS` (not settable from a spec string)."""

    osqp_settings: dict[str, Any] = Field(default_factory=dict)


class OsqpMPC(MpcBase):
    """Linear MPC in OSQP (see module docstring). Options: :class:`OsqpOptions`."""

    name = "mpc-osqp"
    options_model = OsqpOptions
    _unpicklable_attrs = ("_solver",)

    def __init__(self, options: OsqpOptions | None = None, **kwargs: Any) -> None:
        self._solver: osqp.OSQP | None = None
        self._built_key: tuple | None = None
        self._lim_slope: np.ndarray | None = None
        self._env_slope: np.ndarray | None = None
        super().__init__(options, **kwargs)
        assert isinstance(self.options, OsqpOptions)
        self.osqp_settings = {**DEFAULT_OSQP_SETTINGS, **self.options.osqp_settings}
        if self.options.time_budget_s > 0.0:
            self.osqp_settings["time_limit"] = self.options.time_budget_s

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        self._built_key = None  # rebuilt on the next solve

    def _reset_solver(self) -> None:
        self._solver = None
        self._built_key = None

    def _reset_warm_start(self) -> None:
        self._last_z: np.ndarray | None = None
        self._last_y: np.ndarray | None = None

    # -- problem layout ----------------------------------------------------------------------
    def _layout(self) -> None:
        n = self.horizon_steps
        self.ix = np.arange((n + 1) * NX).reshape(n + 1, NX)
        o = (n + 1) * NX
        self.iu = np.arange(o, o + n)
        o += n
        self.isc = np.arange(o, o + n)
        o += n
        self.is0 = np.arange(o, o + n)
        o += n
        self.isw = np.arange(o, o + n)
        o += n
        self.ise = o
        self.nz = o + 1
        # Typical magnitudes (variable z = D z̃, OSQP sees z̃ = O(1)): s 10 m, v 10 m/s,
        # a 1 m/s², wrist x 1 cm, wrist ẋ 0.1 m/s, u 1 m/s², slacks 1, ETA slack 10 m.
        d = np.ones(self.nz)
        d[self.ix[:, S]] = STATE_SCALE[S]
        for j in range(NX):
            d[self.ix[:, j]] = STATE_SCALE[j]
        d[self.ise] = 10.0
        self.d = d
        r = 0
        self.r_init = np.arange(r, r + NX)
        r += NX
        self.r_dyn = np.arange(r, r + n * NX).reshape(n, NX)
        r += n * NX
        blocks = {}
        for name in ("jerk", "ubox", "limit", "comfort", "vmin", "gap", "stop", "wlo", "whi"):
            blocks[name] = np.arange(r, r + n)
            r += n
        self.rb = blocks
        self.r_slack = np.arange(r, r + 3 * n + 1)
        r += 3 * n + 1
        self.r_eta = r
        self.m = r + 1

    def _build(self, problem: StepProblem) -> None:
        """Set the QP up once for this model (sparsity fixed; values updated per step)."""
        self._layout()
        n = self.horizon_steps
        model = problem.model
        a_mat = _Pattern((self.m, self.nz), self.d)
        ix, iu = self.ix, self.iu
        for j in range(NX):
            a_mat.add(self.r_init[j], ix[0, j], 1.0)
        for k in range(n):
            for i in range(NX):
                r = self.r_dyn[k, i]
                a_mat.add(r, ix[k + 1, i], 1.0)
                for j in range(NX):
                    if model.a_d[i, j] != 0.0:
                        a_mat.add(r, ix[k, j], -model.a_d[i, j])
                a_mat.add(r, iu[k], -model.b_d[i])
            rb = self.rb
            a_mat.add(rb["jerk"][k], iu[k], 1.0)
            a_mat.add(rb["jerk"][k], ix[k, A], -1.0)
            a_mat.add(rb["ubox"][k], iu[k], 1.0)
            kk = k + 1
            a_mat.add(rb["limit"][k], ix[kk, V], 1.0)
            a_mat.add(rb["limit"][k], ix[kk, S], 0.0)  # −h_k, set per step
            a_mat.add(rb["comfort"][k], ix[kk, V], 1.0)
            a_mat.add(rb["comfort"][k], ix[kk, S], 0.0)  # −g_k, set per step
            a_mat.add(rb["comfort"][k], self.isc[k], -1.0)
            a_mat.add(rb["vmin"][k], ix[kk, V], 1.0)
            a_mat.add(rb["vmin"][k], self.is0[k], 1.0)
            a_mat.add(rb["gap"][k], ix[kk, S], 1.0)
            a_mat.add(rb["gap"][k], ix[kk, V], problem.headway_s)
            a_mat.add(rb["stop"][k], ix[kk, S], 1.0)
            for j in (A, XW, XW + 1):
                a_mat.add(rb["wlo"][k], ix[kk, j], model.wrist_row[j])
                a_mat.add(rb["whi"][k], ix[kk, j], model.wrist_row[j])
            a_mat.add(rb["wlo"][k], self.isw[k], 1.0)
            a_mat.add(rb["whi"][k], self.isw[k], -1.0)
        slack_cols = np.concatenate([self.isc, self.is0, self.isw, [self.ise]])
        for r, c in zip(self.r_slack, slack_cols, strict=True):
            a_mat.add(r, c, 1.0)
        a_mat.add(self.r_eta, ix[n, S], 1.0)
        a_mat.add(self.r_eta, self.ise, 1.0)
        a_csc, a_pos = a_mat.csc()
        self.a_idx_slope = np.array(
            [
                a_pos[(self.rb[name][k], ix[k + 1, S])]
                for name in ("limit", "comfort")
                for k in range(n)
            ]
        )
        self.a_idx_headway = np.array([a_pos[(self.rb["gap"][k], ix[k + 1, V])] for k in range(n)])

        p_csc, self.p_pos = self._p_pattern(problem).csc()
        self.p_data = p_csc.data.copy()
        self._weights_key = self._weights_tuple(problem)
        self._headway = problem.headway_s

        self._lim_slope = None
        self._choose_slopes(problem)
        self.q = np.zeros(self.nz)
        self._fill_q(problem)
        self.l = np.full(self.m, -np.inf)
        self.u = np.full(self.m, np.inf)
        self.l[self.r_dyn.ravel()] = 0.0
        self.u[self.r_dyn.ravel()] = 0.0
        self.l[self.r_slack] = 0.0
        self._fill_bounds(problem)
        a_csc.data[self.a_idx_slope] = self._slope_values()
        self.a_data = a_csc.data.copy()
        solver = osqp.OSQP()
        solver.setup(p_csc, self.q, a_csc, self.l, self.u, **self.osqp_settings)
        self._solver = solver
        self._built_key = model.key
        self._reset_warm_start()

    def _slope_values(self) -> np.ndarray:
        """A's entries −h_k (limit rows) then −g_k (comfort rows) in use, scaled."""
        d_s = self.d[self.ix[1:, S]]
        return np.concatenate([-self._lim_slope * d_s, -self._env_slope * d_s])

    def _choose_slopes(self, problem: StepProblem) -> bool:
        """Take the problem's envelope slopes if any moved by more than :data:`SLOPE_TOL`
        (then A changes and OSQP refactors); else keep the slopes in use — the rows stay
        tangent-through-the-point linearisations, at ŝ_k exact. True if they changed."""
        new_h, new_g = problem.linear.lim_slope, problem.linear.env_slope
        if (
            self._lim_slope is None
            or np.max(np.abs(new_h - self._lim_slope)) > SLOPE_TOL
            or np.max(np.abs(new_g - self._env_slope)) > SLOPE_TOL
        ):
            self._lim_slope = new_h.copy()
            self._env_slope = new_g.copy()
            return True
        return False

    def _jerk_factor(self, model: LinearModel) -> float:
        """∫₀^Δt (j e^{−t/τ})² dt / j² = τ(1 − e^{−2Δt/τ})/2 (s), the exact integral."""
        tau = model.actuator_lag_s
        return tau * (1.0 - np.exp(-2.0 * self.period_s / tau)) / 2.0

    def _p_pattern(self, problem: StepProblem) -> _Pattern:
        n = self.horizon_steps
        w = problem.weights
        model = problem.model
        tau = model.actuator_lag_s
        p_mat = _Pattern((self.nz, self.nz), self.d, hessian=True)
        cj = w["jerk"] * self._jerk_factor(model) / tau**2
        cw = w["wrist"] * self.period_s
        c = model.wrist_row
        for k in range(n):
            a_i, u_i = self.ix[k, A], self.iu[k]
            p_mat.add(a_i, a_i, 2.0 * cj)
            p_mat.add(u_i, u_i, 2.0 * cj)
            p_mat.add(a_i, u_i, -2.0 * cj)
            idx = (A, XW, XW + 1)
            for ii, i in enumerate(idx):
                for j in idx[ii:]:
                    p_mat.add(self.ix[k + 1, i], self.ix[k + 1, j], 2.0 * cw * c[i] * c[j])
        p_mat.add(self.ix[n, V], self.ix[n, V], 2.0 * w["terminal_speed"])
        for cols, l2 in (
            (self.isc, w["soft_l2"]),
            (self.is0, w["soft_l2"]),
            (self.isw, w["wake_l2"]),
        ):
            for col in cols:
                p_mat.add(col, col, 2.0 * l2)
        p_mat.add(self.ise, self.ise, 2.0 * w["eta_slack"])
        return p_mat

    @staticmethod
    def _weights_tuple(problem: StepProblem) -> tuple[float, ...]:
        return tuple(sorted(problem.weights.items()))

    def _fill_q(self, problem: StepProblem) -> None:
        w = problem.weights
        q = self.q
        q[:] = 0.0
        q[self.ix[-1, V]] = -2.0 * w["terminal_speed"] * problem.v_ref
        q[self.isc] = w["soft_l1"]
        q[self.is0] = w["soft_l1"]
        q[self.isw] = w["wake_l1"]
        q *= self.d

    def _fill_bounds(self, problem: StepProblem) -> None:
        lo, up, rb = self.l, self.u, self.rb
        lin = problem.linear
        lo[self.r_init] = problem.x0
        up[self.r_init] = problem.x0
        lo[rb["jerk"]] = -problem.du_max
        up[rb["jerk"]] = problem.du_max
        lo[rb["ubox"]] = problem.u_lo
        up[rb["ubox"]] = problem.u_hi
        lim_rhs = limit_row_rhs(lin.lim_v, self._lim_slope, lin.s_lin, lin.s_greedy, lin.v_greedy)
        lim_ok = problem.limit_on & (lin.lim_v < BIG)
        up[rb["limit"]] = np.where(lim_ok, lim_rhs, np.inf)
        rhs = lin.env_v - self._env_slope * lin.s_lin
        up[rb["comfort"]] = np.where(problem.comfort_on & (lin.env_v < BIG), rhs, np.inf)
        lo[rb["vmin"]] = np.where(problem.vmin_on, 0.0, -np.inf)
        up[rb["gap"]] = np.where(problem.gap_rhs >= BIG, np.inf, problem.gap_rhs)
        up[rb["stop"]] = np.where(problem.stop_on, problem.stop_rel, np.inf)
        lo[rb["wlo"]] = -problem.wake_bound
        up[rb["whi"]] = problem.wake_bound
        lo[self.r_eta] = -np.inf if problem.s_req_rel <= -BIG else problem.s_req_rel

    # -- one step ----------------------------------------------------------------------------
    def _prepare(self, problem: StepProblem) -> None:
        if self._solver is None or self._built_key != problem.model.key:
            self._build(problem)
            self._fresh = True

    def _solve(self, problem: StepProblem) -> Plan | None:
        if not getattr(self, "_fresh", False):
            self._update(problem)
        self._fresh = False
        solver = self._solver
        assert solver is not None
        if self._last_z is not None:
            z0, y0 = self._shifted_warm_start(problem)
            solver.warm_start(x=z0 / self.d, y=y0)
        res = solver.solve(raise_error=False)
        status = str(res.info.status)
        if status not in OK_STATUSES:
            self._last_failure = f"{STATUS_CATEGORY.get(status, 'numerical')}: osqp {status}"
            self._reset_warm_start()
            return None
        z = np.array(res.x, copy=True) * self.d
        self._last_z = z
        self._last_y = np.array(res.y, copy=True)
        return Plan(
            time_s=problem.time_s,
            position_m=problem.position_m,
            u_mps2=z[self.iu].copy(),
            x=z[self.ix].copy(),
            iterations=int(res.info.iter),
            status=status,
        )

    def _update(self, problem: StepProblem) -> None:
        solver = self._solver
        assert solver is not None
        key = self._weights_tuple(problem)
        if key != self._weights_key:
            p_csc, _ = self._p_pattern(problem).csc()
            self.p_data = p_csc.data.copy()
            solver.update(Px=self.p_data)
            self._weights_key = key
        slopes_changed = self._choose_slopes(problem)
        self._fill_q(problem)
        self._fill_bounds(problem)
        ax_vals = [self._slope_values()] if slopes_changed else []
        ax_idx = [self.a_idx_slope] if slopes_changed else []
        if problem.headway_s != self._headway:
            ax_vals.append(np.full(self.horizon_steps, problem.headway_s) * self.d[self.ix[1:, V]])
            ax_idx.append(self.a_idx_headway)
            self._headway = problem.headway_s
        vals = np.concatenate(ax_vals) if ax_vals else np.empty(0)
        idx = np.concatenate(ax_idx) if ax_idx else np.empty(0, dtype=np.int64)
        if vals.size and np.any(self.a_data[idx] != vals):
            self.a_data[idx] = vals
            solver.update(q=self.q, l=self.l, u=self.u, Ax=vals, Ax_idx=idx)
        else:
            solver.update(q=self.q, l=self.l, u=self.u)

    def _shifted_warm_start(self, problem: StepProblem) -> tuple[np.ndarray, np.ndarray]:
        """Previous primal/dual solution moved one period on (s re-based on the new origin)."""
        z_old, y_old = self._last_z, self._last_y
        assert z_old is not None and y_old is not None
        z = z_old.copy()
        x_old = z_old[self.ix]
        x_new = np.empty_like(x_old)
        x_new[:-1] = x_old[1:]
        u_old = z_old[self.iu]
        x_new[-1] = problem.model.a_d @ x_old[-1] + problem.model.b_d * u_old[-1]
        x_new[:, S] -= x_old[1, S]
        x_new[0] = problem.x0
        z[self.ix] = x_new
        for cols in (self.iu, self.isc, self.is0, self.isw):
            z[cols[:-1]] = z_old[cols[1:]]
        y = y_old.copy()
        y[self.r_dyn[:-1]] = y_old[self.r_dyn[1:]]
        for rows in self.rb.values():
            y[rows[:-1]] = y_old[rows[1:]]
        return z, y
