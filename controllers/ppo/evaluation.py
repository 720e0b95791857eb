"""Evaluation during training: a controller's accumulated reward on given trips."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from controllers.base import Controller
from controllers.episode import run_episode
from envs.config import EnvConfig, make_env_config
from envs.gym.env import SleepCruiseEnv


def evaluate_rewards(controller: Controller, env_config: EnvConfig | dict | None,
                     trip_seeds: Sequence[int]) -> np.ndarray:
    """Accumulated reward Σ_i R(ε_i) of ``controller`` on each trip (one per seed).

    Each trip is driven by :func:`controllers.episode.run_episode`, so a controller with a
    low level (an MPC) drives with it, as in the runner.
    """
    env = SleepCruiseEnv(config=make_env_config(env_config))
    return np.array([run_episode(controller, env, seed=int(s)).total_reward
                     for s in trip_seeds], dtype=float)
