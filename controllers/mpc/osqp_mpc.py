"""Linear MPC of the longitudinal axis as a sparse QP solved by OSQP (registry: ``mpc-osqp``).

The horizon's N = horizon_s / period_s periods are grouped into M *input blocks* of L_j
periods each (option ``blocking``, :func:`controllers.mpc.problem.input_blocks`:
``"graded"``, the default, keeps the first :data:`~controllers.mpc.problem.FINE_STEPS`
periods single and lengthens the blocks further out, M = 13 for N = 50;
``"full"`` is one period per block, M = N). The command is held over a block. Decision
variables (sparse, non-condensed), at the block boundaries (nodes) j = 0..M::

    X_0..X_M   states [s, v, a, x_w, ẋ_w] at the nodes (s relative to the ego's position now)
    U_1..U_M   acceleration command held over block j (m/s²)
    σ_c, σ_0, σ_w (j = 1..M)   slacks of the comfort envelope, v ≥ 0, wake bound
    σ_e   ETA slack (m)

The node dynamics are the exact ZOH model over L_j periods (X_j = A_d^L X_{j−1} + Σ_{i<L}
A_d^i B_d U_j), so the prediction equals the simulated lag + wrist response at every period.

Cost (½ zᵀPz + qᵀz), with τ the lag and C the wrist row of :mod:`controllers.mpc.model`::

    Σ_j w_jerk · j_j² · τ(1 − e^{−2 L_j Δt/τ})/2    the jerk² integrated exactly over block j,
                                                  j_j = (U_j − a_{j−1})/τ (it decays as e^{−t/τ})
  + Σ_k w_wrist · Δt · (C x_k)²   k = 1..N            predicted wrist acceleration² at EVERY
                                                  period (inside a block x_k is A^i X + Γ_i U)
  + w_eta · σ_e²  +  w_term · (v_N − v_ref)²        schedule: ETA shortfall, terminal speed
  + Σ_j L_j (l1 · σ + l2 · σ²)                      exact (L1) penalties of the soft rows, each
                                                  node's weighted by the periods it stands for

Constraints, at the nodes (each period for the first :data:`~controllers.mpc.problem.FINE_STEPS`)::

    X_0 = measured;  node dynamics (exact ZOH, hard)
    u_lo ≤ U_j ≤ u_hi;  |U_j − a_{j−1}| ≤ j_max τ                  (accel and jerk, hard; with
                                                                  U held, |u − a| only shrinks
                                                                  inside a block: exact)
    s_j ≤ stop bound                                              (stop lines, hard)
    v_j − h_j s_j ≤ v_lim(ŝ_j) − h_j ŝ_j                          (limit envelope, hard*)
    s_j + T_h v_j ≤ s_lead,j − g_0                                (gap to lead, hard*)
    v_j − g_j s_j − σ_c ≤ v_env(ŝ_j) − g_j ŝ_j                    (comfort envelope, soft)
    v_j + σ_0 ≥ 0                                                 (soft)
    |C X_j| ≤ wake threshold × margin + σ_w                       (soft)
    s_M + σ_e ≥ s_req;  σ ≥ 0
    (* relaxed to what braking as hard as allowed achieves where nothing can keep them)

With ``blocking="full"`` this is exactly the period-by-period QP (every row at every period).

Both envelopes are linearised at the previous plan's shifted positions ŝ (tangent slopes
g, h ≤ 0), so the QP keeps them to first order in the position error. The problem is set up
once per trip; each step writes q, l and u in place (compiled, :func:`_fill_vectors`, which
takes the records :class:`QpVectors`, :class:`NodeGrid`, :class:`StepBounds` and
:class:`controllers.mpc.problem.LinearRows`) and hands them to OSQP (its compiled solver
object directly, no per-call wrapping); the matrices change only when an envelope slope of a
row that is on has moved by more than :data:`SLOPE_TOL`, the headway or the level's weights
change (each a KKT refactorisation).
Each solve warm-starts from the previous primal/dual solution moved on by the time elapsed.
The returned :class:`controllers.mpc.base.Plan` is on the period grid (commands held over
their blocks, states rolled out through the exact model).

Copies (snapshots): the built OSQP solver cannot be copied, and its state is not a function
of this object's arrays alone: each matrix update re-runs OSQP's scaling on data unscaled
from the previous scaling (so the scaled data carry the rounding of every update since the
setup, and the cost scaling the linear cost of that moment), the adaptive ρ moves during
solves, and a solve that is not warm-started (after a fallback or a standstill hold) starts
from the last solve's final iterates. The MPC therefore keeps a :class:`_SolverLog` of the
calls the solver's state depends on — the setup's data, every matrix update with the vector
update before it, and, since the last warm start, that warm start, ρ then and the solves and
updates that followed — and a copy replays it into a fresh solver before its first solve
(:meth:`OsqpMPC._replay`), which then continues bit for bit as the original would (with a
``time_budget_s`` a solve's iterations depend on the wall clock, so no copy can repeat them).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp
from numba import njit
from pydantic import Field

from controllers.mpc.base import MpcBase, Plan
from controllers.mpc.model import NX, VW, XW, A, LinearModel, S, V, rollout_into
from controllers.mpc.options import MpcOptions
from controllers.mpc.problem import (
    BIG,
    RELAX_TOL,
    BlockingName,
    LinearRows,
    StepProblem,
    input_blocks,
    warm_up_kernels,
)

#: OSQP settings: absolute and relative tolerance 1e-3 keep the first move's error below the
#: car IMU's noise (0.02 m/s²) (measurements: docs/performance.md,
#: ``sleepcruise bench mpc``); pass ``osqp_settings={"eps_abs": 1e-4, "eps_rel": 3e-4}`` for
#: a tighter solve. No polishing (it rarely pays here); warm start moved on in time.
#: ``check_termination`` 5 ends a warm-started solve early; the ρ adaptation runs on OSQP's
#: own schedule (each adaptation refactors the small KKT matrix).
DEFAULT_OSQP_SETTINGS: dict[str, Any] = {
    "eps_abs": 1e-3,
    "eps_rel": 1e-3,
    "eps_prim_inf": 1e-5,
    "eps_dual_inf": 1e-5,
    "max_iter": 4000,
    "polishing": False,
    "warm_starting": True,
    "check_termination": 5,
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
#: envelope slopes (1/s) in the matrix are renewed only when one moved by more than this
#: (at nodes up to :data:`SLOPE_TOL_TIME_S` ahead; proportionally more further out, where the
#: plan is re-made many times before it is driven): each renewal makes OSQP refactor its KKT
#: matrix
SLOPE_TOL = 0.05
SLOPE_TOL_TIME_S = 1.0
#: state magnitudes used to scale the QP's variables (s, v, a, x_w, ẋ_w)
STATE_SCALE = np.array([10.0, 10.0, 1.0, 0.01, 0.1])
#: OSQP's infinity (its ``OSQP_INFTY``)
OSQP_INF = 1e30
class _Pattern:
    """Sparse matrix entries keyed by (row, col), accumulated, with positions in CSC data.

    Entries are stored for the scaled variables z = D z̃: a column c is multiplied by D_c
    (and, for a Hessian, row r by D_r too). A Hessian keeps its upper triangle (r ≤ c).
    """

    def __init__(
        self, shape: tuple[int, int], col_scale: np.ndarray, *, hessian: bool = False
    ) -> None:
        self.shape = shape
        self.col_scale = col_scale
        self.hessian = hessian
        self.entries: dict[tuple[int, int], float] = {}

    def add(self, r: int, c: int, v: float) -> None:
        r, c = int(r), int(c)
        v = float(v) * self.col_scale[c]
        if self.hessian:
            v *= self.col_scale[r]
            r, c = min(r, c), max(r, c)
        self.entries[(r, c)] = self.entries.get((r, c), 0.0) + v

    def add_square(self, cols: np.ndarray, row: np.ndarray, coef: float) -> None:
        """Hessian of coef · (row · z[cols])² (upper triangle: 2·coef·row_p·row_q)."""
        for p in range(len(cols)):
            for q in range(p, len(cols)):
                if row[p] != 0.0 and row[q] != 0.0:
                    self.add(cols[p], cols[q], 2.0 * coef * row[p] * row[q])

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
    """:class:`MpcOptions` plus ``blocking`` (the input grid, :func:`input_blocks`) and
    ``osqp_settings``, OSQP settings merged over :data:`DEFAULT_OSQP_SETTINGS` (not settable
    from a spec string)."""

    blocking: BlockingName = "graded"
    osqp_settings: dict[str, Any] = Field(default_factory=dict)


class QpVectors(NamedTuple):
    """The QP's vectors one step writes in place (scaled variables, row order of
    :meth:`OsqpMPC._layout`) and the envelope slopes its matrix holds."""

    q: np.ndarray  # (nz,) linear cost
    lo: np.ndarray  # (m,) lower bounds l
    up: np.ndarray  # (m,) upper bounds u
    lim_h: np.ndarray  # (M,) limit-row slopes h_j in the matrix (1/s)
    env_g: np.ndarray  # (M,) comfort-row slopes g_j in the matrix (1/s)


class NodeGrid(NamedTuple):
    """Where the M block nodes sit (fixed by the layout)."""

    node_k: np.ndarray  # (M,) int64: period index of node j = 1..M (0-based, into (N,) arrays)
    slope_tol: np.ndarray  # (M,) slope change (1/s) that renews a node's matrix entries
    v_end_index: int  # index of v_M in z (the terminal-speed entry of q)


class StepBounds(NamedTuple):
    """The numbers of one :class:`controllers.mpc.problem.StepProblem` the bounds read."""

    x0: np.ndarray  # (5,) measured state [0, v, a, x_w, ẋ_w]
    du_max_mps2: float  # |U_j − a_{j−1}| ≤ du_max (jerk bound × lag)
    u_lo_mps2: float  # command box
    u_hi_mps2: float
    limit_on: np.ndarray  # (N,) bool: rows that can bind (others get infinite bounds)
    comfort_on: np.ndarray
    vmin_on: np.ndarray
    stop_on: np.ndarray
    gap_rhs_m: np.ndarray  # (N,) gap rows' right-hand side (relative m; BIG: no lead)
    stop_rel_m: float  # stop bound (relative m)
    wake_bound_mps2: float  # |C X_j| ≤ wake_bound + σ_w
    s_req_rel_m: float  # ETA row s_M + σ_e ≥ s_req (relative m; −BIG: none)
    q_v_end: float  # terminal-speed entry of q: −2 w_term v_ref (scaled)


@njit(cache=True)
def _fill_vectors(
    vec: tuple, grid: tuple, step: tuple, lin: tuple, renew: bool
) -> bool:  # pragma: no cover - compiled
    """Bounds l, u of one step into ``vec`` (row order of :meth:`OsqpMPC._layout`) and the
    terminal-speed entry of q. ``vec.lim_h``/``vec.env_g`` (per node) are the slopes in the
    matrix: they are first renewed from ``lin.lim_slope``/``lin.env_slope`` if ``renew`` or
    if one moved by more than its node's ``grid.slope_tol`` in a row that is on (an off row
    has infinite bounds, so its coefficient does not matter); returns True when they were
    (the matrix must change).

    The records :class:`QpVectors`, :class:`NodeGrid`, :class:`StepBounds` and
    :class:`controllers.mpc.problem.LinearRows` arrive as plain tuples of their fields, in
    order, and are named again here (a wrong field count fails to compile): numba types a
    plain tuple argument in C, a NamedTuple through Python on every call (about 0.25 µs a
    field, measured: the four records as NamedTuples cost 7.7 µs a call)."""
    vec, grid = QpVectors(*vec), NodeGrid(*grid)
    step, lin = StepBounds(*step), LinearRows(*lin)
    q, lo, up, lim_h, env_g = vec.q, vec.lo, vec.up, vec.lim_h, vec.env_g
    node_k, slope_tol, q_v_index = grid.node_k, grid.slope_tol, grid.v_end_index
    x0, du_max, u_lo, u_hi = step.x0, step.du_max_mps2, step.u_lo_mps2, step.u_hi_mps2
    limit_on, comfort_on, vmin_on, stop_on = (
        step.limit_on, step.comfort_on, step.vmin_on, step.stop_on
    )
    gap_rhs, stop_rel, wake_bound = step.gap_rhs_m, step.stop_rel_m, step.wake_bound_mps2
    s_req_rel, q_v_value = step.s_req_rel_m, step.q_v_end
    lim_v, lim_slope, env_v, env_slope = lin.lim_v, lin.lim_slope, lin.env_v, lin.env_slope
    s_lin, s_g, v_g = lin.s_lin, lin.s_greedy, lin.v_greedy
    inf = OSQP_INF
    mb = node_k.shape[0]  # M nodes
    changed = renew
    if not changed:  # only rows that are on count: an off row's coefficient is irrelevant
        for j in range(mb):
            k = node_k[j]
            lim_row = limit_on[k] and lim_v[k] < BIG
            env_row = comfort_on[k] and env_v[k] < BIG
            tol = slope_tol[j]
            if (lim_row and abs(lim_slope[k] - lim_h[j]) > tol) or (
                env_row and abs(env_slope[k] - env_g[j]) > tol
            ):
                changed = True
                break
    if changed:
        for j in range(mb):
            lim_h[j] = lim_slope[node_k[j]]
            env_g[j] = env_slope[node_k[j]]
    for i in range(NX):
        lo[i] = x0[i]
        up[i] = x0[i]
    r = NX + NX * mb
    for j in range(mb):
        lo[r + j] = -du_max  # jerk
        up[r + j] = du_max
        lo[r + mb + j] = u_lo  # command box
        up[r + mb + j] = u_hi
    r += 2 * mb
    for j in range(mb):
        k = node_k[j]
        # limit envelope (relaxed to hard braking), limit_row_rhs
        if limit_on[k] and lim_v[k] < BIG:
            h = lim_h[j]
            up[r + j] = max(lim_v[k] - h * s_lin[k], v_g[k] - h * s_g[k] + RELAX_TOL)
        else:
            up[r + j] = inf
        lo[r + j] = -inf
        # comfort envelope
        c = r + mb + j
        lo[c] = -inf
        up[c] = env_v[k] - env_g[j] * s_lin[k] if comfort_on[k] and env_v[k] < BIG else inf
        # v ≥ 0 (soft)
        c = r + 2 * mb + j
        lo[c] = 0.0 if vmin_on[k] else -inf
        up[c] = inf
        # gap
        c = r + 3 * mb + j
        lo[c] = -inf
        up[c] = inf if gap_rhs[k] >= BIG else gap_rhs[k]
        # stop line
        c = r + 4 * mb + j
        lo[c] = -inf
        up[c] = stop_rel if stop_on[k] else inf
        # wake bound (two rows)
        c = r + 5 * mb + j
        lo[c] = -wake_bound
        up[c] = inf
        c = r + 6 * mb + j
        lo[c] = -inf
        up[c] = wake_bound
    r += 7 * mb + 3 * mb + 1  # slack rows are constant
    lo[r] = -inf if s_req_rel <= -BIG else s_req_rel
    up[r] = inf
    q[q_v_index] = q_v_value
    return changed


@njit(cache=True)
def _expand_plan(
    a_d, b_d, x0, z, iu, d, lengths, u_out, x_out
):  # pragma: no cover - compiled
    """Commands U_j = z[iu_j] · d[iu_j] (unscaled) held over their blocks (N,) and the exact
    rollout x_0..x_N (N+1, 5) (:func:`controllers.mpc.model.rollout_into`)."""
    k = 0
    for j in range(iu.shape[0]):
        u_j = z[iu[j]] * d[iu[j]]
        for _ in range(lengths[j]):
            u_out[k] = u_j
            k += 1
    rollout_into(a_d, b_d, x0, u_out, x_out)


@njit(cache=True)
def _shift_warm_start(
    z_prev, node_t, shift_s, ds_m, ix, block_cols, d, x0, z_out
):  # pragma: no cover - compiled
    """The previous scaled primal solution moved ``shift_s`` on in time (clamped to the
    horizon): node states interpolated linearly at t_j + shift (the last node held past the
    end), s re-based by the distance ``ds_m`` travelled, X_0 the measured state; block values
    (commands, slacks) taken from the old block that contains t_j + shift."""
    for c in range(z_prev.shape[0]):
        z_out[c] = z_prev[c]
    m = node_t.shape[0] - 1
    shift = min(max(shift_s, 0.0), node_t[m])
    for j in range(1, m + 1):
        t = node_t[j] + shift
        for i in range(NX):
            if t >= node_t[m]:
                val = z_prev[ix[m, i]]
            else:
                p = 0
                while node_t[p + 1] <= t:
                    p += 1
                w = (t - node_t[p]) / (node_t[p + 1] - node_t[p])
                a = z_prev[ix[p, i]]
                val = a + w * (z_prev[ix[p + 1, i]] - a)
            z_out[ix[j, i]] = val
        z_out[ix[j, S]] -= ds_m / d[ix[j, S]]
    for i in range(NX):
        z_out[ix[0, i]] = x0[i] / d[ix[0, i]]
    for g in range(block_cols.shape[0]):
        for j in range(m):
            t = node_t[j] + shift
            p = j
            while p < m - 1 and node_t[p + 1] <= t:
                p += 1
            z_out[block_cols[g, j]] = z_prev[block_cols[g, p]]


@njit(cache=True)
def _shift_dual(y_prev, node_t, shift_s, block_rows, y_out):  # pragma: no cover - compiled
    """The previous dual solution moved ``shift_s`` on: each block's rows take the
    multipliers of the old block that contains t_j + shift (others kept)."""
    for c in range(y_prev.shape[0]):
        y_out[c] = y_prev[c]
    m = node_t.shape[0] - 1
    shift = min(max(shift_s, 0.0), node_t[m])
    for j in range(m):
        t = node_t[j] + shift
        p = j
        while p < m - 1 and node_t[p + 1] <= t:
            p += 1
        if p != j:
            for g in range(block_rows.shape[0]):
                y_out[block_rows[g, j]] = y_prev[block_rows[g, p]]


_WARM = [False]


def _warm_up_once() -> None:
    """Load (or compile) this module's and :mod:`controllers.mpc.problem`'s kernels once per
    process, when the first MPC is made, so no decision pays for it."""
    if _WARM[0]:
        return
    warm_up_kernels()
    mb, n = 2, 3
    f = np.zeros(n)
    on = np.ones(n, dtype=np.bool_)
    node_k = np.array([0, 2], dtype=np.int64)
    rows = NX + 17 * mb + 2  # the layout of OsqpMPC._layout
    _fill_vectors(
        tuple(QpVectors(np.zeros(NX * (mb + 1) + 4 * mb + 1), np.zeros(rows), np.zeros(rows),
                        np.zeros(mb), np.zeros(mb))),
        tuple(NodeGrid(node_k, np.zeros(mb), 0)),
        tuple(StepBounds(np.zeros(NX), 1.0, -1.0, 1.0, on, on, on, on, f, 1.0, 1.0, 0.0, 0.0)),
        tuple(LinearRows(f, f, f, f, f, f, f)),
        True,
    )
    _expand_plan(np.eye(NX), np.zeros(NX), np.zeros(NX), np.zeros(mb), np.arange(mb),
                 np.ones(mb), np.array([1, 2], dtype=np.int64), np.zeros(n),
                 np.zeros((n + 1, NX)))
    nz = NX * (mb + 1) + 4 * mb + 1
    ix = np.arange(NX * (mb + 1), dtype=np.int64).reshape(mb + 1, NX)
    cols = np.zeros((4, mb), dtype=np.int64)
    node_t = np.array([0.0, 0.1, 0.3])
    _shift_warm_start(np.zeros(nz), node_t, 0.1, 0.0, ix, cols, np.ones(nz), np.zeros(NX),
                      np.zeros(nz))
    _shift_dual(np.zeros(rows), node_t, 0.1, np.zeros((3, mb), dtype=np.int64), np.zeros(rows))
    _WARM[0] = True


def _frozen(a: np.ndarray | None) -> np.ndarray | None:
    """A read-only copy (log entries are shared between copies of an MPC, never modified)."""
    if a is None:
        return None
    out = a.copy()
    out.flags.writeable = False
    return out


def _csc_parts(mat: sp.csc_matrix) -> tuple[Any, ...]:
    """A CSC matrix as read-only (data, indices, indptr) and its shape."""
    return (_frozen(mat.data), _frozen(mat.indices), _frozen(mat.indptr), mat.shape)


def _csc_of(parts: tuple[Any, ...]) -> sp.csc_matrix:
    """The CSC matrix of :func:`_csc_parts` (fresh arrays; explicit zeros kept)."""
    data, indices, indptr, shape = parts
    return sp.csc_matrix((data.copy(), indices.copy(), indptr.copy()), shape=shape)


class _SolverLog:
    """The OSQP calls a solver's state depends on, to build an identical solver in a copy.

    ``setup``: the setup's (P, q, A, l, u), P and A as CSC (data, indices, indptr, shape).
    ``history``: ``("vec", q, l, u)`` and ``("mat", P_x, A_x, A_i)`` updates in call order,
    a vector update kept only when a matrix update follows it, or when it is the last one
    (a later vector update overwrites q, l, u and the constraint types; a solve changes only
    ρ and the iterates), and its bounds only while it is the last one (OSQP's scaling, which
    a matrix update re-runs, reads P, A and q, not the bounds). ``tail``: the calls since the
    last warm start, which set the iterates: ``("rho", ρ)`` (the solver's ρ then),
    ``("warm", x, y)``, ``("solve",)`` and the updates after it, in order (a solve that is
    not warm-started starts from the previous one's end). Entries are tuples of arrays that
    are never written to after they are logged, so copies share them.
    """

    def __init__(self, setup: tuple[Any, ...]) -> None:
        self.setup = setup
        self.history: list[tuple[Any, ...]] = []
        self.tail: list[tuple[Any, ...]] = []
        self._bounds_at: int | None = None  # the history's vector update that keeps l, u

    def __deepcopy__(self, memo: dict[int, Any]) -> _SolverLog:
        new = _SolverLog(self.setup)  # entries are immutable: share them, copy the lists
        new.history = list(self.history)
        new.tail = list(self.tail)
        new._bounds_at = self._bounds_at
        return new

    def _keep(self, entry: tuple[Any, ...]) -> None:
        hist = self.history
        if entry[0] == "vec":
            if hist and hist[-1][0] == "vec":
                hist[-1] = entry  # overwritten before any matrix update saw it
                return
            if self._bounds_at is not None:  # superseded: only its q still matters
                hist[self._bounds_at] = ("vec", hist[self._bounds_at][1], None, None)
            self._bounds_at = len(hist)
        hist.append(entry)

    def vec(self, q: np.ndarray, lo: np.ndarray, up: np.ndarray) -> None:
        """A vector update (every step: plain copies, never written to)."""
        self.tail.append(("vec", q.copy(), lo.copy(), up.copy()))

    def mat(self, p_x: np.ndarray | None, a_x: np.ndarray | None,
            a_i: np.ndarray | None) -> None:
        self.tail.append(("mat", _frozen(p_x), _frozen(a_x), _frozen(a_i)))

    def warm(self, x: np.ndarray, y: np.ndarray, rho: float) -> None:
        """A warm start: the iterates no longer depend on earlier solves; the updates since
        the last warm start move to the history."""
        for entry in self.tail:
            if entry[0] == "vec" or entry[0] == "mat":
                self._keep(entry)
        self.tail = [("rho", rho), ("warm", x.copy(), y.copy())]

    def solve(self) -> None:
        self.tail.append(("solve",))

    def entries(self) -> list[tuple[Any, ...]]:
        """Every call after the setup, in the order to replay them."""
        return self.history + self.tail


class OsqpMPC(MpcBase):
    """Linear MPC in OSQP (see module docstring). Options: :class:`OsqpOptions`."""

    name = "mpc-osqp"
    options_model = OsqpOptions
    _unpicklable_attrs = ("_solver", "_ext")

    def __init__(self, options: OsqpOptions | None = None, **kwargs: Any) -> None:
        self._solver: osqp.OSQP | None = None
        self._ext: Any = None
        self._built_key: tuple | None = None
        self._built_model: LinearModel | None = None
        self._lim_slope: np.ndarray | None = None
        self._env_slope: np.ndarray | None = None
        self._log: _SolverLog | None = None
        super().__init__(options, **kwargs)
        assert isinstance(self.options, OsqpOptions)
        self.osqp_settings = {**DEFAULT_OSQP_SETTINGS, **self.options.osqp_settings}
        if self.options.time_budget_s > 0.0:
            self.osqp_settings["time_limit"] = self.options.time_budget_s
        self.blocks = input_blocks(self.horizon_steps, self.options.blocking)
        self._layout()
        _warm_up_once()

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        self._built_model = None  # the solver is replayed from its log on the next solve
        if getattr(self, "_log", None) is None:
            self._built_key = None  # no log (never built): built on the next solve

    def _reset_solver(self) -> None:
        self._solver = None
        self._ext = None
        self._built_key = None
        self._built_model = None
        self._log = None

    def _reset_warm_start(self) -> None:
        self._last_z: np.ndarray | None = None  # scaled primal (OSQP's z̃)
        self._last_y: np.ndarray | None = None
        self._last_time_s = 0.0
        self._last_position_m = 0.0

    # -- problem layout ----------------------------------------------------------------------
    def _layout(self) -> None:
        mb = len(self.blocks)
        self.n_blocks = mb
        self.node_k = np.cumsum(self.blocks) - 1  # period index of node j = 1..M in (N,) arrays
        self.node_t = np.concatenate([[0.0], np.cumsum(self.blocks) * self.period_s])
        self.ix = np.arange((mb + 1) * NX).reshape(mb + 1, NX)
        o = (mb + 1) * NX
        self.iu = np.arange(o, o + mb)
        o += mb
        self.isc = np.arange(o, o + mb)
        o += mb
        self.is0 = np.arange(o, o + mb)
        o += mb
        self.isw = np.arange(o, o + mb)
        o += mb
        self.ise = o
        self.nz = o + 1
        self._block_cols = np.stack([self.iu, self.isc, self.is0, self.isw])
        self._z0 = np.empty(self.nz)  # warm-start buffers, reused every step
        self._v_end = int(self.ix[-1, V])
        self._slope_tol = SLOPE_TOL * np.maximum(1.0, self.node_t[1:] / SLOPE_TOL_TIME_S)
        self._grid_fields = tuple(NodeGrid(self.node_k, self._slope_tol, self._v_end))
        # Typical magnitudes (variable z = D z̃, OSQP sees z̃ = O(1)): s 10 m, v 10 m/s,
        # a 1 m/s², wrist x 1 cm, wrist ẋ 0.1 m/s, u 1 m/s², slacks 1, ETA slack 10 m.
        d = np.ones(self.nz)
        for j in range(NX):
            d[self.ix[:, j]] = STATE_SCALE[j]
        d[self.ise] = 10.0
        self.d = d
        r = 0
        self.r_init = np.arange(r, r + NX)
        r += NX
        self.r_dyn = np.arange(r, r + mb * NX).reshape(mb, NX)
        r += mb * NX
        blocks = {}
        for name in ("jerk", "ubox", "limit", "comfort", "vmin", "gap", "stop", "wlo", "whi"):
            blocks[name] = np.arange(r, r + mb)
            r += mb
        self.rb = blocks
        self.r_slack = np.arange(r, r + 3 * mb + 1)
        r += 3 * mb + 1
        self.r_eta = r
        self.m = r + 1
        self._y0 = np.empty(self.m)
        #: rows that belong to block j (dynamics, command, node rows, node slacks), (G, M)
        self._block_rows = np.concatenate(
            [self.r_dyn.T, np.stack(list(blocks.values())),
             self.r_slack[: 3 * mb].reshape(3, mb)]
        )

    def _block_model(self, model: LinearModel, length: int) -> tuple[np.ndarray, ...]:
        """(A^L, Σ_{i<L} A^i B, [A^i for i < L], [Γ_i = Σ_{p<i} A^p B for i < L])."""
        powers = [np.eye(NX)]
        gammas = [np.zeros(NX)]
        for _ in range(length):
            gammas.append(model.a_d @ gammas[-1] + model.b_d)
            powers.append(model.a_d @ powers[-1])
        return powers[length], gammas[length], powers, gammas

    def _build(self, problem: StepProblem) -> None:
        """Set the QP up once for this model (sparsity fixed; values updated per step)."""
        mb = self.n_blocks
        model = problem.model
        a_mat = _Pattern((self.m, self.nz), self.d)
        ix, iu = self.ix, self.iu
        for j in range(NX):
            a_mat.add(self.r_init[j], ix[0, j], 1.0)
        rb = self.rb
        for j, length in enumerate(self.blocks):
            a_l, b_l, _, _ = self._block_model(model, int(length))
            a_l = np.where(np.abs(a_l) > 0.0, a_l, 0.0)
            for i in range(NX):
                r = self.r_dyn[j, i]
                a_mat.add(r, ix[j + 1, i], 1.0)
                for c in range(NX):
                    if a_l[i, c] != 0.0:
                        a_mat.add(r, ix[j, c], -a_l[i, c])
                if b_l[i] != 0.0:
                    a_mat.add(r, iu[j], -b_l[i])
            a_mat.add(rb["jerk"][j], iu[j], 1.0)
            a_mat.add(rb["jerk"][j], ix[j, A], -1.0)
            a_mat.add(rb["ubox"][j], iu[j], 1.0)
            kk = j + 1
            a_mat.add(rb["limit"][j], ix[kk, V], 1.0)
            a_mat.add(rb["limit"][j], ix[kk, S], 0.0)  # −h_j, set per step
            a_mat.add(rb["comfort"][j], ix[kk, V], 1.0)
            a_mat.add(rb["comfort"][j], ix[kk, S], 0.0)  # −g_j, set per step
            a_mat.add(rb["comfort"][j], self.isc[j], -1.0)
            a_mat.add(rb["vmin"][j], ix[kk, V], 1.0)
            a_mat.add(rb["vmin"][j], self.is0[j], 1.0)
            a_mat.add(rb["gap"][j], ix[kk, S], 1.0)
            a_mat.add(rb["gap"][j], ix[kk, V], problem.headway_s)
            a_mat.add(rb["stop"][j], ix[kk, S], 1.0)
            for c in (A, XW, VW):
                a_mat.add(rb["wlo"][j], ix[kk, c], model.wrist_row[c])
                a_mat.add(rb["whi"][j], ix[kk, c], model.wrist_row[c])
            a_mat.add(rb["wlo"][j], self.isw[j], 1.0)
            a_mat.add(rb["whi"][j], self.isw[j], -1.0)
        slack_cols = np.concatenate([self.isc, self.is0, self.isw, [self.ise]])
        for r, c in zip(self.r_slack, slack_cols, strict=True):
            a_mat.add(r, c, 1.0)
        a_mat.add(self.r_eta, ix[mb, S], 1.0)
        a_mat.add(self.r_eta, self.ise, 1.0)
        a_csc, a_pos = a_mat.csc()
        self.a_idx_slope = np.array(
            [a_pos[(self.rb[name][j], ix[j + 1, S])] for name in ("limit", "comfort")
             for j in range(mb)]
        )
        self.a_idx_headway = np.array([a_pos[(self.rb["gap"][j], ix[j + 1, V])]
                                       for j in range(mb)])

        p_csc, _ = self._p_pattern(problem).csc()
        self._weights_level = problem.level
        self._headway = problem.headway_s

        self._lim_slope = np.zeros(mb)
        self._env_slope = np.zeros(mb)
        self.q = self._q_vector(problem)
        self.l = np.full(self.m, -OSQP_INF)
        self.u = np.full(self.m, OSQP_INF)
        self.l[self.r_dyn.ravel()] = 0.0
        self.u[self.r_dyn.ravel()] = 0.0
        self.l[self.r_slack] = 0.0
        self._fill(problem, renew=True)
        a_csc.data[self.a_idx_slope] = self._slope_values()
        self.a_data = a_csc.data.copy()
        setup = (_csc_parts(p_csc), _frozen(self.q), _csc_parts(a_csc), _frozen(self.l),
                 _frozen(self.u))
        self._setup_solver(setup)
        self._log = _SolverLog(setup)
        self._built_key = model.key
        self._built_model = model

    def _setup_solver(self, setup: tuple[Any, ...]) -> None:
        """A fresh OSQP solver set up with ``setup`` (the parts :class:`_SolverLog` keeps)."""
        p_parts, q, a_parts, lo, up = setup
        solver = osqp.OSQP()
        solver.setup(_csc_of(p_parts), q.copy(), _csc_of(a_parts), lo.copy(), up.copy(),
                     **self.osqp_settings)
        self._solver = solver
        self._ext = solver._solver  # the compiled solver: vectors in, no per-call wrapping
        self._rho = self._ext.get_settings().rho  # OSQP's ρ now (the adaptation moves it)

    def _replay(self, model: LinearModel) -> None:
        """Rebuild the solver of a copy from its :class:`_SolverLog`: the same setup, the
        same updates, ρ and warm start and the solves since, so that its scaled data,
        scaling, ρ, factorisation and iterates are the original's, bit for bit."""
        log = self._log
        assert log is not None
        self._setup_solver(log.setup)
        ext = self._ext
        for entry in log.entries():
            kind = entry[0]
            if kind == "vec":
                ext.update_data_vec(q=entry[1], l=entry[2], u=entry[3])
            elif kind == "mat":
                ext.update_data_mat(P_x=entry[1], P_i=None, A_x=entry[2], A_i=entry[3])
            elif kind == "rho":
                ext.update_rho(entry[1])
            elif kind == "warm":
                ext.warm_start(entry[1], entry[2])
            else:
                ext.solve()
        self._rho = ext.get_settings().rho  # the original's ρ (the replayed solves moved it)
        self._built_model = model

    def _slope_values(self) -> np.ndarray:
        """A's entries −h_j (limit rows) then −g_j (comfort rows) in use, scaled."""
        d_s = self.d[self.ix[1:, S]]
        return np.concatenate([-self._lim_slope * d_s, -self._env_slope * d_s])

    def _jerk_factor(self, model: LinearModel, length: int = 1) -> float:
        """∫₀^{LΔt} (j e^{−t/τ})² dt / j² = τ(1 − e^{−2LΔt/τ})/2 (s), the exact integral."""
        tau = model.actuator_lag_s
        return tau * (1.0 - np.exp(-2.0 * length * self.period_s / tau)) / 2.0

    def _p_pattern(self, problem: StepProblem) -> _Pattern:
        mb = self.n_blocks
        w = problem.weights
        model = problem.model
        tau = model.actuator_lag_s
        p_mat = _Pattern((self.nz, self.nz), self.d, hessian=True)
        cw = w["wrist"] * self.period_s
        c = model.wrist_row
        idx = (A, XW, VW)
        for j, length in enumerate(self.blocks):
            length = int(length)
            cj = w["jerk"] * self._jerk_factor(model, length) / tau**2
            a_i, u_i = self.ix[j, A], self.iu[j]
            p_mat.add(a_i, a_i, 2.0 * cj)
            p_mat.add(u_i, u_i, 2.0 * cj)
            p_mat.add(a_i, u_i, -2.0 * cj)
            # wrist² at the periods inside the block, through X_{j−1} and U_j
            _, _, powers, gammas = self._block_model(model, length)
            cols = np.concatenate([self.ix[j], [u_i]])
            for i in range(1, length):
                row = np.concatenate([c @ powers[i], [c @ gammas[i]]])
                p_mat.add_square(cols, row, cw)
            # ... and at the block's end node
            p_mat.add_square(self.ix[j + 1, list(idx)], c[list(idx)], cw)
        p_mat.add(self.ix[mb, V], self.ix[mb, V], 2.0 * w["terminal_speed"])
        ell = self.blocks.astype(np.float64)
        for cols, l2 in (
            (self.isc, w["soft_l2"]),
            (self.is0, w["soft_l2"]),
            (self.isw, w["wake_l2"]),
        ):
            for col, wt in zip(cols, ell, strict=True):
                p_mat.add(col, col, 2.0 * l2 * wt)
        p_mat.add(self.ise, self.ise, 2.0 * w["eta_slack"])
        return p_mat

    def _q_vector(self, problem: StepProblem) -> np.ndarray:
        w = problem.weights
        q = np.zeros(self.nz)
        ell = self.blocks.astype(np.float64)
        q[self.isc] = w["soft_l1"] * ell
        q[self.is0] = w["soft_l1"] * ell
        q[self.isw] = w["wake_l1"] * ell
        q *= self.d
        return q

    def _fill(self, problem: StepProblem, renew: bool = False) -> bool:
        """Write this step's l, u and q (compiled); renew the envelope slopes in use if
        ``renew`` or one of a row that is on moved by more than its node's tolerance
        (:data:`SLOPE_TOL`; then True: A must change — in between, the rows stay
        tangent-through-the-point linearisations, exact at ŝ)."""
        v_idx = self._v_end
        step = (  # the fields of StepBounds, in order
            problem.x0, problem.du_max, problem.u_lo, problem.u_hi, problem.limit_on,
            problem.comfort_on, problem.vmin_on, problem.stop_on, problem.gap_rhs,
            problem.stop_rel, problem.wake_bound, problem.s_req_rel,
            -2.0 * problem.weights["terminal_speed"] * problem.v_ref * self.d[v_idx],
        )
        vec = (self.q, self.l, self.u, self._lim_slope, self._env_slope)  # QpVectors
        return _fill_vectors(vec, self._grid_fields, step, tuple(problem.linear), renew)

    # -- one step ----------------------------------------------------------------------------
    def _prepare(self, problem: StepProblem) -> None:
        model = problem.model
        if self._solver is None and self._log is not None and self._built_key == model.key:
            self._replay(model)  # a copy: the original's solver, rebuilt call for call
        if self._solver is None or (model is not self._built_model
                                    and self._built_key != model.key):
            self._build(problem)
            self._fresh = True

    def _solve(self, problem: StepProblem) -> Plan | None:
        if not getattr(self, "_fresh", False):
            self._update(problem)
        self._fresh = False
        ext = self._ext
        assert ext is not None
        if self._last_z is not None and self._last_y is not None:
            z0, y0 = self._z0, self._y0  # OSQP copies them in
            _shift_warm_start(
                self._last_z, self.node_t, problem.time_s - self._last_time_s,
                problem.position_m - self._last_position_m, self.ix, self._block_cols,
                self.d, problem.x0, z0,
            )
            _shift_dual(self._last_y, self.node_t, problem.time_s - self._last_time_s,
                        self._block_rows, y0)
            ext.warm_start(z0, y0)
            self._log.warm(z0, y0, self._rho)
        ext.solve()
        self._log.solve()
        info = ext.info
        if info.rho_updates:  # ρ moved in this solve (read only then: the settings are copied)
            self._rho = ext.get_settings().rho
        status = str(info.status)
        if status not in OK_STATUSES:
            self._last_failure = f"{STATUS_CATEGORY.get(status, 'numerical')}: osqp {status}"
            self._reset_warm_start()
            return None
        z = ext.solution.x
        self._last_z = z
        self._last_y = ext.solution.y
        self._last_time_s = problem.time_s
        self._last_position_m = problem.position_m
        n = self.horizon_steps
        u = np.empty(n)
        x = np.empty((n + 1, NX))
        model = problem.model
        _expand_plan(model.a_d, model.b_d, problem.x0, z, self.iu, self.d, self.blocks, u, x)
        return Plan(
            time_s=problem.time_s,
            position_m=problem.position_m,
            u_mps2=u,
            x=x,
            iterations=int(info.iter),
            status=status,
        )

    def _update(self, problem: StepProblem) -> None:
        """Hand this step's vectors to OSQP; the matrices only where they changed (the
        weights follow the level, one MPC's options fixed)."""
        ext = self._ext
        assert ext is not None
        if problem.level != self._weights_level:
            p_csc, _ = self._p_pattern(problem).csc()
            self.q = self._q_vector(problem)
            p_x = p_csc.data.copy()
            ext.update_data_mat(P_x=p_x, P_i=None, A_x=None, A_i=None)
            self._log.mat(p_x, None, None)
            self._weights_level = problem.level
        slopes_changed = self._fill(problem)
        ext.update_data_vec(q=self.q, l=self.l, u=self.u)
        self._log.vec(self.q, self.l, self.u)
        ax_vals = [self._slope_values()] if slopes_changed else []
        ax_idx = [self.a_idx_slope] if slopes_changed else []
        if problem.headway_s != self._headway:
            ax_vals.append(np.full(self.n_blocks, problem.headway_s) * self.d[self.ix[1:, V]])
            ax_idx.append(self.a_idx_headway)
            self._headway = problem.headway_s
        if ax_vals:
            vals = np.concatenate(ax_vals)
            idx = np.concatenate(ax_idx)
            if np.any(self.a_data[idx] != vals):
                self.a_data[idx] = vals
                ext.update_data_mat(P_x=None, P_i=None, A_x=vals, A_i=idx)
                self._log.mat(None, vals, idx)
