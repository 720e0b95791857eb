"""A trained PPO agent as a controller: :class:`PPOController` and :func:`load_agent`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO

from controllers.base import Controller
from controllers.ppo.config import observation_shape
from controllers.ppo.data import level_from_action
from controllers.ppo.low_level import check_low_level, describe, make_low_level, same_low_level
from controllers.ppo.persistence import find_model, load_found_model, loading
from envs.config import EnvConfig, make_env_config
from envs.vehicle.longitudinal import LongitudinalController
from envs.vehicle.profiles import LEVEL_MAX, LEVEL_MIN


class PPOController(Controller):
    """A trained PPO agent as a :class:`controllers.base.Controller`.

    ``act`` returns the policy's deterministic level (the Gaussian's mean mapped by
    ``5 + 5·clip(a, −1, 1)``, or the most likely discrete level), clipped to [0, 10].
    ``low_level`` returns the controller the agent was trained over (``metadata["low_level"]``,
    a spec such as ``mpc-osqp``; one instance per agent), or None for the autopilot.
    """

    def __init__(self, model: PPO, metadata: dict[str, Any]) -> None:
        self.model = model
        self.metadata = metadata
        self.low_level_spec: str | None = check_low_level(metadata.get("low_level"))
        self._low_level = make_low_level(self.low_level_spec)
        self.policy_kind: str = metadata.get("policy", "")
        self.observation_shape = tuple(metadata["observation_shape"])
        self.action_type: str = metadata.get("action_type", "continuous")
        self.model.policy.set_training_mode(False)

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        obs = np.asarray(observation, dtype=np.float32)
        if obs.shape != self.observation_shape:
            raise ValueError(f"observation shape {obs.shape}: this {self.policy_kind} model "
                             f"expects {self.observation_shape}")
        action, _ = self.model.predict(obs, deterministic=True)
        if self.action_type == "continuous":
            level = level_from_action(action)
        else:
            level = float(np.asarray(action).reshape(-1)[0])
        return float(np.clip(level, LEVEL_MIN, LEVEL_MAX))

    def low_level(self) -> LongitudinalController | None:
        return self._low_level

    def __repr__(self) -> str:
        return (f"PPOController(policy={self.policy_kind!r}, "
                f"observation_shape={self.observation_shape}, "
                f"low_level={describe(self.low_level_spec)})")


#: ``load_agent(low_level=...)`` not given: seat what the agent was trained over
SAVED = "saved"


def saved_low_level(metadata: dict[str, Any]) -> str | None:
    """The low-level spec a saved agent was trained over (``model.json``'s ``low_level``, or
    its ``train_config``'s; None: the autopilot, also for models from before the field)."""
    if "low_level" in metadata:
        return metadata["low_level"]
    stored = metadata.get("train_config")
    return stored.get("low_level") if isinstance(stored, dict) else None


def check_seat(metadata: dict[str, Any], low_level: str | None, where: str) -> None:
    """Refuse a ``low_level`` that differs from the one the agent was trained over (one line
    naming both)."""
    trained = saved_low_level(metadata)
    try:
        given = check_low_level(low_level)
    except ValueError as err:
        raise ValueError(f"low_level = {low_level!r}: {err}") from None
    if not same_low_level(trained, given):
        raise ValueError(f"agent {where!r} was trained over low level {describe(trained)}, "
                         f"but low_level = {describe(given)} was given; evaluate it with "
                         f"low_level={trained or 'autopilot'} (or leave low_level out)")


def load_agent(path: str | Path, env_config: EnvConfig | dict | None = None, *,
               policy: str | None = None, strict: bool = False,
               num_threads: int | None = 1, device: str = "cpu",
               low_level: str | None = SAVED) -> PPOController:
    """Load a trained agent for an env with ``env_config``.

    Args:
        path: the model directory returned by :func:`controllers.ppo.train.train`, its run
            directory, or the zip.
        env_config: the config of the env the caller will drive (None: skip env checks).
            Always checked: the observation shape (K = ``history_length``, 14 state fields)
            and the action type. Traffic setting, route etc. may differ (a model trained on
            one setting can be evaluated on another).
        policy: the extractor the caller expects ("lstm", "transformer", "mlp"; e.g. from a
            registry spec ``ppo-lstm:PATH``); None accepts any.
        strict: also require every env-config field (except ``record_ticks``) to equal the
            training config.
        num_threads: ``torch.set_num_threads`` (None leaves it; 1 is fastest for one
            observation at a time).
        device: torch device.
        low_level: the longitudinal seat the caller expects (a spec such as ``mpc-osqp``;
            None or ``"autopilot"``: the autopilot). Left out: the seat the agent was trained
            over. The agent always drives over the seat it was trained over; a different one
            is refused.

    Raises:
        FileNotFoundError: no model at ``path``.
        ValueError: the model does not fit: names each mismatch, expected (the caller's env)
            vs found (the model); or ``low_level`` differs from the agent's (names both).
        controllers.ppo.safe_zip.UnsafeModelError (a ValueError): a hostile model folder
            (a file too large, a link or special file, a corrupt zip) or a ``low_level``
            chain that refers back to this agent or is deeper than
            :data:`controllers.ppo.persistence.MAX_LOW_LEVEL_DEPTH`.
    """
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    zip_path, json_path = find_model(Path(path))
    with loading(zip_path.parent):  # the agent's low level is built inside: chain checked
        model, meta = load_found_model(zip_path, json_path, env_config, policy=policy,
                                       strict=strict, device=device)
        if low_level != SAVED:
            check_seat(meta, low_level, str(path))
        meta = {**meta, "low_level": saved_low_level(meta)}
        return PPOController(model, meta)


def controller_from_model(model: PPO, env_config: EnvConfig | dict | None = None,
                          policy: str = "") -> PPOController:
    """Wrap an in-memory sb3 model (e.g. an untrained one from
    :func:`controllers.ppo.model.make_model`)."""
    cfg = make_env_config(env_config)
    return PPOController(model, {"policy": policy, "observation_shape": observation_shape(cfg),
                                 "action_type": cfg.action_type})
