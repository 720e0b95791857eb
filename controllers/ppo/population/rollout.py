"""The members' rollout buffers as stacked arrays ``(M, n_steps, n_envs, …)``, with GAE
computed for all members at once in the float32 arithmetic of sb3's ``RolloutBuffer``
(the same recursion, the same order), and the update's minibatches drawn per member."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch


class StackedRollout:
    """K members' rollouts of ``n_steps`` steps of ``n_envs`` envs each."""

    def __init__(self, n_members: int, n_steps: int, n_envs: int,
                 obs_shape: tuple[int, ...], action_dim: int, gamma: float,
                 gae_lambda: float) -> None:
        M, T, E = n_members, n_steps, n_envs
        self.n_members, self.n_steps, self.n_envs = M, T, E
        self.gamma, self.gae_lambda = gamma, gae_lambda
        self.obs = np.zeros((M, T, E, *obs_shape), dtype=np.float32)
        self.actions = np.zeros((M, T, E, action_dim), dtype=np.float32)
        self.rewards = np.zeros((M, T, E), dtype=np.float32)
        self.episode_starts = np.zeros((M, T, E), dtype=np.float32)
        self.values = np.zeros((M, T, E), dtype=np.float32)
        self.log_probs = np.zeros((M, T, E), dtype=np.float32)
        self.advantages = np.zeros((M, T, E), dtype=np.float32)
        self.returns = np.zeros((M, T, E), dtype=np.float32)
        self.pos = 0

    def add(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
            episode_starts: np.ndarray, values: np.ndarray, log_probs: np.ndarray) -> None:
        """One step of every member: arrays with a leading (M, n_envs)."""
        t = self.pos
        self.obs[:, t] = obs
        self.actions[:, t] = actions
        self.rewards[:, t] = rewards
        self.episode_starts[:, t] = episode_starts
        self.values[:, t] = values
        self.log_probs[:, t] = log_probs
        self.pos += 1

    def compute_returns_and_advantage(self, last_values: np.ndarray, dones: np.ndarray) -> None:
        """GAE(γ, λ) of every member (sb3's recursion): ``last_values``, ``dones`` (M, n_envs)."""
        last_gae = np.zeros((self.n_members, self.n_envs), dtype=np.float32)
        for step in reversed(range(self.n_steps)):
            if step == self.n_steps - 1:
                next_non_terminal = 1.0 - dones.astype(np.float32)
                next_values = last_values
            else:
                next_non_terminal = 1.0 - self.episode_starts[:, step + 1]
                next_values = self.values[:, step + 1]
            delta = (self.rewards[:, step] + self.gamma * next_values * next_non_terminal
                     - self.values[:, step])
            last_gae = delta + self.gamma * self.gae_lambda * next_non_terminal * last_gae
            self.advantages[:, step] = last_gae
        self.returns = self.advantages + self.values
        self.pos = 0

    def flat(self) -> dict[str, torch.Tensor]:
        """The rollout as tensors (M, n_steps·n_envs, …), env-major as sb3 flattens it."""
        def swap(a: np.ndarray) -> torch.Tensor:
            s = a.shape
            return torch.from_numpy(np.ascontiguousarray(a.swapaxes(1, 2)).reshape(
                s[0], s[1] * s[2], *s[3:]))

        return {"obs": swap(self.obs), "actions": swap(self.actions),
                "old_values": swap(self.values), "old_log_prob": swap(self.log_probs),
                "advantages": swap(self.advantages), "returns": swap(self.returns)}

    def minibatches(self, data: dict[str, torch.Tensor], batch_size: int,
                    generators: Sequence[np.random.RandomState]
                    ) -> Iterator[dict[str, torch.Tensor]]:
        """One epoch of minibatches: each member's own permutation (its generator, as sb3's
        ``np.random.permutation``), cut into ``batch_size`` pieces in order."""
        n = self.n_steps * self.n_envs
        perms = torch.from_numpy(np.stack([g.permutation(n) for g in generators]))
        rows = torch.arange(self.n_members).unsqueeze(1)
        for start in range(0, n, batch_size):
            idx = perms[:, start:start + batch_size]
            yield {k: v[rows, idx] for k, v in data.items()}
