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

The NLP is laid out in stages, as a structure-exploiting QP solver wants it (HPIPM's
[x_0 u_0 x_1 u_1 …] order, x_0 a parameter): stage 0 holds u_0; stage k = 1..N−1 holds
x_k = [s, v, a, x_w, ẋ_w, y_w, ẏ_w] and its "controls" [u_k, σ_c,k, σ_0,k, σ_w,k] (the
slacks of x_k's soft rows); stage N holds x_N and [σ_c, σ_0, σ_w, σ_e]; an empty stage N+1
closes it (HPIPM's last stage has no controls). Constraints, per stage: the dynamics gap
f(x_k, u_k) − x_{k+1} = 0, then the stage's rows (jerk |u_k − a_k| ≤ j τ; limit, comfort,
v ≥ 0, lead gap, stop line and wake rows of x_k; the ETA row at stage N).

Solver (chosen by measurement, ``sleepcruise bench mpc``): the **real-time iteration**
(RTI, Diehl, Bock & Schlöder 2005). Each control period takes one Gauss–Newton SQP step
from the previous solution shifted one period: a CasADi Function (one per NLP structure,
cached per process; generated C compiled once and cached on disk, option ``compile``; the
model's matrices are parameters) evaluates the constraints, their Jacobian, the cost
gradient and a convex Hessian approximation at that point, and the QP in the step is solved
by HPIPM (``ca.conic``, the stage layout above, "speed" mode, retried once in "robust" mode
when it stops short). ``solver="rti-osqp"`` / ``"rti-qrqp"`` use CasADi's OSQP / qrqp for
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

import fcntl
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from time import perf_counter
from typing import Any, ClassVar, Literal

import casadi as ca
import numpy as np
from pydantic import Field

from controllers.mpc.base import MpcBase, Plan
from controllers.mpc.model import NX, A, LinearModel, S, V
from controllers.mpc.options import MpcOptions
from controllers.mpc.problem import (
    BIG,
    STOP_CRAWL_SPEED_MPS,
    STOP_SMOOTH_M,
    StepProblem,
    curvature_profile,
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
#: HPIPM's own settings (``solver_options["hpipm"]`` merges over them): the "speed" mode
#: (measured on one QP of a default trip: HPIPM's own time 0.8 ms against 9 ms in "robust"
#: mode, and no fallback in either over 1,117 replayed steps), tolerances well below the
#: solution accuracy the car can tell
HPIPM_DEFAULTS: dict[str, Any] = {
    "mode": "speed",
    "iter_max": 100,
    "res_g_max": 1e-6,
    "res_b_max": 1e-8,
    "res_d_max": 1e-8,
    "res_m_max": 1e-6,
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
    :func:`compiled_functions`); without a compiler, or with ``compile=False``, CasADi's
    virtual machine evaluates them (same numbers to rounding, about twice as slow)."""

    solver: SolverName = "rti-hpipm"
    max_sqp_iter: int = Field(2, ge=1, le=100)
    max_restart_iter: int = Field(6, ge=1, le=100)
    segment_slots: int = Field(8, ge=2, le=32)
    lateral_cost: float = Field(0.0, ge=0.0, le=10.0)
    compile: bool = True
    solver_options: dict[str, Any] = Field(default_factory=dict)



def cache_dir() -> Path:
    """Where compiled CasADi Functions are kept: ``$SLEEPCRUISE_CACHE/casadi`` or
    ``$XDG_CACHE_HOME/sleepcruise/casadi`` (default ``~/.cache/sleepcruise/casadi``)."""
    root = os.environ.get("SLEEPCRUISE_CACHE")
    if root:
        return Path(root) / "casadi"
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg) / "sleepcruise" / "casadi"


def compiled_functions(fns: dict[str, ca.Function], tag: str) -> dict[str, ca.Function] | None:
    """``fns`` as one compiled shared library (C from CasADi's code generator, ``cc -O1``),
    loaded with ``ca.external``; the library is cached under :func:`cache_dir` by the hash
    of its source, so a process builds it once per model. ``None`` (with a warning) when no
    C compiler is found or the build fails."""
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        warnings.warn("mpc-casadi: no C compiler found; evaluating in CasADi's VM", stacklevel=2)
        return None
    gen = ca.CodeGenerator(f"{tag}.c", {"with_header": False})
    for f in fns.values():
        gen.add(f)
    src = gen.dump()
    digest = hashlib.sha256((src + ca.__version__).encode()).hexdigest()[:16]
    folder = cache_dir()
    lib = folder / f"{tag}_{digest}.so"
    if not lib.exists():
        folder.mkdir(parents=True, exist_ok=True)
        with open(folder / f"{tag}_{digest}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # one process compiles, the others wait for it
            if not lib.exists() and not _compile(cc, src, lib, tag):
                return None
    return {k: ca.external(f.name(), str(lib)) for k, f in fns.items()}


def _compile(cc: str, src: str, lib: Path, tag: str) -> bool:
    """Compile C source ``src`` into the shared library ``lib`` (atomically); False (with a
    warning) when the compiler fails."""
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        c_file = Path(tmp) / f"{tag}.c"
        c_file.write_text(src)
        out = Path(tmp) / lib.name
        cmd = [cc, "-O1", "-fPIC", "-shared", "-o", str(out), str(c_file), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            warnings.warn(
                f"mpc-casadi: compiling the RTI Functions failed ({done.stderr[:200]}); "
                "evaluating in CasADi's VM",
                stacklevel=3,
            )
            return False
        os.replace(out, lib)  # atomic: readers never see a half-written library
    return True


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
        ("scalars", 5),  # period (s), lag (s), jerk-cost factor (s), curvature ramp (m),
        # weight of the lateral wrist cost relative to the longitudinal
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
    jerk_factor = tau * (1.0 - np.exp(-2.0 * dt / tau)) / 2.0
    return {
        "a_d": model.a_d.ravel(order="F"),
        "b_d": model.b_d,
        "lat_a_d": model.lat_a_d.ravel(order="F"),
        "lat_b_d": model.lat_b_d,
        "wrist_row": model.wrist_row,
        "lat_row": model.lat_row,
        "scalars": np.array([dt, tau, jerk_factor, transition_m, lateral_cost]),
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
    model: LinearModel, n: int, m: int
) -> tuple[dict[str, ca.SX], ca.SX, ca.SX, _Layout]:
    """The NLP (stage order) as SX: ``{"x", "p", "f", "g"}``, the multipliers' symbol, the
    Hessian approximation and the layout. Only the structure of ``model`` is built in
    (:func:`model_pattern`); its numbers are parameters (:func:`model_params`)."""
    lay = _Layout(n)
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
    dt, tau, jerk_factor, transition_m, lat_cost = ca.vertsplit(ps["scalars"])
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
    for k in range(n):
        u = w[int(lay.iu[k])]
        x = w[lay.ix[k].tolist()]
        lon_prev, lat_prev = x_prev[:NX], x_prev[NX:]
        a_lat_prev = lon_prev[V] ** 2 * kappa_of(lon_prev[S])
        nxt = ca.vertcat(a_d @ lon_prev + b_d * u, la_d @ lat_prev + lb_d * a_lat_prev)
        for i, row in enumerate(lay.g_dyn[k]):
            g[row] = nxt[i] - x[i]
        g[lay.g_jerk[k]] = u - lon_prev[A]
        res.append(ca.sqrt(wt["jerk"] * jerk_factor) * (u - lon_prev[A]) / tau)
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
        root_w = ca.sqrt(wt["wrist"] * dt)
        res += [root_w * alpha_lon, ca.sqrt(lat_cost) * root_w * alpha_lat]
        res += [ca.sqrt(wt["soft_l2"]) * sc, ca.sqrt(wt["soft_l2"]) * s0]
        res.append(ca.sqrt(wt["wake_l2"]) * sw)
        lin += wt["soft_l1"] * (sc + s0) + wt["wake_l1"] * sw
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


class CasadiMPC(MpcBase):
    """Nonlinear MPC (see module docstring). Options: :class:`CasadiOptions`."""

    name = "mpc-casadi"
    options_model = CasadiOptions
    _unpicklable_attrs: ClassVar[tuple[str, ...]] = ("_fns",)

    def __init__(self, options: CasadiOptions | None = None, **kwargs: Any) -> None:
        self._fns: dict[str, ca.Function] | None = None
        self._fns_key: tuple | None = None
        self._model_key: tuple | None = None
        super().__init__(options, **kwargs)
        opts = self.options
        assert isinstance(opts, CasadiOptions)
        self.solver_name = opts.solver
        self.max_sqp_iter = opts.max_sqp_iter
        self.segment_slots = opts.segment_slots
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
        self.lay = _Layout(self.horizon_steps)

    def _reset_warm_start(self) -> None:
        self._last_w: np.ndarray | None = None
        self._last_lam_g: np.ndarray | None = None
        self._last_lam_x: np.ndarray | None = None

    def _reset_solver(self) -> None:
        """Start of a trip: nothing of the solver to forget — the RTI Functions carry no
        state between calls (the warm start lives in ``_last_*``, reset by
        :meth:`_reset_warm_start`); the count of robust-mode QP retries restarts."""
        self.qp_retries = 0

    # -- building ----------------------------------------------------------------------------
    def _functions_key(self, model: LinearModel) -> tuple:
        return (
            model_pattern(model),
            self.horizon_steps,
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
        nlp, lam, hess, lay = _build_nlp(model, self.horizon_steps, self.segment_slots)
        w, p, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
        fns: dict[str, ca.Function] = {}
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
            evals = compiled_functions(evals, "sleepcruise_rti") or evals
        fns.update(evals)
        qp = {"h": hess.sparsity(), "a": jac.sparsity()}
        name = self.solver_name
        if name == "rti-hpipm":
            hp = dict(HPIPM_DEFAULTS)
            hp.update(self.solver_options.get("hpipm", {}))
            qopts: dict[str, Any] = {
                "N": self.horizon_steps + 1,
                "nx": lay.hp_nx,
                "nu": lay.hp_nu,
                "ng": lay.hp_ng,
                "inf": QP_INF,
                "hpipm": hp,
                "error_on_fail": False,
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
        _FUNCTIONS[key] = fns
        return fns

    def _prepare(self, problem: StepProblem) -> None:
        key = self._functions_key(problem.model)
        if self._fns is None or self._fns_key != key:
            self._fns = self._build(problem.model)
            self._fns_key = key
        if self._model_key != problem.model.key:  # another model: the warm start is stale
            if self._model_key is not None:
                self._reset_warm_start()
            self._model_key = problem.model.key

    # -- one step: numbers -------------------------------------------------------------------
    def _pack_segments(self, problem: StepProblem) -> dict[str, np.ndarray]:
        m = self.segment_slots
        nl = problem.nonlinear
        order = np.argsort(problem.seg_start, kind="stable")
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
        opts = self.options
        assert isinstance(opts, CasadiOptions)
        for k, v in model_params(
            problem.model, opts.curve_transition_m, opts.lateral_cost
        ).items():
            p[sl[k]] = v
        return p

    def _bounds(self, problem: StepProblem) -> tuple[np.ndarray, ...]:
        lay = self.lay
        lbx = np.full(lay.nw, -np.inf)
        ubx = np.full(lay.nw, np.inf)
        lbx[lay.iu] = problem.u_lo
        ubx[lay.iu] = problem.u_hi
        for cols in (lay.isc, lay.is0, lay.isw):
            lbx[cols] = 0.0
        lbx[lay.ise] = 0.0
        lbg = np.full(lay.ng, -np.inf)
        ubg = np.zeros(lay.ng)
        lbg[lay.g_dyn.ravel()] = 0.0
        lbg[lay.g_jerk] = -problem.du_max
        ubg[lay.g_jerk] = problem.du_max
        ubg[lay.g_limit] = np.where(problem.limit_on, problem.nonlinear.lim_relax, np.inf)
        ubg[lay.g_comfort] = np.where(problem.comfort_on, 0.0, np.inf)
        lbg[lay.g_vmin] = np.where(problem.vmin_on, 0.0, -np.inf)
        ubg[lay.g_vmin] = np.inf
        ubg[lay.g_wake] = problem.wake_bound
        ubg[lay.g_gap] = np.where(problem.gap_rhs >= BIG, np.inf, problem.gap_rhs)
        ubg[lay.g_stop] = np.where(problem.stop_on, problem.stop_rel, np.inf)
        lbg[lay.g_eta] = -np.inf if problem.s_req_rel <= -BIG else problem.s_req_rel
        ubg[lay.g_eta] = np.inf
        return lbx, ubx, lbg, ubg

    def _shifted_guess(self, problem: StepProblem) -> np.ndarray:
        """The last solution shifted one period (positions re-based on the new x_0)."""
        lay = self.lay
        old = self._last_w
        assert old is not None
        w0 = np.empty(lay.nw)
        x_old = old[lay.ix]
        x_new = np.empty_like(x_old)
        x_new[:-1] = x_old[1:]
        x_new[-1] = x_old[-1]
        x_new[-1, :NX] = problem.model.step(x_old[-1, :NX], old[lay.iu[-1]])
        x_new[:, S] -= x_old[0, S]
        w0[lay.ix] = x_new
        for cols in (lay.iu, lay.isc, lay.is0, lay.isw):
            w0[cols[:-1]] = old[cols[1:]]
            w0[cols[-1]] = old[cols[-1]]
        w0[lay.ise] = old[lay.ise]
        return w0

    def _command_guess(self, problem: StepProblem) -> np.ndarray:
        """Commands u_0..u_{N−1} (m/s²) to restart from: the last applied plan shifted to now
        (its last command held) or, without one, holding the current acceleration; clipped
        in turn to the command and jerk bounds along the lag's response."""
        n = self.horizon_steps
        u = np.full(n, float(problem.x0[A]))
        plan = self._plan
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
        lay = self.lay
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
        w0 = np.zeros(lay.nw)
        w0[lay.iu] = u
        w0[lay.ix[:, :NX]] = lon[1:]
        w0[lay.ix[:, NX:]] = lat[1:]
        alpha = lon[1:] @ model.wrist_row
        alpha_lat = lat[1:] @ model.lat_row + model.lat_feedthrough * a_lat[1:]
        mag = np.sqrt(alpha**2 + alpha_lat**2 + WAKE_EPS_MPS2**2)
        w0[lay.isw] = np.maximum(mag - problem.wake_bound, 0.0)
        w0[lay.is0] = np.maximum(-lon[1:, V], 0.0)
        w0[lay.ise] = max(problem.s_req_rel - lon[-1, S], 0.0)
        p = self._params(problem)
        assert self._fns is not None
        g = np.asarray(self._fns["g"](w0, p)).ravel()
        comfort = g[lay.g_comfort] + w0[lay.isc]  # v − v_env(s)
        w0[lay.isc] = np.maximum(comfort, 0.0)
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
        if "max" in low and "iter" in low:
            return "iteration_limit"
        if "time" in low or "cpu" in low:
            return "time_limit"
        return "numerical"

    @staticmethod
    def _violation(g: np.ndarray, lbg: np.ndarray, ubg: np.ndarray, rows: np.ndarray) -> float:
        gr = g[rows]
        return float(np.max(np.maximum(np.maximum(lbg[rows] - gr, gr - ubg[rows]), 0.0)))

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

    def _solve_rti(self, problem: StepProblem) -> Plan | None:
        t0 = perf_counter()
        assert self._fns is not None
        lay = self.lay
        lin, qp, g_fn = self._fns["lin"], self._fns["qp"], self._fns["g"]
        p = self._params(problem)
        lbx, ubx, lbg, ubg = self._bounds(problem)
        budget = self._time_budget_s()
        restart = self._last_w is None or self._last_lam_g is None
        if restart:
            w = self._rollout_guess(problem)
            lam_g = np.zeros(lay.ng)
            lam_x = np.zeros(lay.nw)
            max_iter = max(self.options.max_restart_iter, self.max_sqp_iter)
            tol_du = min(RESTART_STEP_TOL, self.tol_du)
        else:
            w = self._shifted_guess(problem)
            g_blocks = [lay.g_dyn, lay.g_jerk, lay.g_limit, lay.g_comfort, lay.g_vmin,
                        lay.g_gap, lay.g_stop, lay.g_wake]
            x_blocks = [lay.ix, lay.iu, lay.isc, lay.is0, lay.isw]
            assert self._last_lam_g is not None and self._last_lam_x is not None
            lam_g = self._shift_duals(self._last_lam_g, g_blocks)
            lam_x = self._shift_duals(self._last_lam_x, x_blocks)
            max_iter = self.max_sqp_iter
            tol_du = self.tol_du
        lbx_f = np.maximum(lbx, -QP_INF)
        ubx_f = np.minimum(ubx, QP_INF)
        lbg_f = np.maximum(lbg, -QP_INF)
        ubg_f = np.minimum(ubg, QP_INF)
        it = 0
        status = ""
        viol_hard = np.inf
        while it < max_iter:
            g0, jac, grad, hess = lin(w, p, lam_g)
            g0 = np.asarray(g0).ravel()
            qp_args = {
                "h": hess, "g": grad, "a": jac, "lba": lbg_f - g0, "uba": ubg_f - g0,
                "lbx": lbx_f - w, "ubx": ubx_f - w,
            }
            sol = qp(**qp_args)
            stats = qp.stats()
            it += 1
            if not stats.get("success", False) and "qp_retry" in self._fns:
                retry = self._fns["qp_retry"]
                sol = retry(**qp_args)
                stats = retry.stats()
                self.qp_retries += 1
            if not stats.get("success", False):
                status = HPIPM_STATUS.get(stats.get("return_status")) or str(
                    stats.get("return_status", "unknown")
                )
                self._fail(self._classify(status, perf_counter() - t0), f"QP: {status}")
                return None
            dw = np.asarray(sol["x"]).ravel()
            if not np.all(np.isfinite(dw)):
                self._fail("numerical", "QP: non-finite step")
                return None
            w = w + dw
            lam_g = np.asarray(sol["lam_a"]).ravel()
            lam_x = np.asarray(sol["lam_x"]).ravel()
            g_new = np.asarray(g_fn(w, p)).ravel()
            viol_hard = self._violation(g_new, lbg, ubg, lay.g_hard)
            viol_refine = self._violation(g_new, lbg, ubg, lay.g_refine)
            step = float(np.max(np.abs(dw)))
            status = f"rti {it} step(s)"
            if viol_refine <= self.tol_pr and step <= tol_du:
                break
            elapsed = perf_counter() - t0
            if budget is not None and elapsed * (it + 1) / it > budget:
                break  # no time for another step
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
        self._last_lam_x = lam_x
        x = np.empty((self.horizon_steps + 1, NX))
        x[0] = problem.x0
        x[1:] = w[lay.ix[:, :NX]]
        return Plan(
            time_s=problem.time_s,
            position_m=problem.position_m,
            u_mps2=w[lay.iu].copy(),
            x=x,
            iterations=it,
            status=status,
        )

    def _solve_nlpsol(self, problem: StepProblem) -> Plan | None:
        assert self._fns is not None
        lay = self.lay
        solver = self._fns["nlp"]
        p = self._params(problem)
        lbx, ubx, lbg, ubg = self._bounds(problem)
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
        self._last_lam_x = np.asarray(res["lam_x"]).ravel()
        x = np.empty((self.horizon_steps + 1, NX))
        x[0] = problem.x0
        x[1:] = w[lay.ix[:, :NX]]
        return Plan(problem.time_s, problem.position_m, w[lay.iu].copy(), x,
                    int(stats.get("iter_count", -1)), status)
