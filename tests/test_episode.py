"""The one trip loop (controllers.episode.run_episode): seats the controller's low level,
seeds controller and trip alike, is deterministic; training-time evaluation drives with it."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from controllers.base import Controller
from controllers.baselines import FixedLevel
from controllers.episode import run_episode
from envs.gym.env import SleepCruiseEnv

TINY = {"route": {"length_m": 600.0}, "sleep": {"threshold_mps2": 50.0}}


class RecordingLowLevel:
    """A Python longitudinal controller that cruises at 8 m/s and records its calls."""

    period_s = 0.1
    compiled = False

    def __init__(self) -> None:
        self.commands = 0
        self.resets: list[int | None] = []

    def reset(self, *, seed: int | None = None) -> None:
        self.resets.append(seed)

    def command(self, ctx: Any) -> float:
        self.commands += 1
        return float(np.clip(8.0 - ctx.speed_mps, -2.0, 1.0))


class MpcLike(Controller):
    """A fixed level on top and a recording controller in the longitudinal seat (as the MPCs)."""

    def __init__(self) -> None:
        self.seat = RecordingLowLevel()
        self.seeds: list[int | None] = []

    def reset(self, seed: int | None = None) -> None:
        self.seeds.append(seed)

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        return 5.0

    def low_level(self) -> RecordingLowLevel:
        return self.seat


def test_run_episode_seats_the_low_level_and_seeds_it() -> None:
    env = SleepCruiseEnv(TINY)
    ctrl = MpcLike()
    ep = run_episode(ctrl, env, seed=3, record_meta={"controller": "mpc-like"})
    assert env.low_level is ctrl.seat
    assert ctrl.seat.commands > 0  # the seated controller drove the trip
    assert ctrl.seat.resets[-1] == 3 and ctrl.seeds == [3]
    assert ep.truncated and not ep.terminated and ep.sections == ep.info["n_sections"]
    assert len(ep.act_times_s) == len(ep.step_times_s) == ep.sections
    assert ep.record.meta["controller"] == "mpc-like"
    # a controller without a low level frees the seat for the built-in autopilot
    run_episode(FixedLevel(5.0), env, seed=3, max_sections=1)
    assert env.low_level is None


def test_run_episode_is_deterministic_and_caps_sections() -> None:
    env = SleepCruiseEnv(TINY)
    a = run_episode(FixedLevel(4.0), env, seed=11)
    b = run_episode(FixedLevel(4.0), SleepCruiseEnv(TINY), seed=11)
    assert a.total_reward == b.total_reward
    pd.testing.assert_frame_equal(a.record.sections, b.record.sections)
    cut = run_episode(FixedLevel(4.0), env, seed=11, max_sections=1)
    assert cut.sections == 1 and cut.truncated and len(cut.record.sections) == 1
    # the trip seed may come from the reset options; the controller is seeded with it too
    ctrl = MpcLike()
    c = run_episode(ctrl, env, options={"trip_seed": 11}, max_sections=1)
    assert ctrl.seeds == [11] and c.record.meta["trip_seed"] == 11


def test_training_time_evaluation_drives_with_the_low_level() -> None:
    from controllers.ppo import evaluate_rewards

    ctrl = MpcLike()
    rewards = evaluate_rewards(ctrl, TINY, [3, 4])
    assert ctrl.seat.commands > 0 and ctrl.seeds == [3, 4]
    expected = [run_episode(MpcLike(), SleepCruiseEnv(TINY), seed=s).total_reward for s in (3, 4)]
    assert rewards.tolist() == expected
    # ...and the seat changes the trip: the autopilot at the same level scores otherwise
    assert evaluate_rewards(FixedLevel(5.0), TINY, [3, 4]).tolist() != expected
