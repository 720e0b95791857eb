"""The population trainer: K PPO members of one network shape trained in one process.

Each member is the algorithm of a single :class:`~controllers.ppo.fast_ppo.FastPPO` run
(paper §IV Algorithm 1, §V-A): its own training env (trip pool, setting, seed), rollout,
random generators (action noise and dropout: a ``torch.Generator``; minibatch order: a numpy
``RandomState``, both started where a single run's global generators are after its model is
built), PPO loss, GAE, per-member advantage normalisation, gradient clipping and Adam state.
What is shared is the arithmetic: every forward, backward and optimiser step is done once for
all K members (:mod:`controllers.ppo.population.networks`, :mod:`.optim`), so the per-call
overhead that dominates the paper's 20-sample updates is paid once per population instead of
once per member.

The envs are stepped one member after another (each a ``DummyVecEnv``, as a single run's);
the kernel call is most of an env step, and the population adds no Python beyond that loop.

Folders: the population's folder holds ``population.json`` (members and their run keys) and
``checkpoints/iter_<k>/``; each member's folder ``<out>/<name>/`` is a run folder as
:func:`controllers.ppo.train.train` writes it (``train.json``, ``rewards.csv``,
``logs/run_<k>/`` with TensorBoard scalars, ``model/``), loadable as ``ppo-<policy>:<folder>``.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.utils import explained_variance
from stable_baselines3.common.vec_env import VecEnv

from controllers.ppo.callbacks import REWARD_COLUMNS, REWARDS_CSV, truncate_rewards
from controllers.ppo.config import TrainConfig
from controllers.ppo.fast_ppo import _ENTROPY_CONST, _LOG_SQRT_2PI
from controllers.ppo.model import model_from_config
from controllers.ppo.persistence import (
    MODEL_DIR,
    MODEL_JSON,
    agent_metadata,
    read_train_config,
    save_agent,
    write_train_config,
)
from controllers.ppo.population import checkpoint as ckpt
from controllers.ppo.population.members import (
    MemberSpec,
    check_members,
    check_names,
    population_record,
)
from controllers.ppo.population.networks import StackedNetwork, StackedParameters
from controllers.ppo.population.optim import PopulationAdam, clip_grad_norm_
from controllers.ppo.population.rollout import StackedRollout
from controllers.ppo.training_env import make_vec_env
from envs.io import atomic_write_text

POPULATION_JSON = "population.json"


@dataclass
class _Member:
    """One member's own state (everything but its parameters, which are stacked)."""

    spec: MemberSpec
    out: Path
    model: Any  # its FastPPO, built as a single run builds it: initial weights, saving
    env: VecEnv
    torch_gen: torch.Generator
    np_gen: np.random.RandomState
    last_obs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    last_episode_starts: np.ndarray = field(default_factory=lambda: np.zeros(0))
    num_timesteps: int = 0
    n_updates: int = 0
    ep_info: deque = field(default_factory=lambda: deque(maxlen=100))
    episodes: list[dict[str, float]] = field(default_factory=list)
    trips: list[dict[str, Any]] = field(default_factory=list)  # per env: the episode so far
    logger: Logger | None = None
    rewards_file: Any = None
    rewards_writer: Any = None

    @property
    def config(self) -> TrainConfig:
        return self.spec.config


def _trip_of(info: dict[str, Any]) -> dict[str, Any]:
    """The replay record of an episode that just began (its trip and setting)."""
    return {"trip_seed": int(info["trip_seed"]),
            "setting": None if info.get("setting") is None else int(info["setting"]),
            "actions": []}


class PopulationTrainer:
    """Train ``members`` (one network shape) in one process into ``out`` (module docstring).

    Build it, then :meth:`train`. ``env_step_times``: a list to which every member env step's
    wall seconds are appended (the benchmark's env floor), or None.
    """

    def __init__(self, members: Sequence[MemberSpec], out: str | Path, *,
                 progress: bool = True, env_step_times: list[float] | None = None) -> None:
        check_members(members)
        self.specs = list(members)
        self.out = Path(out)
        self.progress = progress
        self.env_step_times = env_step_times
        self.shared = self.specs[0].config
        self.iteration = 0
        self._bar: Any = None
        self._t0 = time.perf_counter()
        self.members: list[_Member] = []

    # ----------------------------------------------------------------- set-up
    def _build_member(self, spec: MemberSpec) -> _Member:
        cfg = spec.config
        env = make_vec_env(cfg.env_config, cfg.n_envs, cfg.data_regime, cfg.pool_seeds(),
                           cfg.seed, cfg.vec_env, settings=cfg.settings,
                           low_level=cfg.low_level)
        model = model_from_config(cfg, env)  # seeds everything as a single run does
        torch_gen = torch.Generator()
        torch_gen.set_state(torch.get_rng_state())
        np_gen = np.random.RandomState()
        np_gen.set_state(np.random.get_state())
        return _Member(spec, self.out / spec.name, model, env, torch_gen, np_gen)

    def _setup(self) -> None:
        if self.shared.num_threads is not None:
            torch.set_num_threads(self.shared.num_threads)
        self.members = [self._build_member(s) for s in self.specs]
        policies = [m.model.policy for m in self.members]
        self.params = StackedParameters(policies)
        self.net = StackedNetwork(policies[0], [m.config.transformer_output_scale
                                                for m in self.members])
        self.optim = PopulationAdam(self.params.leaves, [m.config.lr for m in self.members])
        f32 = torch.float32
        self.clip_range = torch.tensor([m.config.clip_range for m in self.members], dtype=f32)
        self.ent_coef = torch.tensor([m.config.ent_coef for m in self.members], dtype=f32)
        self.vf_coef = torch.tensor([m.config.vf_coef for m in self.members], dtype=f32)
        self.max_grad_norm = torch.tensor([m.config.max_grad_norm for m in self.members],
                                          dtype=f32)
        space = self.members[0].env.action_space
        self.action_low, self.action_high = space.low, space.high
        obs_shape = self.members[0].env.observation_space.shape
        self.buffer = StackedRollout(len(self.members), self.shared.n_steps,
                                     self.shared.n_envs, obs_shape, int(space.shape[0]),
                                     self.shared.gamma, self.shared.gae_lambda)

    def _start_envs(self) -> None:
        """The first reset of every member's envs (as sb3's ``learn`` does)."""
        for m in self.members:
            m.last_obs = m.env.reset()
            m.last_episode_starts = np.ones((m.env.num_envs,), dtype=bool)
            m.trips = [_trip_of(info) for info in m.env.reset_infos]

    # ----------------------------------------------------------------- the rollout
    def _act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sampled actions (M, E, A), values (M, E), log-probabilities (M, E) in eval mode."""
        mean, std, values = self.net(self.params.views, obs, train=False)
        eps = torch.stack([torch.empty(mean.shape[1:]).normal_(generator=m.torch_gen)
                           for m in self.members])
        actions = mean + eps * std
        return actions, values, _log_prob(actions, mean, std)

    def _values(self, obs: np.ndarray) -> np.ndarray:
        """Values (M, E) of observations (M, E, K, F), eval mode."""
        with torch.inference_mode():
            return self.net(self.params.views, torch.from_numpy(obs), train=False)[2].numpy()

    def _step_env(self, m: _Member, actions: np.ndarray) -> tuple[Any, ...]:
        clipped = np.clip(actions, self.action_low, self.action_high)
        t0 = time.perf_counter()
        out = m.env.step(clipped)
        if self.env_step_times is not None:
            self.env_step_times.append(time.perf_counter() - t0)
        for i, done in enumerate(out[2]):
            if done:
                m.trips[i] = _trip_of(m.env.reset_infos[i])
            else:
                m.trips[i]["actions"].append([float(a) for a in clipped[i]])
        return out

    def _rollout(self) -> None:
        M, E = len(self.members), self.shared.n_envs
        dones = np.zeros((M, E), dtype=bool)
        for _ in range(self.shared.n_steps):
            obs = np.stack([m.last_obs for m in self.members])
            starts = np.stack([m.last_episode_starts for m in self.members])
            with torch.inference_mode():
                actions_t, values_t, log_probs_t = self._act(torch.from_numpy(obs))
            actions = actions_t.numpy()
            rewards = np.zeros((M, E), dtype=np.float32)
            new_obs = []
            terminal: list[tuple[int, int, np.ndarray]] = []
            for k, m in enumerate(self.members):
                o, r, d, infos = self._step_env(m, actions[k])
                m.num_timesteps += E
                rewards[k], dones[k] = r, d
                new_obs.append(o)
                for i, info in enumerate(infos):
                    if info.get("episode") is not None:
                        m.ep_info.append(info["episode"])
                        m.episodes.append({"r": float(info["episode"]["r"]),
                                           "l": float(info["episode"]["l"]),
                                           "woke": float(bool(info.get("woke", False))),
                                           "late": float(info.get("late_rate", np.nan))})
                    if (d[i] and info.get("terminal_observation") is not None
                            and info.get("TimeLimit.truncated", False)):
                        terminal.append((k, i, info["terminal_observation"]))
            if terminal:  # timeouts: bootstrap with the value (sb3 #633), one batched pass
                batch = np.zeros_like(obs)
                for k, i, t_obs in terminal:
                    batch[k, i] = t_obs
                t_values = self._values(batch)
                gamma = np.float32(self.shared.gamma)
                for k, i, _ in terminal:
                    rewards[k, i] = rewards[k, i] + gamma * t_values[k, i]
            self.buffer.add(obs, actions, rewards, starts, values_t.numpy(),
                            log_probs_t.numpy())
            for k, m in enumerate(self.members):
                m.last_obs = new_obs[k]
                m.last_episode_starts = dones[k].copy()
        last_values = self._values(np.stack([m.last_obs for m in self.members]))
        self.buffer.compute_returns_and_advantage(last_values, dones)

    # ----------------------------------------------------------------- the update
    def _update(self) -> dict[str, np.ndarray]:
        """n_epochs passes over the rollout (FastPPO's ``train``, every member at once);
        returns the ``train/*`` statistics per member."""
        data = self.buffer.flat()
        clip = self.clip_range.unsqueeze(1)
        batch_size = self.shared.resolved_batch_size
        gens = [m.torch_gen for m in self.members]
        np_gens = [m.np_gen for m in self.members]
        pg, vl, ent, clipf, kl = [], [], [], [], []
        loss = None
        for _ in range(self.shared.n_epochs):
            kl = []
            for b in self.buffer.minibatches(data, batch_size, np_gens):
                mean, std, values = self.net(self.params.views, b["obs"], True, gens)
                log_prob = _log_prob(b["actions"], mean, std)
                entropy = _sum_last(_ENTROPY_CONST + torch.log(std)).expand_as(log_prob)
                adv = b["advantages"]
                if adv.shape[1] > 1:
                    adv = (adv - adv.mean(1, keepdim=True)) / (adv.std(1, keepdim=True) + 1e-8)
                ratio = torch.exp(log_prob - b["old_log_prob"])
                policy_loss = -torch.min(adv * ratio,
                                         adv * torch.clamp(ratio, 1 - clip, 1 + clip)).mean(1)
                value_loss = ((b["returns"] - values) ** 2).mean(1)
                entropy_loss = -entropy.mean(1)
                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
                with torch.no_grad():
                    log_ratio = log_prob - b["old_log_prob"]
                    kl.append(((torch.exp(log_ratio) - 1) - log_ratio).mean(1))
                    pg.append(policy_loss.detach())
                    vl.append(value_loss.detach())
                    ent.append(entropy_loss.detach())
                    clipf.append((torch.abs(ratio - 1) > clip).float().mean(1))
                grad = self.params.backward(loss.sum())
                clip_grad_norm_(grad, self.max_grad_norm)
                self.optim.step(grad)
            for m in self.members:
                m.n_updates += 1
        stats = {"train/policy_gradient_loss": torch.stack(pg).mean(0),
                 "train/value_loss": torch.stack(vl).mean(0),
                 "train/entropy_loss": torch.stack(ent).mean(0),
                 "train/clip_fraction": torch.stack(clipf).mean(0),
                 "train/approx_kl": torch.stack(kl).mean(0)}
        out = {k: v.numpy().astype(np.float64) for k, v in stats.items()}
        if loss is not None:
            out["train/loss"] = loss.detach().numpy().astype(np.float64)
        return out

    # ----------------------------------------------------------------- logging
    def _open_logs(self, start: int, fresh: bool) -> None:
        for m in self.members:
            m.out.mkdir(parents=True, exist_ok=True)
            write_train_config(m.out, m.config)
            path = m.out / REWARDS_CSV
            if fresh:
                path.unlink(missing_ok=True)
            truncate_rewards(path, start)
            new = not path.exists()
            m.rewards_file = path.open("a", newline="")
            m.rewards_writer = csv.DictWriter(m.rewards_file, fieldnames=list(REWARD_COLUMNS))
            if new:
                m.rewards_writer.writeheader()
            m.logger = configure(str(m.out / "logs" / f"run_{start:06d}"), ["csv", "tensorboard"])
        if self.progress:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self.shared.iterations, initial=start, unit="it",
                             desc=f"PPO {self.shared.policy} x{len(self.members)}",
                             dynamic_ncols=True)

    def _log_iteration(self, stats: dict[str, np.ndarray]) -> None:
        wall = time.perf_counter() - self._t0
        recent = []
        for k, m in enumerate(self.members):
            eps, m.episodes = m.episodes, []
            row = {
                "iteration": self.iteration,
                "timesteps": m.num_timesteps,
                "episodes": len(eps),
                "ep_reward_mean": float(np.mean([e["r"] for e in eps])) if eps else math.nan,
                "ep_reward_mean_100": (float(np.mean([e["r"] for e in m.ep_info]))
                                       if m.ep_info else math.nan),
                "step_reward_mean": float(np.mean(self.buffer.rewards[k])),
                "wake_rate": float(np.mean([e["woke"] for e in eps])) if eps else math.nan,
                "late_rate_mean": float(np.mean([e["late"] for e in eps])) if eps else math.nan,
                "ep_length_mean": float(np.mean([e["l"] for e in eps])) if eps else math.nan,
                "wall_s": wall,
            }
            m.rewards_writer.writerow(row)
            m.rewards_file.flush()
            recent.append(row["ep_reward_mean_100"])
            log = m.logger
            assert log is not None
            for key in ("ep_reward_mean", "step_reward_mean", "wake_rate", "late_rate_mean"):
                if not math.isnan(row[key]):
                    log.record(f"sleepcruise/{key}", row[key])
            for key, values in stats.items():
                log.record(key, float(values[k]))
            log.record("train/explained_variance", float(explained_variance(
                self.buffer.values[k].flatten(), self.buffer.returns[k].flatten())))
            log.record("train/std", float(
                self.params.views["log_std"][k].detach().exp().mean()))
            log.record("train/learning_rate", m.config.lr)
            log.record("train/clip_range", m.config.clip_range)
            log.record("train/n_updates", m.n_updates, exclude="tensorboard")
            if m.ep_info:
                log.record("rollout/ep_rew_mean", float(np.mean([e["r"] for e in m.ep_info])))
                log.record("rollout/ep_len_mean", float(np.mean([e["l"] for e in m.ep_info])))
            log.record("time/iterations", self.iteration, exclude="tensorboard")
            log.record("time/total_timesteps", m.num_timesteps, exclude="tensorboard")
            log.dump(step=m.num_timesteps)
        if self._bar is not None:
            self._bar.update(1)
            have = [r for r in recent if not math.isnan(r)]
            if have:
                self._bar.set_postfix(ret=f"{np.mean(have):.2f}",
                                      spread=f"{min(have):.2f}..{max(have):.2f}")

    def _close_logs(self) -> None:
        for m in self.members:
            if m.rewards_file is not None:
                m.rewards_file.close()
                m.rewards_file = None
            if m.logger is not None:
                m.logger.close()
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    # ----------------------------------------------------------------- checkpoints
    def _state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """(tensors, JSON) of the whole population after :attr:`iteration` iterations."""
        tensors: dict[str, Any] = {"params": self.params.flat(),
                                   "last_obs": torch.from_numpy(np.stack(
                                       [m.last_obs for m in self.members]).copy())}
        opt = self.optim.state()
        tensors["exp_avg"], tensors["exp_avg_sq"] = opt["exp_avg"], opt["exp_avg_sq"]
        for k, m in enumerate(self.members):
            tensors[f"torch_gen_{k}"] = m.torch_gen.get_state()
        side = {
            "iteration": self.iteration,
            "optimizer_steps": opt["steps"],
            "members": [{
                "name": m.spec.name,
                "num_timesteps": m.num_timesteps,
                "n_updates": m.n_updates,
                "np_gen": ckpt.numpy_state_to_json(m.np_gen.get_state()),
                "trip_draws": m.env.env_method("rng_state"),
                "trips": m.trips,
                "last_episode_starts": [bool(x) for x in m.last_episode_starts],
                "ep_info": [{"r": float(e["r"]), "l": int(e["l"]), "t": float(e["t"])}
                            for e in m.ep_info],
            } for m in self.members],
        }
        return tensors, side

    def _restore(self, tensors: dict[str, torch.Tensor], side: dict[str, Any]) -> None:
        self.params.load_flat(tensors["params"])
        self.optim.load_state({"exp_avg": tensors["exp_avg"],
                               "exp_avg_sq": tensors["exp_avg_sq"],
                               "steps": side["optimizer_steps"]})
        self.iteration = int(side["iteration"])
        for k, (m, rec) in enumerate(zip(self.members, side["members"], strict=True)):
            if rec["name"] != m.spec.name:
                raise ValueError(f"checkpoint: member {k} is {rec['name']!r}, expected "
                                 f"{m.spec.name!r}")
            m.torch_gen.set_state(tensors[f"torch_gen_{k}"])
            m.np_gen.set_state(ckpt.numpy_state_from_json(rec["np_gen"]))
            m.num_timesteps = int(rec["num_timesteps"])
            m.n_updates = int(rec["n_updates"])
            m.ep_info.extend(rec["ep_info"])
            m.last_episode_starts = np.array(rec["last_episode_starts"], dtype=bool)
            m.trips = rec["trips"]
            m.last_obs = ckpt.replay_trips(m.env, rec["trips"], rec["trip_draws"])
            if not np.array_equal(m.last_obs, tensors["last_obs"][k].numpy()):
                raise ValueError(
                    f"checkpoint: member {m.spec.name!r}: replaying its trips in flight did "
                    "not reproduce the stored observation (a changed env or map since the "
                    "checkpoint?); start the run afresh")

    def _checkpoint(self) -> None:
        tensors, side = self._state()
        ckpt.save(self.out, self.iteration, tensors, side, self.shared.keep_checkpoints)

    # ----------------------------------------------------------------- the run
    def _check_folder(self, resume: bool) -> tuple[dict[str, Any], dict[str, Any]] | None:
        """The checkpoint to resume from (None: start afresh); refuses a clash."""
        record = population_record(self.specs)
        path = self.out / POPULATION_JSON
        if not path.exists():
            clash = [s.name for s in self.specs if read_train_config(self.out / s.name)]
            if clash:
                raise FileExistsError(f"{self.out}: member folders {clash} already hold runs")
            return None
        if not resume:
            raise FileExistsError(
                f"out_dir {str(self.out)!r} already holds a population ({POPULATION_JSON}); "
                "pass resume=True (CLI: --resume) to continue it, or choose another out_dir")
        stored = ckpt.read_json(path, POPULATION_JSON)
        if stored.get("members") != json.loads(json.dumps(record))["members"]:
            raise ValueError(f"resume in {str(self.out)!r}: the members or their configs differ "
                             f"from the stored population's ({POPULATION_JSON})")
        found = ckpt.latest(self.out)
        if found is None:
            return None
        return ckpt.load(found)

    def _finished(self) -> bool:
        n = self.shared.iterations
        for s in self.specs:
            final = self.out / s.name / MODEL_DIR / MODEL_JSON
            if not final.exists() or json.loads(final.read_text()).get("iterations") != n:
                return False
        return True

    def train(self, resume: bool = False) -> list[Path]:
        """Train every member to ``iterations`` (resuming from the last checkpoint if
        ``resume``) and return the members' model folders."""
        found = self._check_folder(resume)
        if (self.out / POPULATION_JSON).exists() and self._finished():
            return [self.out / s.name / MODEL_DIR for s in self.specs]
        self.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out / POPULATION_JSON,
                          json.dumps(population_record(self.specs), indent=2))
        self._setup()
        try:
            if found is None:
                self._start_envs()
            else:
                self._restore(*found)
            start = self.iteration
            if start > self.shared.iterations:
                raise ValueError(f"iterations = {self.shared.iterations}: the population in "
                                 f"{str(self.out)!r} already has a checkpoint after {start}")
            self._open_logs(start, fresh=found is None)
            self._t0 = time.perf_counter()
            every = self.shared.checkpoint_every
            while self.iteration < self.shared.iterations:
                self._rollout()
                stats = self._update()
                self.iteration += 1
                self._log_iteration(stats)
                if self.iteration % every == 0 or self.iteration == self.shared.iterations:
                    self._checkpoint()
            return self._save_agents(start, found is not None)
        finally:
            self._close_logs()
            for m in self.members:
                m.env.close()

    def _save_agents(self, start: int, resumed: bool) -> list[Path]:
        wall_s = time.perf_counter() - self._t0
        out = []
        names = [s.name for s in self.specs]
        for k, m in enumerate(self.members):
            cfg = m.config
            torch.nn.utils.vector_to_parameters(self.params.member_vector(k),
                                                m.model.policy.parameters())
            m.model.num_timesteps = m.num_timesteps
            m.model._n_updates = m.n_updates
            meta = agent_metadata(cfg, wall_s, start if resumed else None)
            meta["population"] = {"members": names, "member": m.spec.name,
                                  "trainer": "controllers.ppo.population"}
            out.append(save_agent(m.model, m.out / MODEL_DIR, cfg.env_config, cfg.policy, meta))
        return out


def _sum_last(t: torch.Tensor) -> torch.Tensor:
    """Sum over the action dimension (the last)."""
    return t.sum(dim=-1)


def _log_prob(actions: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Gaussian log-density summed over the action dimension (FastPPO's ``_log_prob``)."""
    var = std**2
    return _sum_last(-((actions - mean) ** 2) / (2 * var) - std.log() - _LOG_SQRT_2PI)


def train_population(members: Sequence[MemberSpec], out_dir: str | Path, *,
                     resume: bool = False, progress: bool = True,
                     env_step_times: list[float] | None = None) -> list[Path]:
    """Train a population (:class:`PopulationTrainer`); returns the members' model folders.

    One member is trained as a single run (:func:`controllers.ppo.train.train` into
    ``out_dir/<name>``: FastPPO, today's numbers and checkpoints), unless ``out_dir`` already
    holds a population of one (trained by :class:`PopulationTrainer` directly).

    Raises:
        ValueError: members that cannot train together (named field and values), or a resume
            whose members differ from the stored population's.
        FileExistsError: ``out_dir`` holds a population (or member runs) and not ``resume``.
    """
    if len(members) == 1 and not (Path(out_dir) / POPULATION_JSON).exists():
        # a population of one is a single run: FastPPO is faster than one stacked member
        # (the LSTM's oneDNN kernel beats the stacked steps at M = 1), bit for bit today's.
        # Imported here: importing the module ``controllers.ppo.train`` binds that name on the
        # package, over the lazily re-exported function ``controllers.ppo.train``.
        from controllers.ppo.train import train

        (only,) = members
        check_names(members)
        return [train(only.config, Path(out_dir) / only.name, resume=resume,
                      progress=progress)]
    return PopulationTrainer(members, out_dir, progress=progress,
                             env_step_times=env_step_times).train(resume=resume)

