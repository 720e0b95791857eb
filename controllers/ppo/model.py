"""The untrained PPO agent (stable-baselines3) with the paper's feature extractor.

Networks: the feature extractor (:mod:`controllers.ppo.extractors`) is **shared** by actor and
critic (sb3 ``share_features_extractor=True``), with linear heads on its output (the paper's
output layer R_t = W_o h_K + b_o, ``net_arch=[]``). Why shared: the extractor dominates the
cost, and sharing halves its forward and backward passes (the ≤ 3 min budget); with 20-step
rollouts the critic's dense regression signal also trains the shared features sooner than the
policy gradient alone would. Separate extractors stay available (``share_features_extractor``).

Optimiser: Adam with sb3's ``eps = 1e-5``, as torch's *fused* Adam on CPU and CUDA (one
kernel over all parameters instead of ~5 small ops per parameter tensor: the update's
optimiser step is 2–3× cheaper with the paper's 20-sample batches). The same algorithm; its
rounding differs from the per-tensor Adam in the last bits, so weights trained before this
change are not reproduced bit for bit (``fused_adam=False`` restores the old optimiser).

Algorithm class: :class:`controllers.ppo.fast_ppo.FastPPO`, sb3's PPO with the rollout's policy
step and the update's ``evaluate_actions`` written out for the diagonal Gaussian policy (sb3's
per-call Python overhead is as large as the small networks at the paper's batch sizes). It
trains bit for bit as sb3's ``PPO`` (``lean=False`` builds that, for comparison).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import VecEnv

from controllers.ppo.config import DEFAULT_LOG_STD_INIT, POLICIES, TrainConfig
from controllers.ppo.extractors import EXTRACTORS
from controllers.ppo.fast_ppo import FastPPO


def make_model(policy: str, env: VecEnv, seed: int = 0, lr: float = 1e-4, gamma: float = 0.99,
               n_steps: int = 20, n_epochs: int = 10, batch_size: int | None = None,
               share_features_extractor: bool = True, log_std_init: float = DEFAULT_LOG_STD_INIT,
               device: str = "cpu", *, ent_coef: float = 0.0, clip_range: float = 0.2,
               gae_lambda: float = 0.95, vf_coef: float = 0.5,
               max_grad_norm: float = 0.5, fused_adam: bool = True, lean: bool = True,
               transformer_output_scale: float = 1.0) -> PPO:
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
        ent_coef, clip_range, gae_lambda, vf_coef, max_grad_norm: sb3's PPO coefficients
            (defaults: sb3's, which every run before they became settings used).
        fused_adam: torch's fused Adam where the device supports it (module docstring).
        lean: build :class:`~controllers.ppo.fast_ppo.FastPPO` (the same training, faster);
            False: sb3's ``PPO``.
        transformer_output_scale: factor on the Transformer extractor's output features
            (1: the paper's network; ``TrainConfig.transformer_output_scale``).
    """
    if policy not in EXTRACTORS:
        raise ValueError(f"policy = {policy!r}: allowed {POLICIES}")
    policy_kwargs: dict[str, Any] = {
        "features_extractor_class": EXTRACTORS[policy],
        "features_extractor_kwargs": (
            {"output_scale": transformer_output_scale}
            if policy == "transformer" and transformer_output_scale != 1.0 else {}),
        "net_arch": [],
        "share_features_extractor": share_features_extractor,
        "optimizer_class": torch.optim.Adam,
        "optimizer_kwargs": adam_kwargs(device, fused_adam),
    }
    if isinstance(env.action_space, gym.spaces.Box):
        policy_kwargs["log_std_init"] = log_std_init
    algorithm = FastPPO if lean else PPO
    return algorithm(
        "MlpPolicy", env, learning_rate=lr, n_steps=n_steps,
        batch_size=batch_size or n_steps * env.num_envs, n_epochs=n_epochs, gamma=gamma,
        gae_lambda=gae_lambda, clip_range=clip_range, ent_coef=ent_coef, vf_coef=vf_coef,
        max_grad_norm=max_grad_norm, policy_kwargs=policy_kwargs, seed=seed, device=device,
        verbose=0,
    )


def adam_kwargs(device: str, fused: bool = True) -> dict[str, Any]:
    """Adam's keywords: sb3's ``eps = 1e-5``, plus ``fused=True`` on CPU / CUDA when asked."""
    kwargs: dict[str, Any] = {"eps": 1e-5}
    if fused and get_device(device).type in ("cpu", "cuda"):
        kwargs["fused"] = True
    return kwargs


def model_from_config(config: TrainConfig, env: VecEnv) -> PPO:
    """:func:`make_model` with the settings of ``config``."""
    return make_model(config.policy, env, config.seed, config.lr, config.gamma, config.n_steps,
                      config.n_epochs, config.batch_size, config.share_features_extractor,
                      config.log_std_init, config.device, ent_coef=config.ent_coef,
                      clip_range=config.clip_range, gae_lambda=config.gae_lambda,
                      vf_coef=config.vf_coef, max_grad_norm=config.max_grad_norm,
                      transformer_output_scale=config.transformer_output_scale)
