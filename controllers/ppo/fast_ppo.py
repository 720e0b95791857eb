"""stable-baselines3's PPO with a lean rollout and update for the paper's tiny batches.

With 20-section rollouts, one observation per forward pass and one 20-sample minibatch per
epoch, sb3's per-call Python machinery (the ``torch.distributions.Normal`` object and its
argument checks, ``preprocess_obs``, the per-step ``obs_as_tensor`` and the ``locals()``
hand-over) costs as much as the small networks themselves. :class:`FastPPO` computes the same
quantities with the same torch operations in the same order — the same random draws, the same
rounding — without that machinery: the rollout's policy step (Gaussian action, its
log-probability, the value) and the update's ``evaluate_actions`` are written out for the
diagonal Gaussian policy. Training is bit-identical to sb3's ``PPO`` for the same seed
(tests/test_ppo_speed.py); anything else (a discrete action, gSDE, separate extractors,
squashed actions) falls back to sb3's own code.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.vec_env import VecEnv
from torch.nn import functional as F

#: log √(2π), the constant of the Gaussian log-density (as torch's ``Normal.log_prob``)
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
#: ½ + ½ log 2π, the constant of the Gaussian entropy (as torch's ``Normal.entropy``)
_ENTROPY_CONST = 0.5 + 0.5 * math.log(2 * math.pi)


def _sum_dims(t: th.Tensor) -> th.Tensor:
    """sb3's ``sum_independent_dims``: sum over the action dimension."""
    return t.sum(dim=1) if t.dim() > 1 else t.sum()


class FastPPO(PPO):
    """:class:`stable_baselines3.PPO` whose rollout and update skip sb3's per-call overhead for
    a diagonal Gaussian policy on a Box observation (module docstring); same results."""

    def _lean(self) -> bool:
        """The policy is one the lean path reproduces exactly."""
        p = self.policy
        return (isinstance(self.action_space, spaces.Box)
                and isinstance(self.observation_space, spaces.Box)
                and isinstance(p.action_dist, DiagGaussianDistribution)
                and p.share_features_extractor and not self.use_sde and not p.squash_output)

    # ---------------------------------------------------------------- the policy, written out
    def _gaussian(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """(mean action, σ, value) of float observations ``obs`` (sb3's ``forward`` pieces)."""
        p = self.policy
        latent_pi, latent_vf = p.mlp_extractor(p.features_extractor(obs.float()))
        mean = p.action_net(latent_pi)
        std = th.ones_like(mean) * p.log_std.exp()
        return mean, std, p.value_net(latent_vf)

    @staticmethod
    def _log_prob(actions: th.Tensor, mean: th.Tensor, std: th.Tensor) -> th.Tensor:
        """Log-density of ``actions``, summed over the action dimension (``Normal.log_prob``)."""
        var = std**2
        return _sum_dims(-((actions - mean) ** 2) / (2 * var) - std.log() - _LOG_SQRT_2PI)

    def _act(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """sb3's ``policy(obs)``: a sampled action, its value and log-probability."""
        mean, std, values = self._gaussian(obs)
        eps = th.empty(mean.shape, dtype=mean.dtype, device=mean.device).normal_()
        actions = mean + eps * std
        return actions, values, self._log_prob(actions, mean, std)

    def _values(self, obs: np.ndarray) -> th.Tensor:
        """sb3's ``predict_values`` of numpy observations."""
        p = self.policy
        features = p.features_extractor(th.as_tensor(obs, device=self.device).float())
        return p.value_net(p.mlp_extractor.forward_critic(features))

    def _evaluate(self, obs: th.Tensor, actions: th.Tensor
                  ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """sb3's ``policy.evaluate_actions``: (values, log-probability, entropy)."""
        mean, std, values = self._gaussian(obs)
        return values, self._log_prob(actions, mean, std), _sum_dims(_ENTROPY_CONST + th.log(std))

    # ------------------------------------------------------------------------- the rollout
    def collect_rollouts(self, env: VecEnv, callback: BaseCallback,
                         rollout_buffer: RolloutBuffer, n_rollout_steps: int) -> bool:
        """sb3's ``collect_rollouts`` (same steps, same draws) with the lean policy step."""
        if not self._lean():
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        rollout_buffer.reset()
        callback.on_rollout_start()
        low, high = self.action_space.low, self.action_space.high
        n_steps = 0
        new_obs: Any = None
        dones: Any = None
        while n_steps < n_rollout_steps:
            with th.inference_mode():
                actions_t, values, log_probs = self._act(th.as_tensor(self._last_obs,
                                                                      device=self.device))
            actions = actions_t.cpu().numpy()
            new_obs, rewards, dones, infos = env.step(np.clip(actions, low, high))
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            for idx, done in enumerate(dones):  # timeouts: bootstrap with the value (sb3 #633)
                info = infos[idx]
                if (done and info.get("terminal_observation") is not None
                        and info.get("TimeLimit.truncated", False)):
                    with th.inference_mode():
                        terminal_value = self._values(info["terminal_observation"][None])[0]
                    rewards[idx] += self.gamma * terminal_value
            rollout_buffer.add(self._last_obs, actions, rewards,  # type: ignore[arg-type]
                               self._last_episode_starts, values, log_probs)  # type: ignore[arg-type]
            self._last_obs = new_obs
            self._last_episode_starts = dones
        with th.inference_mode():
            values = self._values(new_obs)
        rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    # -------------------------------------------------------------------------- the update
    def train(self) -> None:
        """sb3's PPO update (same losses, same minibatch order, same optimiser steps) with the
        lean ``evaluate_actions``; logs the same ``train/*`` values."""
        if not self._lean() or self.clip_range_vf is not None or self.target_kl is not None:
            return super().train()
        policy = self.policy
        policy.set_training_mode(True)
        self._update_learning_rate(policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        entropy_losses, pg_losses, value_losses, clip_fractions = [], [], [], []
        approx_kl_divs: list[Any] = []
        params = list(policy.parameters())
        loss = None
        for _ in range(self.n_epochs):
            approx_kl_divs = []
            for data in self.rollout_buffer.get(self.batch_size):
                values, log_prob, entropy = self._evaluate(data.observations, data.actions)
                values = values.flatten()
                advantages = data.advantages
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                ratio = th.exp(log_prob - data.old_log_prob)
                policy_loss_1 = advantages * ratio
                policy_loss_2 = advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)
                policy_loss = -th.min(policy_loss_1, policy_loss_2).mean()
                pg_losses.append(policy_loss.item())
                clip_fractions.append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())
                value_loss = F.mse_loss(data.returns, values)
                value_losses.append(value_loss.item())
                entropy_loss = -th.mean(entropy)
                entropy_losses.append(entropy_loss.item())
                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
                with th.no_grad():
                    log_ratio = log_prob - data.old_log_prob
                    approx_kl_divs.append(
                        th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy())
                policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
                policy.optimizer.step()
            self._n_updates += 1
        self._log_update(entropy_losses, pg_losses, value_losses, approx_kl_divs,
                         clip_fractions, loss, clip_range)

    def _log_update(self, entropy_losses: list[float], pg_losses: list[float],
                    value_losses: list[float], approx_kl_divs: list[Any],
                    clip_fractions: list[float], loss: th.Tensor | None,
                    clip_range: float) -> None:
        """The ``train/*`` records sb3's ``PPO.train`` writes."""
        from stable_baselines3.common.utils import explained_variance

        buf = self.rollout_buffer
        rec = self.logger.record
        rec("train/entropy_loss", np.mean(entropy_losses))
        rec("train/policy_gradient_loss", np.mean(pg_losses))
        rec("train/value_loss", np.mean(value_losses))
        rec("train/approx_kl", np.mean(approx_kl_divs))
        rec("train/clip_fraction", np.mean(clip_fractions))
        if loss is not None:
            rec("train/loss", loss.item())
        rec("train/explained_variance",
            explained_variance(buf.values.flatten(), buf.returns.flatten()))
        rec("train/std", th.exp(self.policy.log_std).mean().item())
        rec("train/n_updates", self._n_updates, exclude="tensorboard")
        rec("train/clip_range", clip_range)
