"""The paper's PPO agents (paper §IV–V): feature extractors, training, loading, benchmark.

Public API::

    from controllers.ppo import train, load_agent, PPOController
    model_dir = train("lstm", "runs/lstm-s3", setting=3, data_regime="pool")
    agent = load_agent(model_dir, env_config={"traffic": {"setting_index": 3}})
    level = agent.act(observation, info)

``bench_train`` lives in :mod:`controllers.ppo.bench` (imports torch and runs training).
"""

from controllers.ppo.data import LevelAction, TripSeedWrapper, level_from_action, trip_pool
from controllers.ppo.extractors import (
    EXTRACTORS,
    FEATURE_SCALES,
    LSTMExtractor,
    MLPExtractor,
    TransformerExtractor,
    feature_scales,
)
from controllers.ppo.train import (
    POLICIES,
    PPOController,
    controller_from_model,
    evaluate_rewards,
    load_agent,
    make_model,
    make_vec_env,
    resolve_env_config,
    save_agent,
    train,
)

__all__ = [
    "EXTRACTORS", "FEATURE_SCALES", "LSTMExtractor", "MLPExtractor", "TransformerExtractor",
    "feature_scales", "LevelAction", "TripSeedWrapper", "level_from_action", "trip_pool",
    "POLICIES", "PPOController", "controller_from_model", "evaluate_rewards", "load_agent",
    "make_model", "make_vec_env", "resolve_env_config", "save_agent", "train",
]
