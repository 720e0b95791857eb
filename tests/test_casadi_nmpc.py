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
from envs.env import SleepCruiseEnv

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
