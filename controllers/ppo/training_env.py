"""The vectorised training env: env → trip draw → level action → Monitor, ``n_envs`` times.

A multi-setting pool (``settings``) trains on :class:`MultiSettingEnv`: one
:class:`envs.gym.env.SleepCruiseEnv` per traffic setting (built on first use; a setting changes
traffic, signals and the vehicle's road roughness, so each keeps its own config and backend),
the episode's setting chosen by ``reset(options={"setting": k})``.

``low_level`` (a controller spec, :mod:`controllers.ppo.low_level`) seats that controller —
an MPC — in each env's longitudinal seat (each env, and each setting of a multi-setting env,
its own instance): the level the agent picks for a section is the level the MPC plans at.
None keeps the autopilot.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from controllers.ppo.data import LevelAction, TripSeedWrapper
from controllers.ppo.low_level import make_low_level
from envs.config import EnvConfig, make_env_config
from envs.gym.env import SleepCruiseEnv


class MultiSettingEnv(gym.Env):
    """Several traffic settings behind one env: ``reset(options={"setting": k, ...})`` drives
    the episode in setting ``k`` (one of ``settings``); ``info["setting"]`` reports it."""

    metadata = {"render_modes": []}

    def __init__(self, env_config: EnvConfig, settings: Sequence[int],
                 low_level: str | None = None) -> None:
        super().__init__()
        self.low_level_spec = low_level
        if len(settings) == 0:
            raise ValueError("settings: must be a non-empty list of setting indices")
        self.base_config = make_env_config(env_config)
        self.settings = tuple(int(k) for k in settings)
        self._envs: dict[int, SleepCruiseEnv] = {}
        first = self._env(self.settings[0])
        self.observation_space = first.observation_space
        self.action_space = first.action_space
        self.config = first.config
        self.setting = self.settings[0]

    def _env(self, setting: int) -> SleepCruiseEnv:
        if setting not in self._envs:
            cfg = make_env_config(self.base_config, traffic__setting_index=int(setting))
            env = SleepCruiseEnv(config=cfg)
            env.set_low_level(make_low_level(self.low_level_spec))
            self._envs[setting] = env
        return self._envs[setting]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        opts = dict(options or {})
        setting = int(opts.pop("setting", self.setting))
        if setting not in self.settings:
            raise ValueError(f"setting = {setting}: not one of this env's {list(self.settings)}")
        self.setting = setting
        env = self._env(setting)
        self.config = env.config
        obs, info = env.reset(seed=seed, options=opts)
        return obs, {**info, "setting": setting}

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self._envs[self.setting].step(action)
        return obs, reward, terminated, truncated, {**info, "setting": self.setting}

    def close(self) -> None:
        for env in self._envs.values():
            env.close()


def make_env_fn(env_config: EnvConfig, data_regime: str = "fresh",
                pool: np.ndarray | None = None, seed: int = 0,
                settings: Sequence[int] | None = None,
                low_level: str | None = None) -> Callable[[], gym.Env]:
    """A picklable thunk building one training env: env → trip draw → level action → Monitor
    (env: :class:`MultiSettingEnv` over ``settings`` when given; ``low_level``: the spec of
    the controller in its longitudinal seat, None the autopilot)."""
    sets = None if settings is None else tuple(int(k) for k in settings)

    def _make() -> gym.Env:
        env: gym.Env
        if sets is None:
            env = SleepCruiseEnv(config=env_config)
            if low_level is not None:
                env.set_low_level(make_low_level(low_level))
        else:
            env = MultiSettingEnv(env_config, sets, low_level)
        env = TripSeedWrapper(env, data_regime, pool=pool, seed=seed,  # type: ignore[arg-type]
                              settings=sets)
        if env_config.action_type == "continuous":
            env = LevelAction(env)
        return Monitor(env, info_keywords=("woke", "late_rate"))

    return _make


def make_vec_env(env_config: EnvConfig, n_envs: int = 1, data_regime: str = "fresh",
                 pool: np.ndarray | None = None, seed: int = 0,
                 vec_env: Literal["dummy", "subproc"] = "dummy",
                 settings: Sequence[int] | None = None,
                 low_level: str | None = None) -> VecEnv:
    """``n_envs`` training envs in a DummyVecEnv (one process) or SubprocVecEnv (one worker
    process each; a script using it needs the ``if __name__ == "__main__":`` guard);
    ``settings``: a multi-setting pool (:class:`MultiSettingEnv`); ``low_level``: the spec of
    the longitudinal seat's controller (None: the autopilot)."""
    fns = [make_env_fn(env_config, data_regime, pool, seed, settings, low_level)
           for _ in range(n_envs)]
    if vec_env == "subproc":
        return SubprocVecEnv(fns)
    if vec_env != "dummy":
        raise ValueError(f"vec_env = {vec_env!r}: allowed 'dummy', 'subproc'")
    return DummyVecEnv(fns)
