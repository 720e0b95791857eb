"""The vectorised training env: env → trip draw → level action → Monitor, ``n_envs`` times."""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from controllers.ppo.data import LevelAction, TripSeedWrapper
from envs.config import EnvConfig
from envs.env import SleepCruiseEnv


def make_env_fn(env_config: EnvConfig, data_regime: str = "fresh",
                pool: np.ndarray | None = None, seed: int = 0) -> Callable[[], gym.Env]:
    """A picklable thunk building one training env: env → trip draw → level action → Monitor."""

    def _make() -> gym.Env:
        env: gym.Env = SleepCruiseEnv(config=env_config)
        env = TripSeedWrapper(env, data_regime, pool=pool, seed=seed)  # type: ignore[arg-type]
        if env_config.action_type == "continuous":
            env = LevelAction(env)
        return Monitor(env, info_keywords=("woke", "late_rate"))

    return _make


def make_vec_env(env_config: EnvConfig, n_envs: int = 1, data_regime: str = "fresh",
                 pool: np.ndarray | None = None, seed: int = 0,
                 vec_env: Literal["dummy", "subproc"] = "dummy") -> VecEnv:
    """``n_envs`` training envs in a DummyVecEnv (one process) or SubprocVecEnv (one worker
    process each; a script using it needs the ``if __name__ == "__main__":`` guard)."""
    fns = [make_env_fn(env_config, data_regime, pool, seed) for _ in range(n_envs)]
    if vec_env == "subproc":
        return SubprocVecEnv(fns)
    if vec_env != "dummy":
        raise ValueError(f"vec_env = {vec_env!r}: allowed 'dummy', 'subproc'")
    return DummyVecEnv(fns)
