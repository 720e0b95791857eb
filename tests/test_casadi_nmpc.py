"""``mpc-casadi`` in the env: drives from rest at low, middle and high levels, snapshots and
reuse reproduce trips, failures carry a category. No timing is asserted here."""

from __future__ import annotations

import copy
import pickle

import pandas as pd
import pytest

from controllers.episode import run_episode
from controllers.mpc import CasadiMPC, MpcController
from envs.env import SleepCruiseEnv

ROUTE_M = 200.0  # the shortest route the config allows: one section, keeps the suite fast
CATEGORIES = ("infeasible", "iteration_limit", "time_limit", "numerical")


def _env() -> SleepCruiseEnv:
    return SleepCruiseEnv({"route": {"length_m": ROUTE_M}})


@pytest.mark.parametrize("level", [0.0, 5.0, 10.0])
def test_drives_from_rest_to_the_route_end(level: float) -> None:
    """Level 10 may wake the infant (so does ``mpc-osqp`` on this trip): the route's end is
    still reached and the MPC never gives up."""
    mpc = CasadiMPC(level=level)
    ep = run_episode(MpcController(mpc), _env(), seed=0)
    assert ep.truncated or ep.terminated
    sections = ep.record.sections
    assert sections["end_m"].iloc[-1] == pytest.approx(ROUTE_M)
    assert not sections["controller_failed"].any() and not sections["timeout"].any()
    assert not ep.info.get("controller_failed", False)
    assert len(mpc.solve_times_s) > 0
    # every fallback is counted with a categorised reason
    assert sum(mpc.fallback_reasons.values()) == mpc.fallbacks
    for reason in mpc.fallback_reasons:
        assert reason.split(":", 1)[0] in CATEGORIES, reason
    assert mpc.fallbacks <= 0.02 * len(mpc.solve_times_s)


#: wall-clock columns: never reproducible
TIMING_COLUMNS = ["decision_time_s"]


def _untimed(sections: pd.DataFrame) -> pd.DataFrame:
    return sections.drop(columns=[c for c in TIMING_COLUMNS if c in sections])


def _sections(mpc: CasadiMPC, seed: int = 1) -> pd.DataFrame:
    ep = run_episode(MpcController(mpc), _env(), seed=seed)
    return _untimed(ep.record.sections)


def test_reuse_on_the_same_trip_is_bit_for_bit() -> None:
    mpc = CasadiMPC(level=0.0)
    first = _sections(mpc)
    second = _sections(mpc)
    pd.testing.assert_frame_equal(first, second, check_exact=True)


def test_copies_drop_and_rebuild_the_solvers() -> None:
    mpc = CasadiMPC(level=0.0)
    first = _sections(mpc)
    assert mpc._solvers
    deep = copy.deepcopy(mpc)
    assert deep._solvers is None and deep._linear is None
    clone = pickle.loads(pickle.dumps(mpc))
    assert clone._solvers is None and clone._linear is None
    # the clone rebuilds its solvers lazily and drives the same trip
    pd.testing.assert_frame_equal(_sections(clone), first, check_exact=True)


def test_failure_is_categorised() -> None:
    mpc = CasadiMPC(level=5.0)
    assert mpc._classify("Maximum_Iterations_Exceeded", 0.0) == "iteration_limit"
    assert mpc._classify("Infeasible_Problem_Detected", 0.0) == "infeasible"
    assert mpc._classify("Search_Direction_Becomes_Too_Small", 0.0) == "numerical"
    timed = CasadiMPC(level=5.0, time_budget_s=0.001)
    assert timed._classify("Maximum_Iterations_Exceeded", 0.5) == "time_limit"
