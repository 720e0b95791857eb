"""Nonlinear MPC in CasADi with both horizontal axes (registry: ``mpc-casadi``).

Same longitudinal model, cost and constraints as :mod:`controllers.mpc.osqp_mpc`, plus:

* the lateral axis: the car's lateral acceleration a_lat,k = v_k² κ(s_k) along the predicted
  path (κ from the preview's piecewise-constant curvature, each step smoothed into a
  linear ramp (option ``curve_transition_m``),
  :func:`controllers.mpc.problem.curvature_profile`) drives a second wrist
  model (same mass–spring–damper, exact ZOH with a_lat held over the period);
* the wake bound acts on the combined horizontal wrist acceleration,
  sqrt(α_lon² + α_lat² + ε²) ≤ W + σ_w (ε = 0.05 m/s²; with α_lat = 0 this is the linear
  MPC's |α_lon| ≤ W + σ_w to < 1e-3 m/s²); the wrist cost is w_wrist Δt (α_lon² + c α_lat²)
  with c = option ``lateral_cost``, 0 by default so that at equal level the NMPC weighs
  comfort against schedule as the linear MPC does (c = 1 counts the lateral wrist motion like
  the longitudinal: on the default trip about 4 % later at level 5, with lower wrist peaks);
* both speed envelopes are evaluated at the predicted positions themselves, not linearised
  once: v_k ≤ v_lim(s_k) + r_k (hard; r_k ≥ 0 only where braking as hard as allowed cannot
  keep it) and v_k ≤ v_env(s_k) + σ_c (soft) (:func:`controllers.mpc.problem.speed_envelope`,
  written in CasADi over a fixed number of preview-segment slots).

Input blocking (option ``blocking``, as the linear MPC's,
:func:`controllers.mpc.problem.input_blocks`): ``"graded"`` (default) holds the command
over M = 13 blocks of the N = 50 periods (the first 5 single, then 2, 3, 3, 4, 6, 7, 10, 10);
``"full"`` is one period per block (M = N, the period-by-period NLP). The NLP is multiple
shooting on the block nodes: one shooting interval per block, integrated *period by period
inside* (the longitudinal axis exact ZOH, the lateral wrist driven by a_lat = v²κ(s) held
over each period at that period's own predicted state), so a block of L periods predicts
exactly what L single-period stages would, and the plan equals the plant's response at
every period (tests). The wrist cost is summed at every period (inside a block through the
intermediate states, as ``mpc-osqp``), the jerk² integrated exactly over a block (under a
held command it decays as e^{−t/τ}: τ(1 − e^{−2LΔt/τ})/2 times the first jerk²), the soft
rows' penalties weighted by the periods a node stands for; the rows (envelopes at the
predicted positions, gap, stop, wake, jerk) are at the nodes — at every period for the
first 0.5 s — as in ``mpc-osqp``. What changes against ``"full"``: no row between nodes
further out than 0.5 s (those periods are re-planned before they are driven), and on
straight road the first move differs by up to 0.011 m/s² (the linear MPC's grids differ by
the same; on the same grid NMPC and QP agree to < 1e-3 m/s², tests).

The NLP is laid out in stages, as a structure-exploiting QP solver wants it (HPIPM's
[x_0 u_0 x_1 u_1 …] order, x_0 a parameter), one stage per node: stage 0 holds U_1;
stage j = 1..M−1 holds the node state x_j = [s, v, a, x_w, ẋ_w, y_w, ẏ_w] and its
"controls" [U_{j+1}, σ_c,j, σ_0,j, σ_w,j] (the slacks of x_j's soft rows); stage M holds
x_M and [σ_c, σ_0, σ_w, σ_e]; an empty stage M+1 closes it (HPIPM's last stage has no
controls). Constraints, per stage: the block's shooting gap F(x_j, U_{j+1}) − x_{j+1} = 0,
then the stage's rows (jerk |U_{j+1} − a_j| ≤ j τ — with U held, |u − a| only shrinks
inside a block; limit, comfort, v ≥ 0, lead gap, stop line and wake rows of x_j; the ETA
row at stage M).

Solver (chosen by measurement, ``sleepcruise bench mpc``): the **real-time iteration**
(RTI, Diehl, Bock & Schlöder 2005). Each control period takes one Gauss–Newton SQP step
from the previous solution moved on one period (:class:`_Shift`: on the graded grid the
node states are interpolated at t_j + Δt, the blocks' commands taken from the old block
that holds then; with ``"full"`` the plain one-stage shift): a CasADi Function (one per NLP
structure, cached per process; generated C compiled once and cached on disk by a hash of
the structure and of the source that defines the Functions, and loaded from there without
building the graph again, option ``compile``, :mod:`controllers.mpc.compiled_cache`; the
model's matrices are parameters) evaluates the
constraints, their Jacobian, the cost gradient and a convex Hessian approximation at that
point, and the QP in the step is solved by HPIPM (``ca.conic``, the stage layout above,
"speed_abs" mode, retried once in "robust" mode when it fails). The compiled Functions are
called through CasADi function buffers bound to the object's numpy arrays (no conversion per
call; the linearisation's sparse outputs are the QP's inputs in place), the QP through a
fresh buffer per call (:class:`_Buffers` says why) and built to raise on failure, so its
stats dict is only read then. ``solver="rti-osqp"`` / ``"rti-qrqp"`` use CasADi's OSQP / qrqp for
that QP; ``"sqp-qrqp"`` / ``"sqp-osqp"`` (CasADi's ``sqpmethod``, same Hessian, at most
``max_sqp_iter`` iterations) and ``"ipopt"`` solve the full NLP, for reference. A further
step (up to ``max_sqp_iter``) is taken only when a hard row or the lateral dynamics remain
violated by more than ``tol_pr`` or the step moved a variable by more than ``tol_du`` (keys
of ``solver_options``; by default ∞: one step). The Hessian is the Gauss–Newton one of the
least-squares cost, plus the curvature of the convex constraint rows weighted by their
multipliers (speed envelopes: max(−v_env″, 0) at the predicted position; the wake row's
sqrt(α_lon² + α_lat²) where α is linear, i.e. the physical wrist form), plus a proximal
``HESSIAN_PROX``·I; the v²κ dynamics' curvature is left out, so every QP is convex.

Restarts: at a trip's start and after a fallback or a standstill hold the iteration starts
from a consistent point, never a stale iterate: the last applied plan shifted to now (or
holding the current acceleration), clipped to the command and jerk bounds, rolled out from
the current state through the NLP's own model, both axes, with the soft rows' slacks set so
they hold; a restart takes steps until none moves a variable by more than
``RESTART_STEP_TOL`` (at most ``max_restart_iter``). Failures are reported as
``"<category>: <detail>"`` (``infeasible``, ``iteration_limit``, ``time_limit``,
``numerical``): a QP solver's failure by its status, an iterate that still violates a hard
row by more than ``ACCEPT_VIOLATION`` after the last step as ``iteration_limit``, a solve
over ``time_budget_s`` as ``time_limit`` (no further step is started once the budget is
spent). Everything a solve depends on is in plain arrays of the object (the shifted primal
and dual solution); the CasADi Functions hold no state between calls, so a snapshot (which
drops them, ``_unpicklable_attrs``) or a reset object repeats a trip bit for bit.
"""

from __future__ import annotations

from pathlib import Path
from time import perf_counter
from typing import Any, ClassVar, Literal

import casadi as ca
import numpy as np
from pydantic import Field

from controllers.mpc.base import MpcBase, Plan
from controllers.mpc.compiled_cache import compiled_functions, load_compiled, source_digest
from controllers.mpc.model import NX, A, LinearModel, S, V
from controllers.mpc.options import MpcOptions
from controllers.mpc.problem import (
    BIG,
    STOP_CRAWL_SPEED_MPS,
    STOP_SMOOTH_M,
    BlockingName,
    StepProblem,
    curvature_profile,
    input_blocks,
)

NXC = NX + 2  # longitudinal states + lateral wrist [y_w, ẏ_w]
NC = 4  # "controls" per stage k ≥ 1: [u_k, σ_c, σ_0, σ_w] (stage N: [σ_c, σ_0, σ_w, σ_e])
NROW = 6  # rows on x_k: limit, comfort, v ≥ 0, gap, stop, wake
#: smoothing of the wrist-acceleration magnitude sqrt(α_lon² + α_lat² + ε²) (m/s²): at the
#: wake bound (≈ 1.6 m/s²) it shifts the bound by ε²/(2·1.6) < 1e-3 m/s²
WAKE_EPS_MPS2 = 0.05
#: numbers standing for ±∞ inside the CasADi parameters (kept moderate for the arithmetic)
CA_BIG = 1e6
#: bounds beyond this are infinite for the QP solvers
QP_INF = 1e8
SolverName = Literal["rti-hpipm", "rti-osqp", "rti-qrqp", "sqp-qrqp", "sqp-osqp", "ipopt"]
SOLVERS: tuple[str, ...] = ("rti-hpipm", "rti-osqp", "rti-qrqp", "sqp-qrqp", "sqp-osqp", "ipopt")
#: solvers that solve the full NLP with CasADi's ``nlpsol`` each step
NLPSOL_SOLVERS: tuple[str, ...] = ("sqp-qrqp", "sqp-osqp", "ipopt")
#: proximal term of the Hessian approximation (keeps every QP strictly convex in the
#: positions, which carry no cost curvature of their own); it shapes a step, not the
#: converged solution
HESSIAN_PROX = 1e-4
#: a plan is used when it meets every hard row (dynamics, limit, jerk, gap, stop, ETA's
#: bounds) to this (m/s, m, m/s²): the real-time-iteration practice — a feasible, nearly
#: converged plan beats a fallback
ACCEPT_VIOLATION = 1e-2
#: RTI defaults (``solver_options`` keys): another step (up to ``max_sqp_iter``) when the
#: last one left a hard row violated by more than ``tol_pr`` or changed a variable by more
#: than ``tol_du`` (default ∞: the pure RTI, one step per period)
RTI_DEFAULTS: dict[str, float] = {"tol_pr": 1e-3, "tol_du": float("inf")}
#: after a restart, steps continue until no variable changes by more than this
RESTART_STEP_TOL = 0.05
#: HPIPM's own settings (``solver_options["hpipm"]`` merges over them): the "speed_abs" mode
#: (termination on the complementarity μ alone; on the graded grid's trips 4.8 iterations a
#: QP against 6.0 in "speed", HPIPM's own time 0.22 against 0.32 ms; "speed" in turn took
#: 0.8 ms against 9 ms in "robust" on the full grid, with no fallback in either over 1,117
#: replayed steps) with μ ≤ 1e-8: at 1e-6 the straight-road first move strayed 7.5e-4 m/s²
#: (graded) and 3e-3 m/s² (full grid) from the tightly solved QP's, at 1e-8 4.9e-5 m/s² as
#: in "speed" mode, for a solve median 0.40 against 0.39 ms (1e-10 is out of reach: fails);
#: the residual tolerances only act in the other modes
HPIPM_DEFAULTS: dict[str, Any] = {
    "mode": "speed_abs",
    "iter_max": 100,
    "res_g_max": 1e-6,
    "res_b_max": 1e-8,
    "res_d_max": 1e-8,
    "res_m_max": 1e-8,
    "warm_start": 0,
}
#: HPIPM's return flags in words (:meth:`CasadiMPC._classify` reads them)
HPIPM_STATUS: dict[int, str] = {
    1: "max_iter reached",
    2: "minimum step length reached",
    3: "NaN in the computations",
}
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
#: the stats standing for a QP that did not raise (HPIPM's conic raises on failure)
_OK: dict[str, Any] = {"success": True}
#: compiled RTI Functions, per model and layout (stateless, shared by all CasadiMPC objects
#: of the process: building one takes about a second)
_FUNCTIONS: dict[tuple, dict[str, ca.Function]] = {}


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


def _curvature_sx(
    s: ca.SX, start: ca.SX, end: ca.SX, kappa: ca.SX, transition_m: ca.SX | float
) -> ca.SX:
    """CasADi twin of :func:`controllers.mpc.problem.curvature_profile`."""
    out = 0.0
    for i in range(start.numel()):
        up = ca.fmin(ca.fmax((s - start[i]) / transition_m + 0.5, 0.0), 1.0)
        down = ca.fmin(ca.fmax((s - end[i]) / transition_m + 0.5, 0.0), 1.0)
        out += (up - down) * kappa[i]
    return out


class CasadiOptions(MpcOptions):
    """:class:`MpcOptions` plus the NLP solver's: ``solver`` (one of :data:`SOLVERS`),
    ``max_sqp_iter`` (most RTI steps per control period; 1 is the pure RTI),
    ``max_restart_iter`` (most steps after a restart), ``segment_slots`` (preview segments
    the NLP sees individually; farther ones are merged conservatively) and
    ``solver_options`` (for the RTI: ``tol_pr``, ``tol_du`` (:data:`RTI_DEFAULTS`) and
    ``hpipm`` (a dict over :data:`HPIPM_DEFAULTS`) or ``qpsol`` (a dict for CasADi's
    OSQP/qrqp plugin); for the ``sqp-*``/``ipopt`` solvers CasADi ``nlpsol`` options).
    ``lateral_cost``: weight of the lateral wrist acceleration in the cost relative to the
    longitudinal (the wake bound always holds the combined one). ``compile``: generate C for
    the linearisation Functions and compile it with the system C compiler (cached on disk,
    :func:`controllers.mpc.compiled_cache.compiled_functions`); without a compiler, or with
    ``compile=False``, CasADi's virtual machine evaluates them (same numbers to rounding,
    about twice as slow)."""

    solver: SolverName = "rti-hpipm"
    blocking: BlockingName = "graded"
    max_sqp_iter: int = Field(2, ge=1, le=100)
    max_restart_iter: int = Field(6, ge=1, le=100)
    segment_slots: int = Field(8, ge=2, le=32)
    lateral_cost: float = Field(0.0, ge=0.0, le=10.0)
    compile: bool = True
    solver_options: dict[str, Any] = Field(default_factory=dict)



def _structure_digest(model: LinearModel, key: tuple) -> str:
    """Hash of everything the generated C code depends on: the structure key (model
    pattern, block grid, segment slots, …), CasADi's version, the constants of
    :mod:`controllers.mpc.problem` and :mod:`controllers.mpc.model` the NLP uses, and the
    source of the code that defines the compiled Functions — this module (the NLP graph) and
    :mod:`controllers.mpc.compiled_cache` (how it is generated and compiled), bytes as they
    are (:func:`controllers.mpc.compiled_cache.source_digest`)."""
    text = repr((key, model_pattern(model), ca.__version__, STOP_CRAWL_SPEED_MPS,
                 STOP_SMOOTH_M, WAKE_EPS_MPS2, HESSIAN_PROX, CA_BIG, NX, S, V, A))
    return source_digest(text, (Path(__file__),))


class _Layout:
    """Indices of the stage-ordered NLP (see module docstring) for horizon N."""

    def __init__(self, n: int) -> None:
        self.n = n
        off = 1 + (np.arange(1, n + 1) - 1) * (NXC + NC)  # start of x_k, k = 1..N
        self.ix = off[:, None] + np.arange(NXC)[None, :]  # (N, 7): x_1..x_N
        tail = off + NXC
        self.iu = np.concatenate([[0], tail[:-1]])  # u_0..u_{N−1}
        first = np.concatenate([tail[:-1] + 1, [tail[-1]]])  # σ_c of x_1..x_N
        self.isc = first
        self.is0 = first + 1
        self.isw = first + 2
        self.ise = int(tail[-1] + 3)
        self.nw = int(off[-1] + NXC + NC)
        # rows: stage 0: gap0 (7), jerk0; stage k=1..N−1: gap_k (7), jerk_k, 6 rows of x_k;
        # stage N: 6 rows of x_N, eta
        rows: dict[str, list[int]] = {
            k: [] for k in ("dyn", "jerk", "limit", "comfort", "vmin", "gap", "stop", "wake")
        }
        r = 0
        for k in range(n + 1):
            if k < n:
                rows["dyn"].append(list(range(r, r + NXC)))
                r += NXC
                rows["jerk"].append(r)
                r += 1
            if k >= 1:
                for name in ("limit", "comfort", "vmin", "gap", "stop", "wake"):
                    rows[name].append(r)
                    r += 1
        self.g_eta = r
        self.ng = r + 1
        self.g_dyn = np.array(rows["dyn"])
        self.g_jerk = np.array(rows["jerk"])
        self.g_limit = np.array(rows["limit"])
        self.g_comfort = np.array(rows["comfort"])
        self.g_vmin = np.array(rows["vmin"])
        self.g_gap = np.array(rows["gap"])
        self.g_stop = np.array(rows["stop"])
        self.g_wake = np.array(rows["wake"])
        #: hard rows (their violation decides acceptance): the longitudinal dynamics, jerk,
        #: limit, gap, stop
        self.g_hard = np.concatenate(
            [self.g_dyn[:, :NX].ravel(), self.g_jerk, self.g_limit, self.g_gap, self.g_stop]
        )
        #: rows a further step is taken for: the hard ones and the lateral (v²κ) dynamics,
        #: whose defect only shifts the predicted lateral wrist motion
        self.g_refine = np.concatenate([self.g_hard, self.g_dyn[:, NX:].ravel()])
        # HPIPM stage sizes: stages 0..N (stage N's "controls" are its slacks) and an
        # empty stage N+1 (HPIPM's last stage has no controls)
        self.hp_nx = [0] + [NXC] * n + [0]
        self.hp_nu = [1] + [NC] * n + [0]
        self.hp_ng = [1] + [1 + NROW] * (n - 1) + [NROW + 1] + [0]


def _param_layout(m: int) -> tuple[dict[str, slice], int]:
    layout = {}
    n_p = 0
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
        ("a_d", NX * NX),
        ("b_d", NX),
        ("lat_a_d", 4),
        ("lat_b_d", 2),
        ("wrist_row", NX),
        ("lat_row", 2),
        ("scalars", 4),  # period (s), lag (s), curvature ramp (m), weight of the lateral
        # wrist cost relative to the longitudinal
    ):
        layout[name] = slice(n_p, n_p + size)
        n_p += size
    return layout, n_p


def model_pattern(model: LinearModel) -> tuple:
    """What the NLP's structure depends on: the nonzero patterns of the model's matrices
    and the wrist form's feedthrough (their values are parameters)."""
    return (
        tuple(map(tuple, model.a_d != 0.0)),
        tuple(model.b_d != 0.0),
        tuple(model.wrist_row != 0.0),
        float(model.lat_feedthrough),
    )


def model_params(
    model: LinearModel, transition_m: float, lateral_cost: float = 0.0
) -> dict[str, np.ndarray]:
    """The model's numbers as NLP parameters (see :func:`_param_layout`)."""
    dt, tau = model.period_s, model.actuator_lag_s
    return {
        "a_d": model.a_d.ravel(order="F"),
        "b_d": model.b_d,
        "lat_a_d": model.lat_a_d.ravel(order="F"),
        "lat_b_d": model.lat_b_d,
        "wrist_row": model.wrist_row,
        "lat_row": model.lat_row,
        "scalars": np.array([dt, tau, transition_m, lateral_cost]),
    }


def _masked(values: ca.SX, mask: np.ndarray) -> ca.SX:
    """A matrix of the symbols ``values`` (column-major) where ``mask``, structural zeros
    elsewhere."""
    rows, cols = mask.shape
    out = ca.SX(rows, cols)
    for j in range(cols):
        for i in range(rows):
            if mask[i, j]:
                out[i, j] = values[j * rows + i]
    return out


def _build_nlp(
    model: LinearModel, blocks: tuple[int, ...], m: int, lateral_cost: bool = True
) -> tuple[dict[str, ca.SX], ca.SX, ca.SX, _Layout]:
    """The NLP (stage order) on the input-block grid ``blocks`` (periods per block, see
    :func:`controllers.mpc.problem.input_blocks`) as SX: ``{"x", "p", "f", "g"}``, the
    multipliers' symbol, the Hessian approximation and the layout. Each block is one shooting
    interval integrated period by period inside (longitudinal: exact ZOH; lateral: a_lat =
    v²κ(s) held over each period, at that period's own predicted state), so a block of L
    periods predicts exactly what L single-period stages would. The wrist cost is taken at
    every period, the jerk² integrated exactly over the block, the soft rows' penalties
    weighted by the periods a node stands for. ``lateral_cost=False`` leaves the lateral
    wrist's cost terms out (their weight is 0: option ``lateral_cost``), a smaller Function.
    Only the structure of ``model`` is built in (:func:`model_pattern`); its numbers are
    parameters (:func:`model_params`)."""
    nb = len(blocks)
    lay = _Layout(nb)
    sl, n_p = _param_layout(m)
    w = ca.SX.sym("w", lay.nw)
    p = ca.SX.sym("p", n_p)
    lam = ca.SX.sym("lam", lay.ng)
    ps = {k: p[v] for k, v in sl.items()}
    wt = dict(zip(PARAM_WEIGHTS, ca.vertsplit(ps["weights"]), strict=True))
    a_d = _masked(ps["a_d"], model.a_d != 0.0)
    b_d = _masked(ps["b_d"], (model.b_d != 0.0)[:, None])
    la_d = ca.reshape(ps["lat_a_d"], 2, 2)
    lb_d = ps["lat_b_d"]
    c_lon = _masked(ps["wrist_row"], (model.wrist_row != 0.0)[None, :])
    c_lat = ps["lat_row"].T
    feed = model.lat_feedthrough
    dt, tau, transition_m, lat_cost = ca.vertsplit(ps["scalars"])
    seg = (ps["seg_start"], ps["seg_end"], ps["seg_bound"])

    def kappa_of(s_expr: ca.SX) -> ca.SX:
        return _curvature_sx(s_expr, ps["k_start"], ps["k_end"], ps["kappa"], transition_m)

    g: list[ca.SX] = [ca.SX.zeros(0)] * lay.ng
    res: list[ca.SX] = []  # least-squares residuals of the cost
    lin = 0.0  # linear cost terms
    curv = ca.SX(lay.nw, 1)  # convex rows' curvature in s_k, weighted by the multipliers
    x_prev = ps["x0"]
    s_sym = ca.SX.sym("s")
    lim_fn = ca.Function("lim", [s_sym, p], [_envelope_sx(s_sym, *seg, None, ps["decel_lim"])])
    env_fn = ca.Function(
        "env", [s_sym, p], [_envelope_sx(s_sym, *seg, ps["stop_point"], ps["decel"])]
    )
    lim_dd = ca.Function("lim_dd", [s_sym, p], [ca.hessian(lim_fn(s_sym, p), s_sym)[0]])
    env_dd = ca.Function("env_dd", [s_sym, p], [ca.hessian(env_fn(s_sym, p), s_sym)[0]])
    root_w = ca.sqrt(wt["wrist"] * dt)
    root_lat = ca.sqrt(lat_cost) * root_w
    for k, length in enumerate(blocks):
        u = w[int(lay.iu[k])]
        x = w[lay.ix[k].tolist()]
        lon, lat = x_prev[:NX], x_prev[NX:]
        for i in range(int(length)):  # the block, period by period
            a_lat = lon[V] ** 2 * kappa_of(lon[S])
            lon, lat = a_d @ lon + b_d * u, la_d @ lat + lb_d * a_lat
            if i < length - 1:  # wrist cost at the periods inside the block
                res.append(root_w * (c_lon @ lon))
                if lateral_cost:
                    feed_in = feed * lon[V] ** 2 * kappa_of(lon[S]) if feed else 0.0
                    res.append(root_lat * (c_lat @ lat + feed_in))
        nxt = ca.vertcat(lon, lat)
        for i, row in enumerate(lay.g_dyn[k]):
            g[row] = nxt[i] - x[i]
        g[lay.g_jerk[k]] = u - x_prev[A]
        # jerk (u − a)/τ decays as e^{−t/τ} under a held command: its square integrated
        # over the block's L periods is τ(1 − e^{−2LΔt/τ})/2 times the first one's
        jerk_factor = tau * (1.0 - ca.exp(-2.0 * float(length) * dt / tau)) / 2.0
        res.append(ca.sqrt(wt["jerk"] * jerk_factor) * (u - x_prev[A]) / tau)
        sc, s0, sw = w[int(lay.isc[k])], w[int(lay.is0[k])], w[int(lay.isw[k])]
        s_k, v_k = x[S], x[V]
        kappa_k = kappa_of(s_k) if feed else 0.0
        alpha_lon = c_lon @ x[:NX]
        alpha_lat = c_lat @ x[NX:] + feed * v_k**2 * kappa_k
        g[lay.g_limit[k]] = v_k - lim_fn(s_k, p)
        g[lay.g_comfort[k]] = v_k - env_fn(s_k, p) - sc
        g[lay.g_vmin[k]] = v_k + s0
        g[lay.g_gap[k]] = s_k + ps["headway"] * v_k
        g[lay.g_stop[k]] = s_k
        g[lay.g_wake[k]] = ca.sqrt(alpha_lon**2 + alpha_lat**2 + WAKE_EPS_MPS2**2) - sw
        res.append(root_w * alpha_lon)
        if lateral_cost:
            res.append(root_lat * alpha_lat)
        ell = float(length)  # a node's soft rows stand for the block's periods
        res += [ca.sqrt(ell * wt["soft_l2"]) * sc, ca.sqrt(ell * wt["soft_l2"]) * s0]
        res.append(ca.sqrt(ell * wt["wake_l2"]) * sw)
        lin += ell * (wt["soft_l1"] * (sc + s0) + wt["wake_l1"] * sw)
        # envelope curvature: v − v_env(s) is convex where v_env'' ≤ 0 (clipped elsewhere)
        curv[int(lay.ix[k, S])] = ca.fmax(lam[int(lay.g_limit[k])], 0.0) * ca.fmax(
            -lim_dd(s_k, p), 0.0
        ) + ca.fmax(lam[int(lay.g_comfort[k])], 0.0) * ca.fmax(-env_dd(s_k, p), 0.0)
        x_prev = x
    se = w[lay.ise]
    g[lay.g_eta] = x_prev[S] + se
    res.append(ca.sqrt(wt["eta_slack"]) * se)
    res.append(ca.sqrt(wt["terminal_speed"]) * (x_prev[V] - ps["v_ref"]))
    r = ca.vertcat(*res)
    f = ca.sumsqr(r) + lin
    g_all = ca.vertcat(*g)
    # Hessian approximation: Gauss–Newton of the residuals + convex row curvature + prox
    jr = ca.jacobian(r, w)
    hess = 2.0 * ca.mtimes(jr.T, jr) + ca.diag(curv)
    if not feed:  # the wake rows are convex in the variables (α linear)
        wake_l = ca.dot(ca.fmax(lam[lay.g_wake.tolist()], 0.0), g_all[lay.g_wake.tolist()])
        hess += ca.hessian(wake_l, w)[0]
    hess += HESSIAN_PROX * ca.SX.eye(lay.nw)
    nlp = {"x": w, "p": p, "f": f, "g": g_all}
    return nlp, lam, hess, lay


class _Shift:
    """Moving a solution on one period on the block grid (precomputed gathers).

    Node j (period K_j = L_1 + … + L_j) of the new plan lies at period K_j + 1 of the old
    one: its states and slacks are interpolated linearly between the old nodes around it
    (the longitudinal ones are then exact up to the model's curvature inside a block; the
    first :data:`controllers.mpc.problem.FINE_STEPS` blocks are single periods, so there
    the shift is exact), the last node is stepped on one period through the model; block
    j's command is the old block's that holds at the new block's first period. Multipliers
    of node rows come from the old node at or after K_j + 1, those of block rows (dynamics,
    jerk) from the old block of the new block's first period. With one period per block
    (``blocking="full"``) this is the plain shift by one stage.
    """

    def __init__(self, lay: _Layout, blocks: np.ndarray) -> None:
        m = lay.n
        k_end = np.cumsum(blocks)  # K_1..K_M
        k_start = k_end - blocks  # K_0..K_{M−1}
        if blocks[0] != 1:
            raise ValueError(f"blocks = {blocks.tolist()}: the first block must be one period")
        self.node_k = k_end - 1  # period index of node j in the problem's (N,) arrays
        self.block_k0 = k_start  # first period of block j
        self.m = m
        nodes = np.concatenate([[0], k_end])
        lo = np.empty(m, dtype=np.int64)  # old node index (1-based) below, weight to above
        wt = np.zeros(m)
        node_src = np.empty(m, dtype=np.int64)  # 0-based old node for node rows
        for j in range(m):
            t = k_end[j] + 1
            if t > nodes[-1]:
                lo[j], wt[j], node_src[j] = m, 0.0, m - 1
                continue
            q = int(np.searchsorted(nodes, t, side="right") - 1)  # nodes[q] ≤ t < nodes[q+1]
            lo[j] = q
            if q < m:
                wt[j] = (t - nodes[q]) / (nodes[q + 1] - nodes[q])
            node_src[j] = min(q if wt[j] == 0.0 else q + 1, m) - 1
        block_src = np.minimum(np.searchsorted(k_end, k_start + 1, side="right"), m - 1)
        hi = np.minimum(lo + 1, m)
        self.extrapolate_last = bool(k_end[-1] + 1 > nodes[-1])
        # gathers over the whole primal vector: w_new = (1 − wt)·w[src_lo] + wt·w[src_hi]
        src_lo = np.arange(lay.nw)
        src_hi = np.arange(lay.nw)
        weight = np.zeros(lay.nw)
        node_cols = np.column_stack([lay.ix, lay.isc, lay.is0, lay.isw])  # (M, 10)
        for j in range(m):
            src_lo[node_cols[j]] = node_cols[lo[j] - 1]
            src_hi[node_cols[j]] = node_cols[hi[j] - 1]
            weight[node_cols[j]] = wt[j]
        src_lo[lay.iu] = lay.iu[block_src]
        src_hi[lay.iu] = lay.iu[block_src]
        self.src_lo, self.src_hi, self.weight = src_lo, src_hi, weight
        self.s_origin = int(lay.ix[0, S])  # old node 1 = the new x_0's position
        self.s_cols = lay.ix[:, S]
        self.last_lon = lay.ix[-1, :NX]
        self.last_u = int(lay.iu[-1])
        # multipliers: node rows from node_src, block rows from block_src
        g_src = np.arange(lay.ng)
        for rows in (lay.g_limit, lay.g_comfort, lay.g_vmin, lay.g_gap, lay.g_stop,
                     lay.g_wake):
            g_src[rows] = rows[node_src]
        g_src[lay.g_jerk] = lay.g_jerk[block_src]
        g_src[lay.g_dyn] = lay.g_dyn[block_src]
        self.g_src = g_src

    def primal(self, old: np.ndarray, model: LinearModel) -> np.ndarray:
        """``old`` (a solution) moved on one period."""
        w = old[self.src_lo] * (1.0 - self.weight) + old[self.src_hi] * self.weight
        if self.extrapolate_last:
            w[self.last_lon] = model.step(old[self.last_lon], old[self.last_u])
        w[self.s_cols] -= old[self.s_origin]
        return w


class _Buffers:
    """The RTI Functions called through CasADi's function buffers: inputs and outputs are
    numpy arrays bound once (no per-call conversion; the linearisation's sparse outputs are
    the QP's sparse inputs, nonzeros in place). Holds raw pointers into its arrays and the
    parameter vector ``p``: never pickled (rebuilt after a copy).

    ``lin`` and ``g`` (generated C, stateless) keep one buffer. The QP gets a fresh buffer
    at every call: HPIPM's conic evaluated twice through one buffer reuses its memory
    without re-initialising it and returns wrong steps from the second call on (measured:
    off by 15 m/s² on the second RTI iteration of one problem), while a fresh buffer gives
    ``conic.call``'s step to the last bit (tests) at about 0.09 ms less a call."""

    def __init__(self, fns: dict[str, ca.Function], p: np.ndarray, lay: _Layout) -> None:
        lin, g_fn = fns["lin"], fns["g"]
        nw, ng = lay.nw, lay.ng
        self.p = p
        self.w, self.lam = np.zeros(nw), np.zeros(ng)
        self.g0, self.jac, self.grad, self.hess = (
            np.zeros(lin.sparsity_out(i).nnz()) for i in range(4)
        )
        self.lba, self.uba = np.zeros(ng), np.zeros(ng)
        self.lbx, self.ubx = np.zeros(nw), np.zeros(nw)
        self.dw, self.cost, self.lam_a, self.lam_x = (
            np.zeros(nw), np.zeros(1), np.zeros(ng), np.zeros(nw)
        )
        self.g_new = np.zeros(ng)
        self._qp_in = [
            memoryview(a)
            for a in (self.hess, self.grad, self.jac, self.lba, self.uba, self.lbx, self.ubx,
                      np.zeros(nw), np.zeros(nw), np.zeros(ng))  # x0, lam_x0, lam_a0: 0
        ]  # q, p: empty
        self._qp_out = [memoryview(a) for a in (self.dw, self.cost, self.lam_a, self.lam_x)]
        self._keep: list = []  # the buffers (and the Functions they point into) stay alive
        self.lin = self._bind(lin, [self.w, p, self.lam],
                              [self.g0, self.jac, self.grad, self.hess])
        self.g = self._bind(g_fn, [self.w, p], [self.g_new])

    def _bind(self, fn: ca.Function, args: list[np.ndarray], res: list[np.ndarray]) -> Any:
        buf, call = fn.buffer()
        for i, a in enumerate(args):
            buf.set_arg(i, memoryview(a))
        for i, a in enumerate(res):
            buf.set_res(i, memoryview(a))
        self._keep.append((buf, fn))
        return call

    def qp(self, fn: ca.Function, raises: bool) -> dict[str, Any]:
        """Solve the QP in the bound arrays with ``fn`` (a fresh buffer); its stats (only
        ``{"success": True}`` when ``raises``: a solver built with ``error_on_fail`` raises
        on failure, and building the stats dict costs about 40 µs)."""
        buf, call = fn.buffer()
        for i, a in enumerate(self._qp_in):
            buf.set_arg(i, a)
        for i, a in enumerate(self._qp_out):
            buf.set_res(i, a)
        try:
            call()
        except RuntimeError:
            return dict(buf.stats()) | {"success": False}
        return _OK if raises else dict(buf.stats())


class CasadiMPC(MpcBase):
    """Nonlinear MPC (see module docstring). Options: :class:`CasadiOptions`."""

    name = "mpc-casadi"
    options_model = CasadiOptions
    _unpicklable_attrs: ClassVar[tuple[str, ...]] = ("_fns", "_bufs")

    def __init__(self, options: CasadiOptions | None = None, **kwargs: Any) -> None:
        self._fns: dict[str, ca.Function] | None = None
        self._bufs: _Buffers | None = None
        self._fns_key: tuple | None = None
        self._fns_model: LinearModel | None = None
        self._model_key: tuple | None = None
        super().__init__(options, **kwargs)
        opts = self.options
        assert isinstance(opts, CasadiOptions)
        self.solver_name = opts.solver
        self.max_sqp_iter = opts.max_sqp_iter
        self.segment_slots = opts.segment_slots
        self.lateral_cost = opts.lateral_cost
        self.solver_options = dict(opts.solver_options)
        rti = {k: v for k, v in self.solver_options.items() if k in RTI_DEFAULTS}
        extra = set(self.solver_options) - set(RTI_DEFAULTS) - {"hpipm", "qpsol"}
        if opts.solver not in NLPSOL_SOLVERS and extra:
            raise ValueError(
                f"solver_options = {sorted(extra)!r}: unknown for solver {opts.solver!r}; "
                f"allowed keys {sorted(RTI_DEFAULTS) + ['hpipm', 'qpsol']}"
            )
        self.tol_pr = float(rti.get("tol_pr", RTI_DEFAULTS["tol_pr"]))
        self.tol_du = float(rti.get("tol_du", RTI_DEFAULTS["tol_du"]))
        self.p_slices, self.np_ = _param_layout(self.segment_slots)
        self.blocks = input_blocks(self.horizon_steps, opts.blocking)
        self.lay = _Layout(len(self.blocks))
        self._shift = _Shift(self.lay, self.blocks)
        self._model_p_key: tuple | None = None
        self._p = np.zeros(self.np_)
        self._bounds_template()

    def _reset_warm_start(self) -> None:
        self._last_w: np.ndarray | None = None
        self._last_lam_g: np.ndarray | None = None

    def _reset_solver(self) -> None:
        """Start of a trip: nothing of the solver to forget — the RTI Functions carry no
        state between calls (the warm start lives in ``_last_*``, reset by
        :meth:`_reset_warm_start`); the count of robust-mode QP retries restarts."""
        self.qp_retries = 0

    # -- building ----------------------------------------------------------------------------
    def _functions_key(self, model: LinearModel) -> tuple:
        return (
            model_pattern(model),
            tuple(int(b) for b in self.blocks),
            self.lateral_cost > 0.0,
            self.segment_slots,
            self.solver_name,
            bool(self.options.compile),
            repr(sorted((k, repr(v)) for k, v in self.solver_options.items())),
        )

    def _build(self, model: LinearModel) -> dict[str, ca.Function]:
        """The Functions of one RTI step for ``model`` (cached per process)."""
        key = self._functions_key(model)
        if key in _FUNCTIONS:
            return _FUNCTIONS[key]
        lay = self.lay
        fns: dict[str, ca.Function] = {}
        digest = _structure_digest(model, key)
        cached = None
        if self.options.compile and self.solver_name not in NLPSOL_SOLVERS:
            cached = load_compiled(("rti_lin", "rti_g"), "sleepcruise_rti", digest)
        if cached is not None:  # the compiled library of this structure: no graph to build
            lin_fn, g_fn = cached
            fns.update(lin=lin_fn, g=g_fn)
            qp = {"h": lin_fn.sparsity_out(3), "a": lin_fn.sparsity_out(1)}
            self._add_qp(fns, qp, lay)
            _FUNCTIONS[key] = fns
            return fns
        nlp, lam, hess, lay = _build_nlp(
            model, tuple(int(b) for b in self.blocks), self.segment_slots,
            self.lateral_cost > 0.0,
        )
        w, p, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
        if self.solver_name == "ipopt":
            opts: dict[str, Any] = {
                "print_time": False,
                "ipopt": {
                    "print_level": 0,
                    "sb": "yes",
                    "max_iter": 200,
                    "tol": 1e-6,
                    "warm_start_init_point": "yes",
                    "warm_start_bound_push": 1e-6,
                    "warm_start_mult_bound_push": 1e-6,
                    "mu_init": 1e-3,
                },
            }
            opts.update(self.solver_options)
            fns["nlp"] = ca.nlpsol("mpc_ipopt", "ipopt", nlp, opts)
        elif self.solver_name in NLPSOL_SOLVERS:  # sqpmethod with the RTI's Hessian
            lam_f = ca.SX.sym("lam_f")
            opts = {
                "print_time": False,
                "hess_lag": ca.Function(
                    "gn_hess", [w, p, lam_f, lam], [hess],
                    ["x", "p", "lam_f", "lam_g"], ["hess"],
                ),
                "max_iter": self.max_sqp_iter,
                "tol_pr": 1e-5,
                "tol_du": 1e-4,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "error_on_fail": False,
                "qpsol": self.solver_name.removeprefix("sqp-"),
                "qpsol_options": {"error_on_fail": False}
                | ({"print_iter": False, "print_header": False, "print_info": False}
                   if self.solver_name == "sqp-qrqp" else {"osqp": {"verbose": False}}),
            }
            opts.update(self.solver_options)
            fns["nlp"] = ca.nlpsol("mpc_sqp", "sqpmethod", nlp, opts)
        jac = ca.jacobian(g, w)
        grad = ca.gradient(f, w)
        evals = {
            "lin": ca.Function(
                "rti_lin", [w, p, lam], [g, jac, grad, hess], ["w", "p", "lam"],
                ["g", "jac", "grad", "hess"],
            ),
            "g": ca.Function("rti_g", [w, p], [g], ["w", "p"], ["g"]),
        }
        if self.options.compile:
            evals = compiled_functions(evals, "sleepcruise_rti", digest) or evals
        fns.update(evals)
        self._add_qp(fns, {"h": hess.sparsity(), "a": jac.sparsity()}, lay)
        _FUNCTIONS[key] = fns
        return fns

    def _add_qp(self, fns: dict[str, ca.Function], qp: dict[str, ca.Sparsity],
                lay: _Layout) -> None:
        """The QP solver(s) of the RTI step for the QP's sparsity ``qp`` into ``fns``."""
        name = self.solver_name
        if name == "rti-hpipm":
            hp = dict(HPIPM_DEFAULTS)
            hp.update(self.solver_options.get("hpipm", {}))
            qopts: dict[str, Any] = {
                "N": lay.n + 1,
                "nx": lay.hp_nx,
                "nu": lay.hp_nu,
                "ng": lay.hp_ng,
                "inf": QP_INF,
                "hpipm": hp,
                "error_on_fail": True,  # a failed QP raises: stats are read only then
            }
            fns["qp"] = ca.conic("rti_qp", "hpipm", qp, qopts)
            # the same QP in HPIPM's robust mode: a retry when the fast mode stops short
            robust = qopts | {"hpipm": hp | {"mode": "robust", "iter_max": 200}}
            fns["qp_retry"] = ca.conic("rti_qp_robust", "hpipm", qp, robust)
        elif name == "rti-osqp":
            qopts = {
                "osqp": {
                    "verbose": False,
                    "eps_abs": 1e-5,
                    "eps_rel": 1e-5,
                    "polish": True,
                    "max_iter": 20000,
                },
                "error_on_fail": False,
            }
            qopts.update(self.solver_options.get("qpsol", {}))
            fns["qp"] = ca.conic("rti_qp", "osqp", qp, qopts)
        elif name == "rti-qrqp":
            qopts = {
                "print_iter": False,
                "print_header": False,
                "print_info": False,
                "error_on_fail": False,
                "max_iter": 1000,
            }
            qopts.update(self.solver_options.get("qpsol", {}))
            fns["qp"] = ca.conic("rti_qp", "qrqp", qp, qopts)

    def _prepare(self, problem: StepProblem) -> None:
        if self._fns is None or self._fns_model is not problem.model:
            key = self._functions_key(problem.model)
            if self._fns is None or self._fns_key != key:
                self._fns = self._build(problem.model)
                self._fns_key = key
                self._bufs = None
            self._fns_model = problem.model
        if self._model_key != problem.model.key:  # another model: the warm start is stale
            if self._model_key is not None:
                self._reset_warm_start()
            self._model_key = problem.model.key
        self._model_parameters(problem.model)

    # -- one step: numbers -------------------------------------------------------------------
    def _model_parameters(self, model: LinearModel) -> None:
        """Write the model's parameters into the parameter vector (once per model)."""
        opts = self.options
        assert isinstance(opts, CasadiOptions)
        key = (model.key, opts.curve_transition_m, opts.lateral_cost)
        if self._model_p_key == key:
            return
        sl = self.p_slices
        for k, v in model_params(model, opts.curve_transition_m, opts.lateral_cost).items():
            self._p[sl[k]] = v
        self._model_p_key = key

    def _pack_segments(self, problem: StepProblem) -> None:
        """The preview's segments into their parameter slots (sorted by start, padded; the
        farther ones merged conservatively into the last slot)."""
        m = self.segment_slots
        nl = problem.nonlinear
        st, en, bd = problem.seg_start, problem.seg_end, problem.seg_bound
        ks, ke, kp = nl.kappa_start, nl.kappa_end, nl.seg_kappa
        if st.size > 1 and np.any(st[1:] < st[:-1]):
            order = np.argsort(st, kind="stable")
            st, en, bd = st[order], en[order], bd[order]
            ks, ke, kp = ks[order], ke[order], kp[order]
        if st.size > m:
            rest = slice(m - 1, None)
            worst = m - 1 + int(np.argmax(np.abs(kp[rest])))
            st = np.append(st[: m - 1], st[rest].min())
            en = np.append(en[: m - 1], np.inf)
            bd = np.append(bd[: m - 1], bd[rest].min())
            ks = np.append(ks[: m - 1], ks[rest].min())
            ke = np.append(ke[: m - 1], np.inf)
            kp = np.append(kp[: m - 1], kp[worst])
        n_s = st.size
        o = self.p_slices["seg_start"].start  # seg_start … kappa: six slots of m in a row
        view = self._p[o : o + 6 * m].reshape(6, m)
        view[:, n_s:] = CA_BIG
        view[5, n_s:] = 0.0
        for i, v in enumerate((st, en, bd, ks, ke, kp)):
            view[i, :n_s] = v
        np.clip(view, -CA_BIG, CA_BIG, out=view)

    def _params(self, problem: StepProblem) -> np.ndarray:
        """This step's parameter vector (the object's own buffer, rewritten at each call; the
        model's part written once per model by :meth:`_model_parameters`)."""
        self._model_parameters(problem.model)
        p = self._p
        sl = self.p_slices
        x0 = sl["x0"].start
        p[x0 : x0 + NX] = problem.x0
        p[x0 + NX : x0 + NXC] = problem.nonlinear.lat0
        self._pack_segments(problem)
        p[sl["stop_point"]] = min(problem.stop_point, CA_BIG)
        p[sl["decel"]] = problem.decel_mps2
        p[sl["decel_lim"]] = problem.decel_limit_mps2
        p[sl["headway"]] = problem.headway_s
        p[sl["v_ref"]] = problem.v_ref
        w = problem.weights
        p[sl["weights"]] = [w[k] for k in PARAM_WEIGHTS]
        return p

    def _bounds_template(self) -> None:
        """The bounds that never change (``_lbx`` … ``_ubg``, finite: ±:data:`QP_INF`)."""
        lay = self.lay
        self._lbx = np.full(lay.nw, -QP_INF)
        self._ubx = np.full(lay.nw, QP_INF)
        for cols in (lay.isc, lay.is0, lay.isw):
            self._lbx[cols] = 0.0
        self._lbx[lay.ise] = 0.0
        self._lbg = np.full(lay.ng, -QP_INF)
        self._ubg = np.zeros(lay.ng)
        self._lbg[lay.g_dyn.ravel()] = 0.0
        self._ubg[lay.g_vmin] = QP_INF
        self._ubg[lay.g_eta] = QP_INF

    def _bounds(self, problem: StepProblem) -> tuple[np.ndarray, ...]:
        """(lbx, ubx, lbg, ubg) of this step, ±:data:`QP_INF` standing for no bound; the
        rows of node j take the problem's numbers at its period (``node_k``)."""
        lay = self.lay
        k = self._shift.node_k
        lbx = self._lbx.copy()
        ubx = self._ubx.copy()
        lbx[lay.iu] = problem.u_lo
        ubx[lay.iu] = problem.u_hi
        lbg = self._lbg.copy()
        ubg = self._ubg.copy()
        lbg[lay.g_jerk] = -problem.du_max
        ubg[lay.g_jerk] = problem.du_max
        inf = QP_INF
        ubg[lay.g_limit] = np.where(problem.limit_on[k], problem.nonlinear.lim_relax[k], inf)
        ubg[lay.g_comfort] = np.where(problem.comfort_on[k], 0.0, inf)
        lbg[lay.g_vmin] = np.where(problem.vmin_on[k], 0.0, -inf)
        ubg[lay.g_wake] = problem.wake_bound
        gap = problem.gap_rhs[k]
        ubg[lay.g_gap] = np.where(gap >= BIG, inf, gap)
        ubg[lay.g_stop] = np.where(problem.stop_on[k], min(problem.stop_rel, inf), inf)
        lbg[lay.g_eta] = -inf if problem.s_req_rel <= -BIG else problem.s_req_rel
        return lbx, ubx, lbg, ubg

    def _shifted_guess(self, problem: StepProblem) -> np.ndarray:
        """The last solution moved on one period (:class:`_Shift`; positions re-based on
        the new x_0, the last node stepped on through the model)."""
        old = self._last_w
        assert old is not None
        return self._shift.primal(old, problem.model)

    def _block_commands(self, problem: StepProblem) -> np.ndarray:
        """Block commands U_1..U_M (m/s²) to restart from: the last applied plan shifted to
        now (its last command held; each block takes the command at its first period) or,
        without one, holding the current acceleration; clipped in turn to the command and
        jerk bounds along the lag's response over each block."""
        n = self.horizon_steps
        u = np.full(n, float(problem.x0[A]))
        plan = self._plan
        if plan is not None:
            i = int(round((problem.time_s - plan.time_s) / self.period_s))
            if 0 <= i < n:
                rest = plan.u_mps2[i:]
                u[: rest.size] = rest
                u[rest.size :] = rest[-1]
        ub = u[self._shift.block_k0]
        e = float(problem.model.a_d[A, A])
        a = float(problem.x0[A])
        du = problem.du_max
        for j, length in enumerate(self.blocks):
            ub[j] = min(max(ub[j], problem.u_lo, a - du), problem.u_hi, a + du)
            decay = e ** int(length)
            a = decay * a + (1.0 - decay) * ub[j]
        return ub

    def _lateral_rollout(self, problem: StepProblem, lon: np.ndarray) -> np.ndarray:
        """Lateral wrist states y_0..y_N (N+1, 2) along the longitudinal states ``lon``
        (N+1, 5): a_lat,k = v_k² κ(s_k) held over period k, exact ZOH (the NLP's model)."""
        model = problem.model
        nl = problem.nonlinear
        kappa = curvature_profile(
            lon[:, S], nl.kappa_start, nl.kappa_end, nl.seg_kappa, nl.curve_transition_m
        )
        a_lat = lon[:, V] ** 2 * kappa
        lat = np.empty((lon.shape[0], 2))
        lat[0] = nl.lat0
        for k in range(lon.shape[0] - 1):
            lat[k + 1] = model.lat_a_d @ lat[k] + model.lat_b_d * a_lat[k]
        return lat

    def _rollout_guess(self, problem: StepProblem) -> np.ndarray:
        """A consistent start (after a fallback, a hold or at a trip's start): the block
        commands rolled out from the current state through the NLP's own model, both axes,
        period by period, and the soft rows' slacks set so they hold — never a stale,
        possibly infeasible iterate."""
        lay = self.lay
        model = problem.model
        nl = problem.nonlinear
        ub = self._block_commands(problem)
        lon = model.rollout(problem.x0, np.repeat(ub, self.blocks))  # x_0..x_N
        lat = self._lateral_rollout(problem, lon)
        nodes = self._shift.node_k + 1
        a_lat = lon[:, V] ** 2 * curvature_profile(
            lon[:, S], nl.kappa_start, nl.kappa_end, nl.seg_kappa, nl.curve_transition_m
        )
        w0 = np.zeros(lay.nw)
        w0[lay.iu] = ub
        w0[lay.ix[:, :NX]] = lon[nodes]
        w0[lay.ix[:, NX:]] = lat[nodes]
        alpha = lon[nodes] @ model.wrist_row
        alpha_lat = lat[nodes] @ model.lat_row + model.lat_feedthrough * a_lat[nodes]
        mag = np.sqrt(alpha**2 + alpha_lat**2 + WAKE_EPS_MPS2**2)
        w0[lay.isw] = np.maximum(mag - problem.wake_bound, 0.0)
        w0[lay.is0] = np.maximum(-lon[nodes, V], 0.0)
        w0[lay.ise] = max(problem.s_req_rel - lon[-1, S], 0.0)
        p = self._params(problem)
        assert self._fns is not None
        g = self._fns["g"](w0, p).full().ravel()
        comfort = g[lay.g_comfort] + w0[lay.isc]  # v − v_env(s)
        w0[lay.isc] = np.maximum(comfort, 0.0)
        return w0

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
        if "max" in low and "iter" in low:
            return "iteration_limit"
        if "time" in low or "cpu" in low:
            return "time_limit"
        return "numerical"

    def _worst_row(self, g: np.ndarray, lbg: np.ndarray, ubg: np.ndarray) -> str:
        """Name and stage of the most violated hard row (for failure texts)."""
        lay = self.lay
        viol = np.maximum(np.maximum(lbg - g, g - ubg), 0.0)
        row = int(lay.g_hard[np.argmax(viol[lay.g_hard])])
        for name in ("jerk", "limit", "gap", "stop", "dyn"):
            rows = getattr(lay, f"g_{name}")
            hit = np.argwhere(rows == row)
            if hit.size:
                return f"{name} row of stage {int(hit[0, 0])}"
        return f"row {row}"

    # -- one step: solve ---------------------------------------------------------------------
    def _solve(self, problem: StepProblem) -> Plan | None:
        if self.solver_name in NLPSOL_SOLVERS:
            return self._solve_nlpsol(problem)
        return self._solve_rti(problem)

    def _fail(self, category: str, detail: str) -> None:
        self._last_failure = f"{category}: casadi {self.solver_name}: {detail}"
        self._reset_warm_start()

    def _plan_from(self, w: np.ndarray, problem: StepProblem, iterations: int,
                   status: str) -> Plan:
        """The plan on the period grid: block commands held over their periods, states
        rolled out through the exact model (they equal the NLP's node states to its
        dynamics tolerance)."""
        u = np.repeat(w[self.lay.iu], self.blocks)
        return Plan(
            time_s=problem.time_s,
            position_m=problem.position_m,
            u_mps2=u,
            x=problem.model.rollout(problem.x0, u),
            iterations=iterations,
            status=status,
        )

    def _solve_rti(self, problem: StepProblem) -> Plan | None:
        t0 = perf_counter()
        assert self._fns is not None
        lay = self.lay
        qp = self._fns["qp"]
        self._params(problem)
        lbx, ubx, lbg, ubg = self._bounds(problem)
        budget = self._time_budget_s()
        restart = self._last_w is None or self._last_lam_g is None
        if restart:
            w = self._rollout_guess(problem)
            lam_g = np.zeros(lay.ng)
            max_iter = max(self.options.max_restart_iter, self.max_sqp_iter)
            tol_du = min(RESTART_STEP_TOL, self.tol_du)
        else:
            w = self._shifted_guess(problem)
            assert self._last_lam_g is not None
            lam_g = self._last_lam_g[self._shift.g_src]
            max_iter = self.max_sqp_iter
            tol_du = self.tol_du
        if self._bufs is None:
            self._bufs = _Buffers(self._fns, self._p, lay)
        b = self._bufs
        np.copyto(b.w, w)
        np.copyto(b.lam, lam_g)
        it = 0
        status = ""
        viol_hard = np.inf
        hard, refine = lay.g_hard, lay.g_refine
        raises = self.solver_name == "rti-hpipm"
        while it < max_iter:
            b.lin()  # g0, jac, grad, hess at (w, p, lam)
            np.subtract(lbg, b.g0, out=b.lba)
            np.subtract(ubg, b.g0, out=b.uba)
            np.subtract(lbx, b.w, out=b.lbx)
            np.subtract(ubx, b.w, out=b.ubx)
            stats = b.qp(qp, raises)
            it += 1
            if not stats["success"] and "qp_retry" in self._fns:
                stats = b.qp(self._fns["qp_retry"], raises)
                self.qp_retries += 1
            if not stats["success"]:
                status = HPIPM_STATUS.get(stats.get("return_status")) or str(
                    stats.get("return_status", "unknown")
                )
                self._fail(self._classify(status, perf_counter() - t0), f"QP: {status}")
                return None
            dw = b.dw
            if not np.all(np.isfinite(dw)):
                self._fail("numerical", "QP: non-finite step")
                return None
            b.w += dw
            np.copyto(b.lam, b.lam_a)
            b.g()  # g at the new w
            g_new = b.g_new
            viol = np.maximum(lbg - g_new, g_new - ubg)
            viol_hard = max(float(viol[hard].max()), 0.0)
            viol_refine = max(float(viol[refine].max()), 0.0)
            status = f"rti {it} step(s)"
            if viol_refine <= self.tol_pr and float(np.max(np.abs(dw))) <= tol_du:
                break
            elapsed = perf_counter() - t0
            if budget is not None and elapsed * (it + 1) / it > budget:
                break  # no time for another step
        w = b.w.copy()
        lam_g = b.lam.copy()
        elapsed = perf_counter() - t0
        if budget is not None and elapsed > budget:
            self._fail("time_limit", f"{elapsed * 1e3:.1f} ms over the {budget * 1e3:.1f} ms "
                       "budget")
            return None
        if viol_hard > ACCEPT_VIOLATION:
            worst = self._worst_row(g_new, lbg, ubg)
            self._fail("iteration_limit", f"{worst} violated by {viol_hard:.3g} after {it} "
                       "step(s)")
            return None
        self._last_w = w
        self._last_lam_g = lam_g
        return self._plan_from(w, problem, it, status)

    def _solve_nlpsol(self, problem: StepProblem) -> Plan | None:
        assert self._fns is not None
        solver = self._fns["nlp"]
        p = self._params(problem)
        lbx, ubx, lbg, ubg = (np.where(np.abs(b) >= QP_INF, np.sign(b) * np.inf, b)
                              for b in self._bounds(problem))
        w0 = self._rollout_guess(problem) if self._last_w is None else self._shifted_guess(
            problem
        )
        t0 = perf_counter()
        res = solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        elapsed = perf_counter() - t0
        stats = solver.stats()
        status = str(stats.get("return_status", "unknown"))
        budget = self._time_budget_s()
        if not stats.get("success", False) or (budget is not None and elapsed > budget):
            self._fail(self._classify(status, elapsed), status)
            return None
        w = np.asarray(res["x"]).ravel()
        self._last_w = w
        self._last_lam_g = np.asarray(res["lam_g"]).ravel()
        return self._plan_from(w, problem, int(stats.get("iter_count", -1)), status)
