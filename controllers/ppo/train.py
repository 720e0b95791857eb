"""Training, saving and loading the paper's PPO agents (paper §IV Algorithm 1, §V-A).

Set-up (paper §V-A): PPO (stable-baselines3), 2000 iterations, 20 environment steps per
iteration (one route section per step), Adam with learning rate 1e-4, γ = 0.99, a continuous
aggressiveness level. One *iteration* is one PPO rollout of ``n_steps × n_envs`` steps followed
by one update: ``n_epochs`` passes (sb3's default 10) over the rollout in one minibatch
(the paper does not give the epochs; its "updates model parameters 20 times" is read as the
20 steps of the rollout). The paper trains one model per traffic setting on a pool of 100
trips (``data_regime="pool"``).

Networks: the feature extractor (:mod:`controllers.ppo.extractors`) is **shared** by actor and
critic (sb3 ``share_features_extractor=True``), with linear heads on its output (the paper's
output layer R_t = W_o h_K + b_o, ``net_arch=[]``). Why shared: the extractor dominates the
cost, and sharing halves its forward and backward passes (the ≤ 3 min budget); with 20-step
rollouts the critic's dense regression signal also trains the shared features sooner than the
policy gradient alone would. Separate extractors stay available (``share_features_extractor``).

On disk (``out_dir``)::

    train.json            the run's arguments (checked on resume)
    rewards.csv           one row per iteration: accumulated episode reward and more
    logs/run_<iter>/      sb3 logger output (progress.csv, TensorBoard events) per (re)start
    checkpoints/iter_<k>.zip + .json   model + optimiser after k iterations (atomic)
    model/model.zip + model.json       the final model and its metadata
"""

from __future__ import annotations

import csv
import json
import math
import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from controllers.base import Controller
from controllers.ppo.data import DATA_REGIMES, LevelAction, TripSeedWrapper, level_from_action
from controllers.ppo.data import trip_pool as make_trip_pool
from controllers.ppo.extractors import EXTRACTORS, FEATURE_SCALES
from envs.config import EnvConfig, make_env_config
from envs.env import SleepCruiseEnv, package_versions
from envs.io import atomic_path, atomic_write_text
from envs.profiles import LEVEL_MAX, LEVEL_MIN
from envs.record import STATE_FIELDS

PolicyKind = Literal["lstm", "transformer", "mlp"]
POLICIES: tuple[str, ...] = tuple(EXTRACTORS)
MODEL_FORMAT = "sleepcruise-ppo/1"
MODEL_DIR = "model"
#: initial log σ of the Gaussian policy (normalised action units; σ ≈ 0.22 ≈ 1.1 levels). In
#: this world the infant wakes reliably from level 6 up; with a wider start (−0.5: σ ≈ 3
#: levels) most early episodes end in a wake-up and the policy retreats to level ≈ 0–1
#: (measured: accumulated reward 1.17 after 2000 iterations vs 1.84 after 1000 with −1.5).
DEFAULT_LOG_STD_INIT = -1.5
MODEL_ZIP = "model.zip"
MODEL_JSON = "model.json"
REWARDS_CSV = "rewards.csv"
TRAIN_JSON = "train.json"
CHECKPOINT_DIR = "checkpoints"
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
#: arguments that must match when a run is resumed
_RESUME_KEYS = ("policy", "n_steps", "n_envs", "seed", "lr", "gamma", "data_regime",
                "pool_size", "pool_seed", "env_config", "n_epochs", "batch_size",
                "share_features_extractor", "log_std_init", "setting")
_CKPT_RE = re.compile(r"^iter_(\d{6,})\.zip$")


# ----------------------------------------------------------------------------------------
# helpers
def _atomic_save_model(model: PPO, path: Path) -> None:
    with atomic_path(path) as tmp:
        model.save(tmp)


def ml_versions() -> dict[str, str]:
    """Versions of the packages that shape results, plus the learning stack."""
    from importlib.metadata import PackageNotFoundError, version

    out = package_versions()
    for name in ("torch", "stable_baselines3", "tensorboard"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def resolve_env_config(env_config: EnvConfig | dict | None = None,
                       setting: int | None = None) -> EnvConfig:
    """The training env's config: ``env_config`` with ``traffic.setting_index = setting``.

    ``setting=None`` keeps the config's own setting (the default config has none).
    """
    cfg = make_env_config(env_config)
    if setting is not None:
        cfg = make_env_config(cfg, traffic__setting_index=int(setting))
    return cfg


def observation_shape(env_config: EnvConfig) -> tuple[int, int]:
    """(K, 14): the observation shape an env with this config produces."""
    return (int(env_config.history_length), len(STATE_FIELDS))


def make_env_fn(env_config: EnvConfig, data_regime: str = "fresh",
                pool: np.ndarray | None = None, seed: int = 0) -> Callable[[], gym.Env]:
    """A picklable thunk building one training env: env → trip draw → level action → Monitor."""

    def _make() -> gym.Env:
        env: gym.Env = SleepCruiseEnv(config=env_config)
        env = TripSeedWrapper(env, data_regime, pool=pool, seed=seed)  # type: ignore[arg-type]
        if env_config.action_type == "continuous":
            env = LevelAction(env)
        return Monitor(env, info_keywords=("woke", "late_rate"))

    return _make


def make_vec_env(env_config: EnvConfig, n_envs: int = 1, data_regime: str = "fresh",
                 pool: np.ndarray | None = None, seed: int = 0,
                 vec_env: Literal["dummy", "subproc"] = "dummy") -> VecEnv:
    """``n_envs`` training envs in a DummyVecEnv (one process) or SubprocVecEnv."""
    fns = [make_env_fn(env_config, data_regime, pool, seed) for _ in range(n_envs)]
    if vec_env == "subproc":
        return SubprocVecEnv(fns)
    if vec_env != "dummy":
        raise ValueError(f"vec_env = {vec_env!r}: allowed 'dummy', 'subproc'")
    return DummyVecEnv(fns)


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


def _validate_args(policy: str, iterations: int, n_steps: int, setting: int | None,
                   lr: float, gamma: float, data_regime: str, pool_size: int, n_envs: int,
                   checkpoint_every: int, n_epochs: int, seed: int) -> None:
    def bad(name: str, value: Any, allowed: str) -> ValueError:
        return ValueError(f"{name} = {value!r}: {allowed}")

    if policy not in EXTRACTORS:
        raise bad("policy", policy, f"allowed {POLICIES}")
    for name, value in (("iterations", iterations), ("n_steps", n_steps), ("n_envs", n_envs),
                        ("pool_size", pool_size), ("checkpoint_every", checkpoint_every),
                        ("n_epochs", n_epochs)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise bad(name, value, "must be an int >= 1")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise bad("seed", seed, "must be an int >= 0")
    if setting is not None and (not isinstance(setting, (int, np.integer)) or setting < 0):
        raise bad("setting", setting, "must be None or an int >= 0 (a traffic setting index)")
    if not (isinstance(lr, (int, float)) and math.isfinite(lr) and 0.0 < lr < 1.0):
        raise bad("lr", lr, "must be in (0, 1)")
    if not (isinstance(gamma, (int, float)) and 0.0 < gamma <= 1.0):
        raise bad("gamma", gamma, "must be in (0, 1]")
    if data_regime not in DATA_REGIMES:
        raise bad("data_regime", data_regime, f"allowed {DATA_REGIMES}")


# ----------------------------------------------------------------------------------------
# checkpoints
def checkpoints(out_dir: str | Path) -> list[tuple[int, Path]]:
    """Complete checkpoints in ``out_dir`` as (iterations done, zip path), oldest first."""
    d = Path(out_dir) / CHECKPOINT_DIR
    found = []
    if d.is_dir():
        for p in d.iterdir():
            m = _CKPT_RE.match(p.name)
            if m and p.with_suffix(".json").is_file():
                found.append((int(m.group(1)), p))
    return sorted(found)


class _TrainingLog(BaseCallback):
    """Per-iteration reward log (CSV + sb3 logger), periodic atomic checkpoints, progress bar."""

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
        d = self.out_dir / CHECKPOINT_DIR
        d.mkdir(exist_ok=True)
        zip_path = d / f"iter_{self.iteration:06d}.zip"
        side = {"iteration": self.iteration, "num_timesteps": int(self.model.num_timesteps),
                "rng_states": self.model.get_env().env_method("rng_state")}
        atomic_write_text(zip_path.with_suffix(".json"), json.dumps(side))
        _atomic_save_model(self.model, zip_path)
        for _, old in checkpoints(self.out_dir)[:-self.keep_checkpoints]:
            old.unlink(missing_ok=True)
            old.with_suffix(".json").unlink(missing_ok=True)
        return zip_path


def _truncate_rewards(path: Path, iteration: int) -> None:
    """Drop rows after ``iteration`` (they came after the checkpoint a resume starts from)."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= iteration]
    with atomic_path(path) as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(REWARD_COLUMNS))
        w.writeheader()
        w.writerows(rows)


# ----------------------------------------------------------------------------------------
def train(
    policy: PolicyKind,
    out_dir: str | Path,
    iterations: int = 2000,
    n_steps: int = 20,
    setting: int | None = None,
    seed: int = 0,
    lr: float = 1e-4,
    gamma: float = 0.99,
    data_regime: Literal["fresh", "pool"] = "fresh",
    pool_size: int = 100,
    env_config: EnvConfig | dict | None = None,
    n_envs: int = 1,
    checkpoint_every: int = 100,
    resume: bool = False,
    progress: bool = True,
    *,
    pool_seed: int = 0,
    n_epochs: int = 10,
    batch_size: int | None = None,
    share_features_extractor: bool = True,
    log_std_init: float = DEFAULT_LOG_STD_INIT,
    vec_env: Literal["dummy", "subproc"] = "dummy",
    keep_checkpoints: int = 3,
    num_threads: int | None = 1,
    device: str = "cpu",
) -> Path:
    """Train one PPO agent (paper §IV Algorithm 1, §V-A) and return its final model directory.

    Args:
        policy: feature extractor: "lstm", "transformer" (the paper's) or "mlp" (ablation).
        out_dir: run directory (created); see the module docstring for its contents.
        iterations: PPO iterations (paper: 2000); each = rollout of ``n_steps`` × ``n_envs``
            sections + one update.
        n_steps: sections per env per iteration (paper: 20).
        setting: traffic setting index (one model per setting, as the paper); None keeps
            ``env_config``'s own setting (default: none).
        seed: seeds weights, action noise and the trip draw.
        lr: Adam learning rate (paper: 1e-4).
        gamma: discount γ (paper: 0.99).
        data_regime: "pool" = the paper's fixed pool of ``pool_size`` trips, one drawn per
            episode; "fresh" = a new trip each episode.
        pool_size: trips in the pool (paper: 100).
        env_config: the env's configuration (EnvConfig, dict or None for the defaults).
        n_envs: parallel envs (``vec_env``: "dummy" = one process, "subproc" = worker
            processes; a script using "subproc" needs the ``if __name__ == "__main__":``
            guard). On a loaded 2-core machine "subproc" was slower (see bench.py).
        checkpoint_every: save a checkpoint every this many iterations (kept: the last
            ``keep_checkpoints``).
        resume: continue from the latest checkpoint in ``out_dir`` (its arguments must match;
            ``iterations`` may grow). A resumed run continues the trip draw exactly; the
            episode that was in flight at the checkpoint is restarted.
        progress: show a progress bar.
        pool_seed: which pool (:func:`controllers.ppo.data.trip_pool`); independent of ``seed``.
        n_epochs, batch_size, share_features_extractor, log_std_init, device: see
            :func:`make_model`.
        num_threads: ``torch.set_num_threads`` for this process (None leaves it).

    Returns:
        ``out_dir/model``, holding ``model.zip`` (sb3) and ``model.json`` (metadata).

    Raises:
        ValueError: a bad argument (named, with its value and what is allowed), or
            ``resume=True`` with arguments that differ from the stored run's.
        envs.config.ConfigError: a bad ``env_config``.
        FileExistsError: ``out_dir`` already holds a run and ``resume`` is False.
    """
    _validate_args(policy, iterations, n_steps, setting, lr, gamma, data_regime, pool_size,
                   n_envs, checkpoint_every, n_epochs, seed)
    if batch_size is not None and not (1 <= batch_size <= n_steps * n_envs):
        raise ValueError(f"batch_size = {batch_size!r}: must be None or 1..n_steps*n_envs "
                         f"= {n_steps * n_envs}")
    if keep_checkpoints < 1:
        raise ValueError(f"keep_checkpoints = {keep_checkpoints!r}: must be >= 1")
    if vec_env not in ("dummy", "subproc"):
        raise ValueError(f"vec_env = {vec_env!r}: allowed 'dummy', 'subproc'")
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    cfg = resolve_env_config(env_config, setting)
    out = Path(out_dir)
    pool = make_trip_pool(pool_size, pool_seed) if data_regime == "pool" else None
    run_args = {
        "policy": policy, "iterations": iterations, "n_steps": n_steps, "setting": setting,
        "seed": seed, "lr": lr, "gamma": gamma, "data_regime": data_regime,
        "pool_size": pool_size if data_regime == "pool" else None,
        "pool_seed": pool_seed if data_regime == "pool" else None, "n_envs": n_envs,
        "n_epochs": n_epochs, "batch_size": batch_size or n_steps * n_envs,
        "share_features_extractor": share_features_extractor, "log_std_init": log_std_init,
        "env_config": cfg.model_dump(mode="json"),
    }
    train_json = out / TRAIN_JSON
    start_iteration, ckpt = 0, None
    if train_json.exists():
        if not resume:
            raise FileExistsError(
                f"out_dir {str(out)!r} already holds a training run ({TRAIN_JSON}); pass "
                "resume=True to continue it, or choose another out_dir"
            )
        stored = json.loads(train_json.read_text())
        diff = [f"{k}: stored {stored.get(k)!r}, given {run_args[k]!r}"
                for k in _RESUME_KEYS if stored.get(k) != run_args[k]]
        if diff:
            raise ValueError(f"resume in {str(out)!r}: arguments differ from the stored run:\n  "
                             + "\n  ".join(diff))
        found = checkpoints(out)
        if found:
            start_iteration, ckpt = found[-1]
        if start_iteration > iterations:
            raise ValueError(f"iterations = {iterations}: the run in {str(out)!r} already has "
                             f"a checkpoint after {start_iteration} iterations; ask for at "
                             "least that many")
        final = out / MODEL_DIR / MODEL_JSON
        if final.exists() and json.loads(final.read_text()).get("iterations") == iterations:
            return final.parent
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(train_json, json.dumps(run_args, indent=2))
    _truncate_rewards(out / REWARDS_CSV, start_iteration)

    env = make_vec_env(cfg, n_envs, data_regime, pool, seed, vec_env)
    try:
        if ckpt is not None:
            model = PPO.load(ckpt, env=env, device=device)
            side = json.loads(ckpt.with_suffix(".json").read_text())
            for i, state in enumerate(side["rng_states"]):
                env.env_method("set_rng_state", state, indices=[i])
            set_random_seed(seed + start_iteration)
            model.action_space.seed(seed + start_iteration)
        else:
            model = make_model(policy, env, seed, lr, gamma, n_steps, n_epochs, batch_size,
                               share_features_extractor, log_std_init, device)
        model.set_logger(configure(str(out / "logs" / f"run_{start_iteration:06d}"),
                                   ["csv", "tensorboard"]))
        log = _TrainingLog(out, start_iteration, iterations, checkpoint_every,
                           keep_checkpoints, progress)
        t0 = time.perf_counter()
        remaining = (iterations - start_iteration) * n_steps * n_envs
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=log, log_interval=1,
                        reset_num_timesteps=ckpt is None, progress_bar=False)
            log.iteration = iterations
            log.save_checkpoint()
        wall_s = time.perf_counter() - t0
        mdir = save_agent(model, out / MODEL_DIR, cfg, policy, {
            "setting": setting,
            "seed": seed,
            "iterations": iterations,
            "train_args": run_args,
            "trip_pool": None if pool is None else [int(s) for s in pool],
            "wall_s_last_segment": wall_s,
            "resumed_from_iteration": start_iteration if ckpt is not None else None,
        })
    finally:
        env.close()
    return mdir


def save_agent(model: PPO, model_dir: str | Path, env_config: EnvConfig | dict | None,
               policy: str, extra: dict[str, Any] | None = None) -> Path:
    """Write ``model_dir/model.zip`` (sb3) and ``model_dir/model.json`` (metadata); atomic.

    The metadata records the policy kind, observation shape, state fields, feature scales,
    action type and mapping, the whole env config, package versions and ``extra`` (seed,
    iterations, …). ``model.json`` is removed first and written last, so a directory with a
    ``model.json`` always holds a complete model. Returns ``model_dir``.
    """
    cfg = make_env_config(env_config)
    if policy not in EXTRACTORS:
        raise ValueError(f"policy = {policy!r}: allowed {POLICIES}")
    meta: dict[str, Any] = {
        "format": MODEL_FORMAT,
        "policy": policy,
        "observation_shape": list(observation_shape(cfg)),
        "state_fields": list(STATE_FIELDS),
        "feature_scales": [FEATURE_SCALES[f] for f in STATE_FIELDS],
        "action_type": cfg.action_type,
        "action_mapping": ("level = 5 + 5*clip(a, -1, 1)" if cfg.action_type == "continuous"
                           else "level = a (Discrete(11))"),
        "env_config": cfg.model_dump(mode="json"),
        "num_timesteps": int(model.num_timesteps),
        "versions": ml_versions(),
        **(extra or {}),
    }
    mdir = Path(model_dir)
    mdir.mkdir(parents=True, exist_ok=True)
    (mdir / MODEL_JSON).unlink(missing_ok=True)
    _atomic_save_model(model, mdir / MODEL_ZIP)
    atomic_write_text(mdir / MODEL_JSON, json.dumps(meta, indent=2))
    return mdir


# ----------------------------------------------------------------------------------------
class PPOController(Controller):
    """A trained PPO agent as a :class:`controllers.base.Controller`.

    ``act`` returns the policy's deterministic level (the Gaussian's mean mapped by
    ``5 + 5·clip(a, −1, 1)``, or the most likely discrete level), clipped to [0, 10].
    """

    def __init__(self, model: PPO, metadata: dict[str, Any]) -> None:
        self.model = model
        self.metadata = metadata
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

    def __repr__(self) -> str:
        return (f"PPOController(policy={self.policy_kind!r}, "
                f"observation_shape={self.observation_shape})")


def _find_model(path: Path) -> tuple[Path, Path]:
    """(model.zip, model.json) from a model dir, a run dir or the zip itself."""
    candidates = [path / MODEL_DIR, path] if path.is_dir() else [path.parent]
    for d in candidates:
        if (d / MODEL_JSON).is_file() and (d / MODEL_ZIP).is_file():
            return d / MODEL_ZIP, d / MODEL_JSON
    raise FileNotFoundError(
        f"no PPO model at {str(path)!r}: expected a directory holding {MODEL_ZIP} and "
        f"{MODEL_JSON} (as written by controllers.ppo.train.train), its run directory, "
        "or the zip itself"
    )


def _config_diff(expected: dict[str, Any], found: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(expected) | set(found)):
        name = f"{prefix}{key}"
        e, f = expected.get(key), found.get(key)
        if isinstance(e, dict) and isinstance(f, dict):
            out += _config_diff(e, f, f"{name}.")
        elif e != f:
            out.append(f"{name}: expected {e!r}, found {f!r}")
    return out


def load_agent(path: str | Path, env_config: EnvConfig | dict | None = None, *,
               policy: str | None = None, strict: bool = False,
               num_threads: int | None = 1, device: str = "cpu") -> PPOController:
    """Load a trained agent for an env with ``env_config``.

    Args:
        path: the model directory returned by :func:`train`, its run directory, or the zip.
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

    Raises:
        FileNotFoundError: no model at ``path``.
        ValueError: the model does not fit: names each mismatch, expected (the caller's env)
            vs found (the model).
    """
    zip_path, json_path = _find_model(Path(path))
    meta = json.loads(json_path.read_text())
    if meta.get("format") != MODEL_FORMAT:
        raise ValueError(f"model {str(json_path)!r}: format expected {MODEL_FORMAT!r}, "
                         f"found {meta.get('format')!r}")
    problems = []
    if list(meta.get("state_fields", [])) != list(STATE_FIELDS):
        problems.append(f"state fields: expected {list(STATE_FIELDS)}, "
                        f"found {meta.get('state_fields')}")
    if policy is not None and meta.get("policy") != policy:
        problems.append(f"policy: expected {policy!r}, found {meta.get('policy')!r}")
    if env_config is not None:
        cfg = make_env_config(env_config)
        exp_shape = list(observation_shape(cfg))
        if list(meta["observation_shape"]) != exp_shape:
            problems.append(f"observation shape: expected {tuple(exp_shape)} (history_length = "
                            f"{cfg.history_length}), found {tuple(meta['observation_shape'])}")
        if meta.get("action_type") != cfg.action_type:
            problems.append(f"action_type: expected {cfg.action_type!r}, "
                            f"found {meta.get('action_type')!r}")
        if strict:
            want = cfg.model_dump(mode="json")
            have = dict(meta.get("env_config", {}))
            want.pop("record_ticks", None)
            have.pop("record_ticks", None)
            problems += [f"env config {d}" for d in _config_diff(want, have)]
    if problems:
        raise ValueError(f"model {str(zip_path.parent)!r} does not fit the env:\n  "
                         + "\n  ".join(problems))
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    model = PPO.load(zip_path, device=device)
    if tuple(model.observation_space.shape) != tuple(meta["observation_shape"]):
        raise ValueError(f"model {str(zip_path)!r}: observation space {model.observation_space} "
                         f"disagrees with {MODEL_JSON}'s {meta['observation_shape']}")
    return PPOController(model, meta)


def controller_from_model(model: PPO, env_config: EnvConfig | dict | None = None,
                          policy: str = "") -> PPOController:
    """Wrap an in-memory sb3 model (e.g. an untrained one from :func:`make_model`)."""
    cfg = make_env_config(env_config)
    return PPOController(model, {"policy": policy, "observation_shape": observation_shape(cfg),
                                 "action_type": cfg.action_type})


def evaluate_rewards(controller: Controller, env_config: EnvConfig | dict | None,
                     trip_seeds: Sequence[int]) -> np.ndarray:
    """Accumulated reward Σ_i R(ε_i) of ``controller`` on each trip (one per seed)."""
    env = SleepCruiseEnv(config=make_env_config(env_config))
    out = np.empty(len(trip_seeds))
    for j, s in enumerate(trip_seeds):
        obs, info = env.reset(options={"trip_seed": int(s)})
        controller.reset(int(s))
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, info = env.step(
                np.array([controller.act(obs, info)], dtype=np.float32))
            total += r
            done = term or trunc
        out[j] = total
    return out
