"""Training the paper's PPO agents (paper §IV Algorithm 1, §V-A): the training driver.

Set-up (paper §V-A): PPO (stable-baselines3), 2000 iterations, 20 environment steps per
iteration (one route section per step), Adam with learning rate 1e-4, γ = 0.99, a continuous
aggressiveness level. One *iteration* is one PPO rollout of ``n_steps × n_envs`` steps followed
by one update: ``n_epochs`` passes (sb3's default 10) over the rollout in one minibatch
(the paper does not give the epochs; its "updates model parameters 20 times" is read as the
20 steps of the rollout). The paper trains one model per traffic setting on a pool of 100
trips (``data_regime="pool"``). ``low_level`` (e.g. ``"mpc-osqp"``) trains the agent over an
MPC in the longitudinal seat instead of the autopilot ("RL over MPC"): each level the agent
picks is the level the MPC plans at; the saved model records it and restores that seat
(:mod:`controllers.ppo.low_level`).

The pieces live in their own modules: the run's settings in :mod:`controllers.ppo.config`
(:class:`TrainConfig`), the training env in :mod:`controllers.ppo.training_env`, the network
in :mod:`controllers.ppo.model`, the reward log and checkpoints in
:mod:`controllers.ppo.callbacks`, files on disk in :mod:`controllers.ppo.persistence` (which
documents the run directory), the trained agent in :mod:`controllers.ppo.agent`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import torch
from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import set_random_seed

from controllers.ppo.callbacks import REWARD_COLUMNS, REWARDS_CSV, TrainingLog, truncate_rewards
from controllers.ppo.config import (
    DEFAULT_LOG_STD_INIT,
    POLICIES,
    PolicyKind,
    TrainConfig,
    make_train_config,
    resolve_env_config,
)
from controllers.ppo.model import make_model, model_from_config
from controllers.ppo.persistence import (
    CHECKPOINT_DIR,
    MODEL_DIR,
    MODEL_FORMAT,
    MODEL_JSON,
    MODEL_ZIP,
    TRAIN_JSON,
    agent_metadata,
    checkpoints,
    load_checkpoint,
    read_train_config,
    save_agent,
    write_train_config,
)
from controllers.ppo.training_env import make_vec_env

# names kept importable from here for existing callers
__all__ = [
    "CHECKPOINT_DIR", "DEFAULT_LOG_STD_INIT", "MODEL_DIR", "MODEL_FORMAT", "MODEL_JSON",
    "MODEL_ZIP", "POLICIES", "PolicyKind", "REWARDS_CSV", "REWARD_COLUMNS", "TRAIN_JSON",
    "TrainConfig", "checkpoints", "make_model", "make_train_config", "make_vec_env",
    "resolve_env_config", "save_agent", "train",
]


def _resume_point(out: Path, config: TrainConfig, stored: TrainConfig | None,
                  resume: bool) -> tuple[int, Path | None]:
    """(iterations already done, checkpoint to start from) for the run ``stored`` in ``out``.

    Raises FileExistsError if ``out`` holds a run and ``resume`` is False, ValueError if the
    stored run's config differs (beyond the execution fields) or went further.
    """
    if stored is None:
        return 0, None
    if not resume:
        raise FileExistsError(
            f"out_dir {str(out)!r} already holds a training run ({TRAIN_JSON}); pass "
            "resume=True (CLI: --resume) to continue it, or choose another out_dir"
        )
    have, want = stored.run_key(), config.run_key()
    diff = [f"{k}: stored {have.get(k)!r}, given {want.get(k)!r}"
            for k in want if have.get(k) != want.get(k)]
    if diff:
        raise ValueError(f"resume in {str(out)!r}: the config differs from the stored run's:\n  "
                         + "\n  ".join(diff))
    found = checkpoints(out)
    start, ckpt = found[-1] if found else (0, None)
    if start > config.iterations:
        raise ValueError(f"iterations = {config.iterations}: the run in {str(out)!r} already "
                         f"has a checkpoint after {start} iterations; ask for at least that many")
    return start, ckpt


def _finished(out: Path, iterations: int) -> bool:
    """The run in ``out`` already holds its final model after ``iterations`` iterations."""
    final = out / MODEL_DIR / MODEL_JSON
    return final.exists() and json.loads(final.read_text()).get("iterations") == iterations


def train(config: TrainConfig | dict | str, out_dir: str | Path, *, resume: bool = False,
          progress: bool = True, **overrides: Any) -> Path:
    """Train one PPO agent (paper §IV Algorithm 1, §V-A) and return its final model directory.

    Args:
        config: the run's :class:`TrainConfig`, or what :func:`make_train_config` builds one
            from (a dict, or a policy name: ``train("lstm", out, iterations=30)``).
        out_dir: run directory (created); see :mod:`controllers.ppo.persistence` for its
            contents. ``train.json`` holds the config.
        resume: continue from the latest checkpoint in ``out_dir``. The config must equal the
            stored one except for the execution fields
            (:data:`controllers.ppo.config.EXECUTION_FIELDS`; ``iterations`` may grow). A
            resumed run continues the trip draw exactly; the episode that was in flight at the
            checkpoint is restarted. A run already finished with ``iterations`` is reused.
        progress: show a progress bar.
        **overrides: :class:`TrainConfig` fields that replace those of ``config``.

    Returns:
        ``out_dir/model``, holding ``model.zip`` (sb3) and ``model.json`` (metadata).

    Raises:
        envs.config.ConfigError (a ValueError): a bad setting, named with its value and what is
            allowed (env-config fields too).
        ValueError: ``resume=True`` with a config that differs from the stored run's.
        FileExistsError: ``out_dir`` already holds a run and ``resume`` is False.
    """
    cfg = make_train_config(config, **overrides)
    out = Path(out_dir)
    stored = read_train_config(out)
    start_iteration, ckpt = _resume_point(out, cfg, stored, resume)
    if stored is not None and _finished(out, cfg.iterations):
        return out / MODEL_DIR
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    pool = cfg.pool_seeds()
    out.mkdir(parents=True, exist_ok=True)
    write_train_config(out, cfg)
    truncate_rewards(out / REWARDS_CSV, start_iteration)

    env = make_vec_env(cfg.env_config, cfg.n_envs, cfg.data_regime, pool, cfg.seed, cfg.vec_env,
                       settings=cfg.settings, low_level=cfg.low_level)
    try:
        if ckpt is not None:
            model = load_checkpoint(ckpt, env, cfg)
            set_random_seed(cfg.seed + start_iteration)
            model.action_space.seed(cfg.seed + start_iteration)
        else:
            model = model_from_config(cfg, env)
        model.set_logger(configure(str(out / "logs" / f"run_{start_iteration:06d}"),
                                   ["csv", "tensorboard"]))
        log = TrainingLog(out, start_iteration, cfg.iterations, cfg.checkpoint_every,
                          cfg.keep_checkpoints, progress)
        t0 = time.perf_counter()
        remaining = (cfg.iterations - start_iteration) * cfg.rollout_steps
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=log, log_interval=1,
                        reset_num_timesteps=ckpt is None, progress_bar=False)
            log.iteration = cfg.iterations
            log.save_checkpoint()
        wall_s = time.perf_counter() - t0
        mdir = save_agent(model, out / MODEL_DIR, cfg.env_config, cfg.policy, agent_metadata(
            cfg, wall_s, start_iteration if ckpt is not None else None))
    finally:
        env.close()
    return mdir
