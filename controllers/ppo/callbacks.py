"""The training callback: per-iteration reward log (``rewards.csv`` + sb3 logger), periodic
atomic checkpoints and a progress bar."""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from controllers.ppo.persistence import save_checkpoint
from envs.io import atomic_path

REWARDS_CSV = "rewards.csv"
REWARD_COLUMNS = (
    "iteration",  # iterations completed when the row's rollout ends (1-based)
    "timesteps",  # env steps so far (all envs)
    "episodes",  # episodes that ended in this iteration's rollout
    "ep_reward_mean",  # mean accumulated reward Σ R(ε_i) of those episodes (NaN if none)
    "ep_reward_mean_100",  # sb3's running mean over the last 100 episodes
    "step_reward_mean",  # mean per-section reward R(ε) over the rollout
    "wake_rate",  # share of the ended episodes terminated by a wake-up
    "late_rate_mean",  # mean late rate at the last section of the ended episodes
    "ep_length_mean",  # mean sections per ended episode
    "wall_s",  # seconds since this (re)start of training
)


class TrainingLog(BaseCallback):
    """Per-iteration reward log (CSV + sb3 logger), periodic atomic checkpoints, progress bar.

    ``start_iteration`` iterations are already done (a resumed run); a checkpoint is written
    every ``checkpoint_every`` iterations, keeping the latest ``keep_checkpoints``.
    """

    def __init__(self, out_dir: Path, start_iteration: int, iterations: int,
                 checkpoint_every: int, keep_checkpoints: int, progress: bool) -> None:
        super().__init__()
        self.out_dir = out_dir
        self.iteration = start_iteration
        self.iterations = iterations
        self.checkpoint_every = checkpoint_every
        self.keep_checkpoints = keep_checkpoints
        self.progress = progress
        self._episodes: list[dict[str, float]] = []
        self._t0 = time.perf_counter()
        self._bar = None
        self._file = None
        self._writer: Any = None
        self.last_row: dict[str, float] = {}

    def _on_training_start(self) -> None:
        path = self.out_dir / REWARDS_CSV
        new = not path.exists()
        self._file = path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=list(REWARD_COLUMNS))
        if new:
            self._writer.writeheader()
        if self.progress:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self.iterations, initial=self.iteration, unit="it",
                             desc="PPO", dynamic_ncols=True)

    def _on_rollout_start(self) -> None:
        # the previous iteration's update is done here: a checkpoint holds k full iterations
        if self.iteration > 0 and self.iteration % self.checkpoint_every == 0:
            self.save_checkpoint()

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", ()):
            ep = info.get("episode")
            if ep is not None:
                self._episodes.append({"r": float(ep["r"]), "l": float(ep["l"]),
                                       "woke": float(bool(info.get("woke", False))),
                                       "late": float(info.get("late_rate", np.nan))})
        return True

    def _on_rollout_end(self) -> None:
        self.iteration += 1
        eps, self._episodes = self._episodes, []
        buf = self.model.ep_info_buffer
        row = {
            "iteration": self.iteration,
            "timesteps": self.model.num_timesteps,
            "episodes": len(eps),
            "ep_reward_mean": float(np.mean([e["r"] for e in eps])) if eps else math.nan,
            "ep_reward_mean_100": float(np.mean([e["r"] for e in buf])) if buf else math.nan,
            "step_reward_mean": float(np.mean(self.model.rollout_buffer.rewards)),
            "wake_rate": float(np.mean([e["woke"] for e in eps])) if eps else math.nan,
            "late_rate_mean": float(np.mean([e["late"] for e in eps])) if eps else math.nan,
            "ep_length_mean": float(np.mean([e["l"] for e in eps])) if eps else math.nan,
            "wall_s": time.perf_counter() - self._t0,
        }
        self.last_row = row
        self._writer.writerow(row)
        self._file.flush()
        for key in ("ep_reward_mean", "step_reward_mean", "wake_rate", "late_rate_mean"):
            if not math.isnan(row[key]):
                self.logger.record(f"sleepcruise/{key}", row[key])
        if self._bar is not None:
            self._bar.update(1)
            if not math.isnan(row["ep_reward_mean_100"]):
                self._bar.set_postfix(reward=f"{row['ep_reward_mean_100']:.3f}")

    def _on_training_end(self) -> None:
        if self._file is not None:
            self._file.close()
        if self._bar is not None:
            self._bar.close()

    def save_checkpoint(self) -> Path:
        """Model + optimiser after ``self.iteration`` iterations, and the trip-draw states."""
        return save_checkpoint(self.model, self.out_dir, self.iteration, self.keep_checkpoints)


def truncate_rewards(path: Path, iteration: int) -> None:
    """Drop rows after ``iteration`` (they came after the checkpoint a resume starts from)."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= iteration]
    with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(REWARD_COLUMNS))
        w.writeheader()
        w.writerows(rows)
