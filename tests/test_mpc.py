"""The MPCs in closed loop on the synthetic plant (tests/mpc_plant.py).

Performance is not asserted here (it lives in toolkit/bench/).
"""

from __future__ import annotations

import control
import numpy as np
import pytest
from mpc_plant import (
    PlantScenario,
    PlantSegment,
    PlantState,
    Signal,
    TripLog,
    make_context,
    record_problems,
    run_trip,
    straight_comparison_scenario,
    straight_scenario,
    urban_scenario,
)

from controllers.mpc import CasadiMPC, MpcController, OsqpMPC, weights_for_level
from controllers.mpc.model import A, V, WristParams, linear_model, longitudinal_continuous
from controllers.mpc.registration import MPCS
from controllers.registry import make
from envs.vehicle.longitudinal import LongitudinalController

LIMIT_TOL_MPS = 0.02  # speed above the limit profile tolerated (solver tolerance, sampling)
GAP_TOL_M = 0.01  # gap below the required gap tolerated
RED_UNTIL_S = 70.0  # every level reaches the signal while it is red


@pytest.fixture(scope="module")
def casadi_mpc() -> CasadiMPC:
    """One CasADi MPC for the module (its NLP is built once; trips reset it)."""
    return CasadiMPC()


@pytest.fixture(scope="module")
def safety_trips(casadi_mpc: CasadiMPC) -> dict[str, tuple[TripLog, int]]:
    """Both solvers at level 5 on the urban scenario: curve, long red, slower lead."""
    scn = urban_scenario(red_until_s=RED_UNTIL_S, lead_speed_mps=4.0)
    out = {}
    for name, ctrl in (("osqp", OsqpMPC()), ("casadi", casadi_mpc)):
        log = run_trip(ctrl, scn, 5.0)
        out[name] = (log, ctrl.fallbacks)
    return out


# -- model ------------------------------------------------------------------------------------
def test_zoh_matches_python_control() -> None:
    wrist = WristParams()
    a_c, b_c = longitudinal_continuous(0.3, wrist)
    sys_d = control.c2d(control.ss(a_c, b_c, np.eye(5), np.zeros((5, 1))), 0.1, method="zoh")
    model = linear_model(0.1, 0.3, wrist)
    np.testing.assert_allclose(model.a_d, sys_d.A, atol=1e-12)
    np.testing.assert_allclose(model.b_d, sys_d.B[:, 0], atol=1e-12)


def test_wrist_follows_slow_acceleration() -> None:
    """Quasi-static: the wrist's absolute acceleration equals the car's (physical form)."""
    model = linear_model(0.1, 0.3, WristParams())
    x = model.rollout(np.zeros(5), np.full(200, 1.0))[-1]
    assert x[A] == pytest.approx(1.0, abs=1e-6)
    assert model.wrist_accel(x) == pytest.approx(1.0, abs=1e-3)
    paper = linear_model(0.1, 0.3, WristParams(), wrist_form="paper")
    assert paper.wrist_accel(x) == pytest.approx(2.0, abs=1e-3)  # counts a twice


def test_weights_monotone_in_level() -> None:
    ws = [weights_for_level(a) for a in np.linspace(0.0, 10.0, 11)]
    for lo, hi in zip(ws, ws[1:], strict=False):
        assert hi["eta_slack"] > lo["eta_slack"]
        assert hi["terminal_speed"] > lo["terminal_speed"]
        assert hi["jerk"] == lo["jerk"] and hi["wrist"] == lo["wrist"]


# -- closed-loop safety -----------------------------------------------------------------------
@pytest.mark.parametrize("solver", ["osqp", "casadi"])
def test_never_closer_than_required_gap(safety_trips, solver: str) -> None:
    log, _ = safety_trips[solver]
    seen = np.isfinite(log.gap_m)
    margin = log.gap_m[seen] - log.required_gap_m[seen]
    assert seen.any()
    assert margin.min() < 1.0, "the ego never caught up with the lead: test would be vacuous"
    assert margin.min() >= -GAP_TOL_M


@pytest.mark.parametrize("solver", ["osqp", "casadi"])
def test_never_above_limit_profile(safety_trips, solver: str) -> None:
    log, _ = safety_trips[solver]
    assert np.max(log.speed_mps - log.limit_mps) <= LIMIT_TOL_MPS


@pytest.mark.parametrize("solver", ["osqp", "casadi"])
def test_stops_before_red_stop_line(safety_trips, solver: str) -> None:
    log, fallbacks = safety_trips[solver]
    stop_line = urban_scenario().signals[0].stop_s_m
    assert log.stop_lines_passed_red == 0
    i = np.searchsorted(log.time_s, RED_UNTIL_S - 0.5)
    assert log.speed_mps[i] < 0.05  # waiting at the line
    assert stop_line - 2.0 <= log.position_m[i] < stop_line
    assert np.isfinite(log.arrival_s)  # and it drove on when it turned green
    assert fallbacks <= 0.01 * len(log.time_s) / 10


# -- trade-off ---------------------------------------------------------------------------------
def test_higher_level_arrives_earlier_and_moves_wrist_more() -> None:
    scn = urban_scenario(with_lead=False)
    logs = [run_trip(OsqpMPC(), scn, level) for level in (0.0, 5.0, 10.0)]
    arrivals = [log.arrival_s for log in logs]
    rms = [log.rms_wrist_mps2() for log in logs]
    peaks = [float(log.wrist_mps2.max()) for log in logs]
    assert all(np.isfinite(arrivals))
    assert arrivals[0] > arrivals[1] > arrivals[2]
    assert rms[0] < rms[1] < rms[2]
    assert peaks[0] < peaks[1] < peaks[2]


# -- solver agreement --------------------------------------------------------------------------
#: the graded input grid's first move may differ from the period-by-period problem's: on
#: straight road by at most the car IMU's noise (measured max 0.011 m/s²; docs/results.md,
#: "How the MPCs work now")
GRADED_FIRST_MOVE_TOL_MPS2 = 0.02


def _first_moves(mpc: OsqpMPC | CasadiMPC, problems: list) -> np.ndarray:
    """u₀ of each problem solved in sequence (warm-starting from its own last solution)."""
    out = np.full(len(problems), np.nan)
    for i, prob in enumerate(problems):
        mpc._prepare(prob)
        plan = mpc._solve(prob)
        if plan is not None:
            out[i] = plan.u_mps2[0]
    return out


def test_first_moves_agree_on_straight_road(casadi_mpc: CasadiMPC) -> None:
    """Straight road, constant limit, slower lead, tight ETA: the NLP's lateral axis is idle,
    its envelope constant, so the period-by-period QP and the NLP (both ``blocking="full"``)
    are the same convex problem. Both are run to tight tolerances (OSQP polished to 1e-7,
    the NLP's steps to 1e-8); the wake bound, whose NLP form is smoothed by < 1e-3 m/s²,
    stays inactive. 1e-3 m/s² is far above the solver error and far below anything a car or
    a wrist could notice. The default graded input grid (fewer, longer blocks further out)
    is a smaller QP: its first move stays within :data:`GRADED_FIRST_MOVE_TOL_MPS2`."""
    recorder = OsqpMPC(osqp_settings={"eps_abs": 1e-4, "eps_rel": 3e-4})
    problems = record_problems(recorder, straight_comparison_scenario(), 5.0, 120)
    assert all(np.all(p.nonlinear.seg_kappa == 0.0) for p in problems)
    tight = {"eps_abs": 1e-7, "eps_rel": 1e-7, "polishing": True, "max_iter": 100000}
    u_full = _first_moves(OsqpMPC(blocking="full", osqp_settings=tight), problems)
    u_graded = _first_moves(OsqpMPC(osqp_settings=tight), problems)
    u_nlp = _first_moves(CasadiMPC(blocking="full",
                                   solver_options={"tol_pr": 1e-8, "tol_du": 1e-7}), problems)
    assert np.all(np.isfinite(u_full)) and np.all(np.isfinite(u_nlp))
    assert np.max(np.abs(u_full - u_nlp)) <= 1e-3
    graded = np.abs(u_graded - u_nlp)
    assert np.all(np.isfinite(graded))
    assert np.max(graded) <= GRADED_FIRST_MOVE_TOL_MPS2
    assert np.max(graded) > 1e-6  # a different (smaller) QP, not the same one
    gap_active = [p for p in problems if p.gap_rhs[0] < 1e8]
    assert gap_active, "the comparison should include following the lead"


def test_graded_and_full_grids_share_the_exact_model_and_cost() -> None:
    """The graded grid: the first periods single, blocks summing to the horizon; its plan,
    rolled out through the exact ZOH model, lands on the QP's own node states; ``"full"``
    is one block per period."""
    from controllers.mpc.problem import FINE_STEPS, input_blocks

    for n in (5, 10, 50, 200):
        blocks = input_blocks(n, "graded")
        assert blocks.sum() == n and np.all(blocks[: min(FINE_STEPS, n)] == 1)
        assert np.all(np.diff(blocks) >= 0)
        assert np.all(input_blocks(n, "full") == 1)
    assert len(input_blocks(50, "graded")) <= 15
    with pytest.raises(ValueError, match="blocking"):
        input_blocks(50, "coarse")
    scn = straight_scenario()
    ctrl = OsqpMPC(osqp_settings={"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 100000})
    ctrl.reset()
    st = PlantState(time_s=0.0, x=np.array([0.0, 8.0, 0.0, 0.0, 0.0]), lat=np.zeros(2))
    ctrl.command(make_context(scn, st, 5.0))
    plan = ctrl._plan
    assert plan is not None and plan.u_mps2.shape == (50,) and plan.x.shape == (51, 5)
    z = ctrl._last_z * ctrl.d
    nodes = np.concatenate([[0], np.cumsum(ctrl.blocks)])
    np.testing.assert_allclose(plan.x[nodes], z[ctrl.ix], rtol=1e-6, atol=1e-5)
    # commands are held over each block
    starts = nodes[:-1]
    for j, (k0, k1) in enumerate(zip(starts, nodes[1:], strict=True)):
        assert np.all(plan.u_mps2[k0:k1] == plan.u_mps2[k0]), j


# -- fallbacks ---------------------------------------------------------------------------------
def _too_fast_before_red() -> PlantScenario:
    """15 m/s with a red stop line 20 m ahead: no braking can stop before it."""
    return PlantScenario(
        segments=(PlantSegment(0.0, 400.0, 15.0),),
        signals=(Signal(stop_s_m=20.0, red_from_s=0.0, red_until_s=1e9),),
        checkpoints_m=(400.0,),
        eta_s=(30.0,),
        start_speed_mps=15.0,
    )


@pytest.mark.parametrize("solver", ["osqp", "casadi"])
def test_infeasible_start_falls_back(casadi_mpc: CasadiMPC, solver: str) -> None:
    ctrl = OsqpMPC() if solver == "osqp" else casadi_mpc
    log = run_trip(ctrl, _too_fast_before_red(), 5.0, max_time_s=8.0)
    assert ctrl.fallbacks >= 1
    assert ctrl.fallbacks_by_category["infeasible"] >= 1
    assert sum(ctrl.fallbacks_by_category.values()) == ctrl.fallbacks
    assert ctrl.consecutive_fallbacks == 0  # recovered: planning again
    assert log.accel_mps2.min() < -4.0  # the braking law brakes hard
    assert len(ctrl.solve_times_s) > 0  # once past the line, it plans again
    assert len(log.time_s) == 800  # the loop ran to the end


def test_failed_solve_shifts_previous_plan() -> None:
    scn = straight_scenario()
    ctrl = OsqpMPC(osqp_settings={"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 100000})
    ctrl.reset()
    st = PlantState(time_s=0.0, x=np.array([0.0, 8.0, 0.0, 0.0, 0.0]), lat=np.zeros(2))
    ctrl.command(make_context(scn, st, 5.0))
    plan = ctrl._plan
    assert plan is not None
    ctrl._solve = lambda problem: None  # type: ignore[method-assign]
    ctrl._last_failure = "forced"
    st2 = PlantState(time_s=0.1, x=plan.x[1].copy(), lat=np.zeros(2))
    u = ctrl.command(make_context(scn, st2, 5.0))
    assert ctrl.fallbacks == 1 and ctrl.fallback_reasons["forced"] == 1
    assert u == pytest.approx(plan.u_mps2[1])


# -- options and wrappers ----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "names"),
    [
        ({"horizon_s": -1.0}, ("horizon_s", "-1.0", "allowed")),
        ({"period_s": 0.0}, ("period_s", "0.0", "allowed")),
        ({"horizon_s": 5.05}, ("horizon_s", "5.05", "whole number")),
        ({"horizon_s": 0.3}, ("horizon_s", "0.3", "5 to 200")),
        ({"level": 11}, ("level", "11", "allowed")),
        ({"weights": {"jerkk": 1.0}}, ("jerkk", "allowed")),
        ({"weights": {"jerk": -1.0}}, ("jerk", "-1.0", "allowed")),
        ({"wake_margin": 1.5}, ("wake_margin", "1.5", "allowed")),
        ({"wrist_form": "double"}, ("wrist_form", "double", "allowed")),
        ({"horizn_s": 5.0}, ("horizn_s", "unknown", "allowed")),
    ],
)
def test_bad_options_refused(kwargs: dict, names: tuple[str, ...]) -> None:
    for cls in (OsqpMPC, CasadiMPC):
        with pytest.raises(ValueError) as err:
            cls(**kwargs)
        for name in names:
            assert name in str(err.value)


def test_bad_solver_options_refused() -> None:
    with pytest.raises(ValueError, match="solver = 'bogus'"):
        CasadiMPC(solver="bogus")
    with pytest.raises(ValueError, match="max_sqp_iter = 0"):
        CasadiMPC(max_sqp_iter=0)
    with pytest.raises(ValueError, match="osqp_settings"):
        OsqpMPC(osqp_settings=[("eps_abs", 1.0)])  # type: ignore[arg-type]


def test_controller_wrapper() -> None:
    ctrl = make("mpc-osqp:level=7")
    assert isinstance(ctrl, MpcController) and isinstance(ctrl.low_level(), OsqpMPC)
    assert ctrl.act(np.zeros((5, 14)), {}) == 7.0
    ctrl.level = 3.0
    assert ctrl.act(np.zeros((5, 14)), {}) == 3.0
    with pytest.raises(ValueError, match="level"):
        ctrl.level = 12.0
    mpc = ctrl.low_level()
    assert isinstance(mpc, LongitudinalController)
    assert mpc.compiled is False and mpc.period_s == pytest.approx(0.1)
    assert set(MPCS) == {"mpc-osqp", "mpc-casadi"}
    assert isinstance(make("mpc-casadi:max_sqp_iter=6").low_level(), CasadiMPC)


def test_command_is_a_float_with_the_speed_axis_respected() -> None:
    """Smoke: a command from standstill accelerates within the level's bound."""
    scn = straight_scenario(start_speed_mps=0.0)
    ctrl = OsqpMPC()
    st = PlantState(time_s=0.0, x=np.zeros(5), lat=np.zeros(2))
    ctx = make_context(scn, st, 5.0)
    u = ctrl.command(ctx)
    assert isinstance(u, float)
    assert 0.0 < u <= ctx.params.max_accel_mps2 + 1e-9
    assert ctrl.last_problem is not None and ctrl.last_problem.x0[V] == 0.0
