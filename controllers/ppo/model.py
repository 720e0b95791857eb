"""The untrained PPO agent (stable-baselines3) with the paper's feature extractor.

Networks: the feature extractor (:mod:`controllers.ppo.extractors`) is **shared** by actor and
critic (sb3 ``share_features_extractor=True``), with linear heads on its output (the paper's
output layer R_t = W_o h_K + b_o, ``net_arch=[]``). Why shared: the extractor dominates the
cost, and sharing halves its forward and backward passes (the ≤ 3 min budget); with 20-step
rollouts the critic's dense regression signal also trains the shared features sooner than the
policy gradient alone would. Separate extractors stay available (``share_features_extractor``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecEnv

from controllers.ppo.config import DEFAULT_LOG_STD_INIT, POLICIES, TrainConfig
from controllers.ppo.extractors import EXTRACTORS


def make_model(policy: str, env: VecEnv, seed: int = 0, lr: float = 1e-4, gamma: float = 0.99,
               n_steps: int = 20, n_epochs: int = 10, batch_size: int | None = None,
               share_features_extractor: bool = True, log_std_init: float = DEFAULT_LOG_STD_INIT,
               device: str = "cpu") -> PPO:
    """The untrained PPO agent (sb3) with the paper's extractor for ``policy``.

    Args:
        policy: "lstm", "transformer" or "mlp".
        env: the vectorised training env.
        seed: seeds torch, numpy and the envs (same seed → same initial weights).
        lr: Adam learning rate (paper: 1e-4).
        gamma: discount (paper: 0.99).
        n_steps: env steps per env per iteration (paper: 20).
        n_epochs: passes over each rollout per update (sb3 default 10).
        batch_size: minibatch; None = the whole rollout (n_steps × n_envs).
        share_features_extractor: one extractor for actor and critic (see module docstring).
        log_std_init: initial log σ of the Gaussian policy in normalised action units
            (−0.5 → σ ≈ 0.61 ≈ 3 levels; sb3's 0 would spread actions over the whole range).
        device: torch device.
    """
    if policy not in EXTRACTORS:
        raise ValueError(f"policy = {policy!r}: allowed {POLICIES}")
    policy_kwargs: dict[str, Any] = {
        "features_extractor_class": EXTRACTORS[policy],
        "features_extractor_kwargs": {},
        "net_arch": [],
        "share_features_extractor": share_features_extractor,
        "optimizer_class": torch.optim.Adam,
    }
    if isinstance(env.action_space, gym.spaces.Box):
        policy_kwargs["log_std_init"] = log_std_init
    return PPO(
        "MlpPolicy", env, learning_rate=lr, n_steps=n_steps,
        batch_size=batch_size or n_steps * env.num_envs, n_epochs=n_epochs, gamma=gamma,
        policy_kwargs=policy_kwargs, seed=seed, device=device, verbose=0,
    )


def model_from_config(config: TrainConfig, env: VecEnv) -> PPO:
    """:func:`make_model` with the settings of ``config``."""
    return make_model(config.policy, env, config.seed, config.lr, config.gamma, config.n_steps,
                      config.n_epochs, config.batch_size, config.share_features_extractor,
                      config.log_std_init, config.device)
