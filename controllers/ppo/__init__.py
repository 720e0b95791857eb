"""The paper's PPO agents (paper §IV–V): feature extractors, training, loading, benchmark.

Public API::

    from controllers.ppo import TrainConfig, train, load_agent, PPOController
    config = TrainConfig(policy="lstm", setting=3, data_regime="pool")
    model_dir = train(config, "runs/lstm-s3")     # or train("lstm", "runs/lstm-s3", setting=3)
    agent = load_agent(model_dir, env_config={"traffic": {"setting_index": 3}})
    level = agent.act(observation, info)

Modules: ``config`` (TrainConfig), ``training_env``, ``model``, ``callbacks``, ``persistence``
(files of a run), ``safe_zip`` (model zips that load without un-pickling), ``agent``
(PPOController, load_agent), ``evaluation``, ``train`` (the driver), ``low_level`` (the
longitudinal seat under the agent: the autopilot or an MPC, ``TrainConfig.low_level``),
``shipped`` (agents loadable by name, ``ppo-lstm:paper``), ``registration`` (the specs).

The training benchmark lives in :mod:`toolkit.bench.train`. The names below are imported on
first use, so that reading :class:`TrainConfig` (``sleepcruise train --help``) loads no torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

#: public name → the module that defines it (imported on first use)
_LAZY = {
    "PPOController": "controllers.ppo.agent",
    "controller_from_model": "controllers.ppo.agent",
    "load_agent": "controllers.ppo.agent",
    "POLICIES": "controllers.ppo.config",
    "TrainConfig": "controllers.ppo.config",
    "make_train_config": "controllers.ppo.config",
    "resolve_env_config": "controllers.ppo.config",
    "LevelAction": "controllers.ppo.data",
    "TripSeedWrapper": "controllers.ppo.data",
    "level_from_action": "controllers.ppo.data",
    "trip_pool": "controllers.ppo.data",
    "evaluate_rewards": "controllers.ppo.evaluation",
    "EXTRACTORS": "controllers.ppo.extractors",
    "FEATURE_SCALES": "controllers.ppo.extractors",
    "LSTMExtractor": "controllers.ppo.extractors",
    "MLPExtractor": "controllers.ppo.extractors",
    "TransformerExtractor": "controllers.ppo.extractors",
    "feature_scales": "controllers.ppo.extractors",
    "make_model": "controllers.ppo.model",
    "save_agent": "controllers.ppo.persistence",
    "train": "controllers.ppo.train",
    "make_vec_env": "controllers.ppo.training_env",
}

if TYPE_CHECKING:
    from controllers.ppo.agent import PPOController, controller_from_model, load_agent
    from controllers.ppo.config import (
        POLICIES,
        TrainConfig,
        make_train_config,
        resolve_env_config,
    )
    from controllers.ppo.data import LevelAction, TripSeedWrapper, level_from_action, trip_pool
    from controllers.ppo.evaluation import evaluate_rewards
    from controllers.ppo.extractors import (
        EXTRACTORS,
        FEATURE_SCALES,
        LSTMExtractor,
        MLPExtractor,
        TransformerExtractor,
        feature_scales,
    )
    from controllers.ppo.model import make_model
    from controllers.ppo.persistence import save_agent
    from controllers.ppo.train import train
    from controllers.ppo.training_env import make_vec_env

__all__ = [
    "EXTRACTORS", "FEATURE_SCALES", "LSTMExtractor", "MLPExtractor", "TransformerExtractor",
    "feature_scales", "LevelAction", "TripSeedWrapper", "level_from_action", "trip_pool",
    "POLICIES", "PPOController", "controller_from_model", "evaluate_rewards", "load_agent",
    "make_model", "make_vec_env", "resolve_env_config", "save_agent", "train", "TrainConfig",
    "make_train_config",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'controllers.ppo' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
