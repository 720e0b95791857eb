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

``bench_train`` lives in :mod:`controllers.ppo.bench` (imports torch and runs training).
"""

from controllers.ppo.agent import PPOController, controller_from_model, load_agent
from controllers.ppo.config import POLICIES, TrainConfig, make_train_config, resolve_env_config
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
