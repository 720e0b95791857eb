"""``mpc-casadi`` (the real-time-iteration NMPC) in the env: drives default trips from rest at
low, middle and high levels without fallbacks, is no later and no more waking than
``mpc-osqp``, reproduces trips bit for bit after a reset, a copy or an env snapshot, and
counts failures by category. No timing is asserted here (``sleepcruise bench mpc``)."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pandas as pd
import pytest

from controllers.episode import run_episode
from controllers.mpc import CasadiMPC, MpcController, OsqpMPC
from controllers.mpc.casadi_mpc import _FUNCTIONS
from envs.gym.env import SleepCruiseEnv

SECTIONS = 3  # sections of the default trip (setting 0, seed 0) driven per test
CATEGORIES = ("infeasible", "iteration_limit", "time_limit", "numerical")
#: wall-clock columns: never reproducible
TIMING_COLUMNS = ["decision_time_s"]


def _untimed(sections: pd.DataFrame) -> pd.DataFrame:
    return sections.drop(columns=[c for c in TIMING_COLUMNS if c in sections])


def _same_ticks(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name, strict=True)


def _env() -> SleepCruiseEnv:
    """The default trip's env (setting 0), keeping the per-tick arrays; the trip goes on
    when the infant wakes (level 10 wakes it in the first section, as ``mpc-osqp`` does), so
    every level drives all its sections and wakes are counted per section."""
    return SleepCruiseEnv({"record_ticks": True, "sleep": {"on_wake": "continue"}})


def _trip(mpc, seed: int = 0, sections: int = SECTIONS):
    return run_episode(MpcController(mpc), _env(), seed=seed, max_sections=sections)


@pytest.fixture(scope="module")
def osqp_level5():
    mpc = OsqpMPC(level=5.0)
    return _trip(mpc), mpc


@pytest.mark.parametrize("level", [0.0, 5.0, 10.0])
def test_drives_a_default_trip_from_rest(level: float, osqp_level5) -> None:
    mpc = CasadiMPC(level=level)
    ep = _trip(mpc)
    sec = ep.record.sections
    assert ep.sections == SECTIONS and len(sec) == SECTIONS  # every section driven to its end
    assert not sec["controller_failed"].any() and not sec["timeout"].any()
    assert not ep.info.get("controller_failed", False)
    assert ep.record.ticks["speed_mps"][0] < 0.01  # starts from rest (first tick recorded)
    assert ep.record.ticks["speed_mps"].max() > 5.0  # and it drives
    assert len(mpc.solve_times_s) > 500
    # nominal settings: no fallback at all; every one would be counted with its category
    assert mpc.fallbacks == 0, dict(mpc.fallback_reasons)
    assert sum(mpc.fallbacks_by_category.values()) == mpc.fallbacks
    assert set(mpc.fallbacks_by_category) == set(CATEGORIES)
    if level == 5.0:  # the NMPC's edge over the linear MPC costs neither time nor sleep
        osqp_ep, _ = osqp_level5
        ref = osqp_ep.record.sections
        # arrival at the last checkpoint (ata_s is the time since the trip's start)
        assert sec["ata_s"].iloc[-1] <= ref["ata_s"].iloc[-1] * 1.01
        assert sec["woke"].sum() <= ref["woke"].sum()
        assert sec["peak_wrist_true_mps2"].max() <= ref["peak_wrist_true_mps2"].max() + 0.05


def test_reuse_on_the_same_trip_is_bit_for_bit() -> None:
    mpc = CasadiMPC(level=5.0)
    first = _trip(mpc, seed=1, sections=2)
    second = _trip(mpc, seed=1, sections=2)
    pd.testing.assert_frame_equal(
        _untimed(first.record.sections), _untimed(second.record.sections), check_exact=True
    )
    _same_ticks(first.record.ticks, second.record.ticks)


def test_env_snapshot_restore_is_bit_for_bit() -> None:
    """Branch a trip after its first section: the restored env (holding a deep copy of the
    MPC, whose CasADi Functions are dropped and re-fetched) drives the rest identically."""
    env = _env()
    mpc = CasadiMPC(level=5.0)
    env.set_low_level(mpc)
    mpc.reset(seed=0)
    env.reset(seed=0)
    env.step(np.array([5.0], dtype=np.float32))
    snap = env.snapshot()
    assert snap["low_level"]._fns is None  # dropped by the copy
    for _ in range(2):
        env.step(np.array([5.0], dtype=np.float32))
    first = env.trip_record()
    env.restore(snap)
    for _ in range(2):
        env.step(np.array([5.0], dtype=np.float32))
    second = env.trip_record()
    pd.testing.assert_frame_equal(
        _untimed(first.sections), _untimed(second.sections), check_exact=True
    )
    _same_ticks(first.ticks, second.ticks)


def test_copies_drop_and_refetch_the_functions() -> None:
    mpc = CasadiMPC(level=0.0)
    first = _untimed(_trip(mpc, seed=1, sections=1).record.sections)
    assert mpc._fns and mpc._fns_key in _FUNCTIONS
    deep = copy.deepcopy(mpc)
    assert deep._fns is None
    clone = pickle.loads(pickle.dumps(mpc))
    assert clone._fns is None
    # the clone fetches the (stateless, shared) Functions again and drives the same trip
    again = _untimed(_trip(clone, seed=1, sections=1).record.sections)
    pd.testing.assert_frame_equal(again, first, check_exact=True)


def test_failure_is_categorised() -> None:
    mpc = CasadiMPC(level=5.0)
    assert mpc._classify("Maximum_Iterations_Exceeded", 0.0) == "iteration_limit"
    assert mpc._classify("Infeasible_Problem_Detected", 0.0) == "infeasible"
    assert mpc._classify("Search_Direction_Becomes_Too_Small", 0.0) == "numerical"
    timed = CasadiMPC(level=5.0, time_budget_s=0.001)
    assert timed._classify("Maximum_Iterations_Exceeded", 0.5) == "time_limit"


def test_time_budget_is_a_counted_time_limit_fallback() -> None:
    """A budget no solve can meet: every solve is a ``time_limit`` fallback, the braking law
    drives, and after ``max_consecutive_fallbacks`` the MPC gives up (the trip ends,
    flagged)."""
    mpc = CasadiMPC(level=5.0, time_budget_s=1e-6, max_consecutive_fallbacks=5)
    ep = _trip(mpc, sections=1)
    assert mpc.fallbacks_by_category["time_limit"] == mpc.fallbacks >= 5
    assert all(r.startswith("time_limit: ") for r in mpc.fallback_reasons)
    assert bool(ep.record.sections["controller_failed"].any()) or ep.info.get(
        "controller_failed", False
    )


def test_restart_after_a_fallback_is_consistent() -> None:
    """After a failed solve the next one starts from the rolled-out restart point (no stale
    iterate): a forced failure mid-trip costs one fallback and the trip goes on."""
    mpc = CasadiMPC(level=5.0)
    solve = mpc._solve_rti
    calls = {"n": 0}

    def flaky(problem):
        calls["n"] += 1
        if calls["n"] == 200:
            mpc._fail("numerical", "forced")
            return None
        if calls["n"] == 201:
            assert mpc._last_w is None  # the warm start was dropped: a restart
        return solve(problem)

    mpc._solve_rti = flaky  # type: ignore[method-assign]
    ep = _trip(mpc, sections=1)
    assert calls["n"] > 201
    assert mpc.fallbacks == 1 and mpc.fallbacks_by_category["numerical"] == 1
    assert not ep.record.sections["controller_failed"].any()


def test_bad_solver_options_refused() -> None:
    with pytest.raises(ValueError, match="solver_options"):
        CasadiMPC(solver_options={"tol_prr": 1e-3})
    with pytest.raises(ValueError, match="max_restart_iter"):
        CasadiMPC(max_restart_iter=0)


# -- the input-block grid ------------------------------------------------------------------
def _curve_problem(mpc):
    """The step problem of the urban scenario 10 m before its 1/60 m⁻¹ curve at 15 m/s
    (the lateral axis busy), for ``mpc``'s model."""
    from mpc_plant import PlantState, make_context, urban_scenario

    from controllers.mpc.problem import build_step_problem

    scn = urban_scenario()
    st = PlantState(time_s=0.0, x=np.array([290.0, 15.0, 0.0, 0.0, 0.0]), lat=np.zeros(2))
    ctx = make_context(scn, st, 5.0)
    return scn, build_step_problem(ctx, mpc.options, mpc.model_for(ctx), None)


def test_blocking_option_and_grid() -> None:
    from controllers.mpc.problem import input_blocks
    from controllers.registry import make

    graded = CasadiMPC()
    assert graded.options.blocking == "graded"
    np.testing.assert_array_equal(graded.blocks, input_blocks(50, "graded"))
    assert graded.lay.n == len(graded.blocks) == 13 and graded.blocks.sum() == 50
    full = make("mpc-casadi:blocking=full").low_level()
    assert isinstance(full, CasadiMPC) and full.lay.n == 50 and np.all(full.blocks == 1)
    with pytest.raises(ValueError, match=r"blocking = 'coarse': allowed one of"):
        CasadiMPC(blocking="coarse")
    with pytest.raises(ValueError, match="blocking"):
        make("mpc-casadi:blocking=coarse")


def test_full_grid_shift_is_the_one_stage_shift() -> None:
    """With one period per block the precomputed shift is the plain shift by one stage:
    x_k ← x_{k+1}, u_k ← u_{k+1}, slacks likewise, the last ones held (the last state
    stepped on through the model), positions re-based on the new x_0."""
    mpc = CasadiMPC(blocking="full")
    lay = mpc.lay
    _, problem = _curve_problem(mpc)
    rng = np.random.default_rng(0)
    old = rng.normal(size=lay.nw)
    new = mpc._shift.primal(old, problem.model)
    x_old = old[lay.ix]
    expect = np.empty_like(x_old)
    expect[:-1] = x_old[1:]
    expect[-1] = x_old[-1]
    expect[-1, :5] = problem.model.step(x_old[-1, :5], old[lay.iu[-1]])
    expect[:, 0] -= x_old[0, 0]
    np.testing.assert_array_equal(new[lay.ix], expect)
    for cols in (lay.iu, lay.isc, lay.is0, lay.isw):
        np.testing.assert_array_equal(new[cols[:-1]], old[cols[1:]])
        assert new[cols[-1]] == old[cols[-1]]
    # the multipliers: every row of stage k takes stage k+1's
    np.testing.assert_array_equal(mpc._shift.g_src[lay.g_limit[:-1]], lay.g_limit[1:])
    np.testing.assert_array_equal(mpc._shift.g_src[lay.g_dyn[:-1]], lay.g_dyn[1:])


def test_blocked_prediction_equals_the_plant_at_every_period() -> None:
    """On the graded grid (13 shooting intervals for 50 periods) the NLP's node states are
    what an independent plant simulation gives under the plan's commands, period by
    period: the longitudinal axis through python-control's ZOH, the lateral wrist driven
    by v²κ(s) (the scenario's own curvature ramps) held over each period. The plan holds
    each command over its block, and its states are the exact rollout."""
    import control

    from controllers.mpc.model import longitudinal_continuous, wrist_continuous

    mpc = CasadiMPC(max_sqp_iter=30, solver_options={"tol_pr": 1e-10, "tol_du": 1e-9})
    scn, problem = _curve_problem(mpc)
    mpc._prepare(problem)
    plan = mpc._solve(problem)
    assert plan is not None
    w = mpc._last_w
    lay = mpc.lay
    nodes = np.concatenate([[0], np.cumsum(mpc.blocks)])
    for k0, k1 in zip(nodes[:-1], nodes[1:], strict=True):
        assert np.all(plan.u_mps2[k0:k1] == plan.u_mps2[k0])
    dt = mpc.period_s
    a_c, b_c = longitudinal_continuous(scn.actuator_lag_s, scn.wrist)
    lon_d = control.c2d(control.ss(a_c, b_c, np.eye(5), np.zeros((5, 1))), dt, method="zoh")
    wa, wb = wrist_continuous(scn.wrist)
    lat_d = control.c2d(control.ss(wa, wb, np.eye(2), np.zeros((2, 1))), dt, method="zoh")
    x = problem.x0.copy()
    y = problem.nonlinear.lat0.copy()
    lon, lat = [x.copy()], [y.copy()]
    for u in plan.u_mps2:
        kappa = scn.curvature_at(problem.position_m + x[0])
        y = lat_d.A @ y + lat_d.B[:, 0] * (x[1] ** 2 * kappa)
        x = lon_d.A @ x + lon_d.B[:, 0] * u
        lon.append(x.copy())
        lat.append(y.copy())
    lon_a, lat_a = np.array(lon), np.array(lat)
    assert np.max(np.abs(lat_a)) > 1e-3  # the curve moves the lateral wrist
    np.testing.assert_allclose(plan.x, lon_a, atol=1e-9)
    np.testing.assert_allclose(w[lay.ix[:, :5]], lon_a[nodes[1:]], atol=1e-6)
    np.testing.assert_allclose(w[lay.ix[:, 5:]], lat_a[nodes[1:]], atol=1e-6)


def test_buffered_qp_equals_the_conic_call() -> None:
    """The QP through a fresh function buffer per call gives ``conic.call``'s step to the
    last bit, RTI iteration after iteration (a reused buffer does not: see ``_Buffers``)."""
    mpc = CasadiMPC()
    _, problem = _curve_problem(mpc)
    mpc._prepare(problem)
    fns = mpc._fns
    w = mpc._rollout_guess(problem)
    p = mpc._params(problem).copy()
    lbx, ubx, lbg, ubg = mpc._bounds(problem)
    from controllers.mpc.casadi_mpc import _Buffers

    buf = _Buffers(fns, mpc._p, mpc.lay)
    buf.w[:] = w
    for _ in range(3):
        buf.lin()
        g0, jac, grad, hess = fns["lin"](buf.w, p, buf.lam)
        np.testing.assert_array_equal(np.asarray(g0).ravel(), buf.g0)
        np.subtract(lbg, buf.g0, out=buf.lba)
        np.subtract(ubg, buf.g0, out=buf.uba)
        np.subtract(lbx, buf.w, out=buf.lbx)
        np.subtract(ubx, buf.w, out=buf.ubx)
        ref = fns["qp"](h=hess, g=grad, a=jac, lba=buf.lba, uba=buf.uba, lbx=buf.lbx,
                        ubx=buf.ubx)
        assert buf.qp(fns["qp"], raises=True)["success"]
        np.testing.assert_array_equal(np.asarray(ref["x"]).ravel(), buf.dw)
        np.testing.assert_array_equal(np.asarray(ref["lam_a"]).ravel(), buf.lam_a)
        buf.w += buf.dw
        buf.lam[:] = buf.lam_a


def test_graded_first_moves_agree_with_the_graded_linear_mpc() -> None:
    """Straight road (the lateral axis idle, the envelopes constant): on the same graded
    grid the NMPC and the linear MPC solve the same convex problem — wrist cost at every
    period, jerk² integrated exactly per block, soft rows weighted by the periods a node
    stands for, rows at the nodes — so their first moves agree when both are solved
    tightly (the same bound the full grids meet, ``tests/test_mpc.py``)."""
    from mpc_plant import record_problems, straight_comparison_scenario

    recorder = OsqpMPC(osqp_settings={"eps_abs": 1e-4, "eps_rel": 3e-4})
    problems = record_problems(recorder, straight_comparison_scenario(), 5.0, 120)
    tight = {"eps_abs": 1e-7, "eps_rel": 1e-7, "polishing": True, "max_iter": 100000}
    qp = OsqpMPC(osqp_settings=tight)
    nlp = CasadiMPC(solver_options={"tol_pr": 1e-8, "tol_du": 1e-7})
    diff = []
    for prob in problems:
        for m in (qp, nlp):
            m._prepare(prob)
        a, b = qp._solve(prob), nlp._solve(prob)
        assert a is not None and b is not None
        diff.append(abs(a.u_mps2[0] - b.u_mps2[0]))
    assert max(diff) <= 1e-3
