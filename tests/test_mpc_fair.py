"""MPCs on equal terms: the Kalman estimate in the context (truth only for an oracle),
snapshots with an MPC seated, a reused MPC object, fallbacks by category and a trip that
gives up, and bad MPC options from the command line."""

from __future__ import annotations

import copy
import pickle
import subprocess
import sys
from typing import Any

import numpy as np
import pandas as pd
import pytest

from controllers.episode import run_episode
from controllers.mpc.base import FALLBACK_CATEGORIES, failure_category
from controllers.mpc.controller import MpcController
from controllers.mpc.osqp_mpc import OsqpMPC
from controllers.registry import make
from envs.gym.env import SleepCruiseEnv
from envs.vehicle.longitudinal import LongitudinalContext
from toolkit.runner import solver_stats

ENV_KW: dict[str, Any] = {"sleep": {"threshold_mps2": 50.0}}


class _Spy(OsqpMPC):
    """An OSQP MPC that records, at every call, the context and the backend's wrist states."""

    backend: Any = None

    def command(self, ctx: LongitudinalContext) -> float:
        st = self.backend.state
        self.seen.append((ctx, st.kf_x.copy(), st.w_x.copy()))
        return super().command(ctx)

    def reset(self, *, seed: int | None = None) -> None:
        super().reset(seed=seed)
        self.seen: list[tuple[LongitudinalContext, np.ndarray, np.ndarray]] = []


def _drive_spy(oracle: bool, sections: int = 1) -> _Spy:
    env = SleepCruiseEnv(**ENV_KW)
    spy = _Spy(level=5.0, oracle=oracle)
    spy.backend = env.backend
    run_episode(MpcController(spy), env, seed=0, max_sections=sections,
                action_dtype=np.float64)
    return spy


def test_context_carries_the_kalman_estimate_not_the_truth() -> None:
    spy = _drive_spy(oracle=False)
    assert len(spy.seen) > 20
    differs = 0
    for ctx, kf_x, w_x in spy.seen:
        np.testing.assert_array_equal(ctx.wrist_state, kf_x[:, :2])
        np.testing.assert_array_equal(ctx.wrist_bias_mps2, kf_x[:, 2])
        assert ctx.wrist_state.shape == (3, 2) and ctx.wrist_bias_mps2.shape == (3,)
        assert ctx.wrist_state_true is None
        differs += int(not np.array_equal(ctx.wrist_state, w_x))
    # the estimate is not the truth (if it were, truth would leak in unnoticed)
    assert differs > len(spy.seen) // 2


def test_oracle_gets_the_truth_separately_and_says_so() -> None:
    spy = _drive_spy(oracle=True)
    for ctx, kf_x, w_x in spy.seen:
        np.testing.assert_array_equal(ctx.wrist_state, kf_x[:, :2])  # the estimate as always
        np.testing.assert_array_equal(ctx.wrist_state_true, w_x)
    assert spy.label == "mpc-osqp (oracle)"
    assert OsqpMPC().label == "mpc-osqp" and not OsqpMPC().wants_true_state
    ctrl = make("MyMPC=mpc-osqp:oracle=true")
    assert "oracle" in ctrl.label
    assert solver_stats(spy)["oracle"] is True


def test_oracle_plans_from_truth_fair_from_estimate() -> None:
    """The two variants plan from different wrist states (the oracle one from the truth)."""
    spy = _drive_spy(oracle=False)
    ctx = spy.seen[-1][0]
    fair, oracle = OsqpMPC(), OsqpMPC(oracle=True)
    from controllers.mpc.problem import build_step_problem

    p_fair = build_step_problem(ctx, fair.options, fair.model_for(ctx), None)
    np.testing.assert_array_equal(p_fair.x0[3:], ctx.wrist_state[0])
    with pytest.raises(ValueError, match="wrist_state_true"):
        build_step_problem(ctx, oracle.options, oracle.model_for(ctx), None)


# -- snapshots and reuse ---------------------------------------------------------------------
@pytest.mark.parametrize("spec", ["mpc-osqp:level=5", "mpc-casadi:level=5"])
def test_snapshot_restore_with_mpc_seated(spec: str) -> None:
    env = SleepCruiseEnv(**ENV_KW)
    ctrl = make(spec)
    env.reset(seed=0)
    ctrl.reset(seed=0)
    env.unwrapped.set_low_level(ctrl.low_level())
    env.step(np.array([5.0]))
    snap = env.unwrapped.snapshot()
    pickle.dumps(snap)  # a snapshot can leave the process too
    tables = []
    for _ in range(2):
        env.unwrapped.restore(snap)
        env.step(np.array([5.0]))
        tables.append(env.unwrapped.trip_record().sections.drop(columns="decision_time_s"))
    pd.testing.assert_frame_equal(tables[0], tables[1])


@pytest.mark.parametrize("osqp_settings", [{}, {"max_iter": 25}], ids=["nominal", "max_iter=25"])
def test_osqp_copy_at_any_call_continues_bit_for_bit(osqp_settings: dict[str, Any]) -> None:
    """A deep copy or a pickle of ``mpc-osqp`` taken between any two calls gives the commands
    the original gives on the same contexts: its solver is replayed (scaling, ρ, warm start,
    and, after a failed solve or a standstill hold, the iterates the next solve starts
    from). ``max_iter=25`` makes solves fail (iteration limit) so the cold restarts are
    copied too."""
    contexts = [ctx for ctx, _, _ in _drive_spy(oracle=False).seen]
    mpc = OsqpMPC(level=5.0, osqp_settings=osqp_settings, max_consecutive_fallbacks=10_000)
    copies: dict[int, OsqpMPC] = {}
    commands = []
    for k, ctx in enumerate(contexts):
        if k % 23 == 0:
            copies[k] = copy.deepcopy(mpc) if k % 2 else pickle.loads(pickle.dumps(mpc))
        commands.append(mpc.command(ctx))
    assert mpc.holds > 0
    if osqp_settings:
        assert mpc.fallbacks_by_category["iteration_limit"] > 10
    for k, clone in copies.items():
        again = [clone.command(ctx) for ctx in contexts[k:k + 40]]
        assert again == commands[k:k + 40], f"copy taken at call {k}"


def _sections(ctrl: Any, sections: int = 2) -> pd.DataFrame:
    env = SleepCruiseEnv(**ENV_KW)
    ep = run_episode(ctrl, env, seed=1, max_sections=sections, action_dtype=np.float64)
    return ep.record.sections.drop(columns="decision_time_s")


def test_reused_mpc_gives_the_same_trip_bit_for_bit() -> None:
    ctrl = make("mpc-osqp:level=5")
    first = _sections(ctrl)
    again = _sections(ctrl)
    fresh = _sections(make("mpc-osqp:level=5"))
    pd.testing.assert_frame_equal(first, again, check_exact=True)
    pd.testing.assert_frame_equal(first, fresh, check_exact=True)


# -- fallbacks by category, giving up ----------------------------------------------------------
def test_failure_categories() -> None:
    assert failure_category("infeasible: stop line") == "infeasible"
    assert failure_category("time_limit: osqp run time limit reached") == "time_limit"
    assert failure_category("iteration_limit: max iter") == "iteration_limit"
    assert failure_category("something odd") == "numerical"
    assert set(OsqpMPC().fallbacks_by_category) == set(FALLBACK_CATEGORIES)


def test_time_budget_counts_time_limit_fallbacks() -> None:
    """A per-solve budget no solve can meet (1 ns): every solve is a time_limit fallback."""
    spy = _drive_spy(oracle=False)
    mpc = OsqpMPC(time_budget_s=1e-9, max_consecutive_fallbacks=10_000)
    for ctx, _, _ in spy.seen[:30]:
        mpc.command(ctx)
    assert mpc.fallbacks_by_category["time_limit"] >= 1
    assert sum(mpc.fallbacks_by_category.values()) == mpc.fallbacks
    assert any(r.startswith("time_limit:") for r in mpc.fallback_reasons)


class _AlwaysFails(OsqpMPC):
    def _solve(self, problem: Any) -> None:
        self._last_failure = "iteration_limit: forced for the test"
        return None


def test_trip_that_keeps_falling_back_gives_up_and_is_flagged() -> None:
    mpc = _AlwaysFails(level=5.0, max_consecutive_fallbacks=7)
    env = SleepCruiseEnv(**ENV_KW)
    env.reset(seed=0)
    env.unwrapped.set_low_level(mpc)
    mpc.reset(seed=0)
    _, _, terminated, truncated, info = env.step(np.array([5.0]))
    assert info["controller_failed"] is True
    assert truncated and not terminated
    assert not info["timeout"]
    assert mpc.fallbacks == 7 and mpc.fallbacks_by_category["iteration_limit"] == 7
    sections = env.unwrapped.trip_record().sections
    assert "controller_failed" in sections.columns
    assert bool(sections["controller_failed"].iloc[-1])
    stats = solver_stats(mpc)
    assert stats["controller_failed"] is True
    assert stats["fallbacks_iteration_limit"] == 7
    assert stats["fallbacks_infeasible"] == 0
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step(np.array([5.0]))


def test_normal_trip_is_not_flagged() -> None:
    env = SleepCruiseEnv(**ENV_KW)
    ctrl = make("mpc-osqp:level=5")
    ep = run_episode(ctrl, env, seed=0, max_sections=1, action_dtype=np.float64)
    assert not ep.record.sections["controller_failed"].any()
    stats = solver_stats(ctrl.low_level())
    assert stats["controller_failed"] is False and stats["oracle"] is False
    assert all(f"fallbacks_{c}" in stats for c in FALLBACK_CATEGORIES)


# -- bad options from the command line ---------------------------------------------------------
@pytest.mark.parametrize(
    ("spec", "words"),
    [
        ("mpc-osqp:horizon_s=0", ("horizon_s", "'0'", "(0, 20]")),
        ("mpc-osqp:level=abc", ("level", "'abc'", "[0, 10]")),
        ("mpc-osqp:bogus=1", ("bogus", "unknown option")),
        ("mpc-casadi:horizon=0.2", ("horizon_s", "0.2", "5 to 200 steps")),
    ],
)
def test_cli_bad_mpc_option_is_one_line(tmp_path: Any, spec: str, words: tuple[str, ...]) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "toolkit.cli", "evaluate", "--controllers", spec,
         "--settings", "0", "--seeds", "0", "--out", str(tmp_path / "ev")],
        capture_output=True, text=True, timeout=120,
    )
    text = (out.stdout + out.stderr).strip()
    assert out.returncode != 0
    assert "Traceback" not in text
    assert len(text.splitlines()) == 1, text
    for w in words:
        assert w in text, text
