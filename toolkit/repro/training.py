"""PPO training for the reproduction, in exactly one place (:func:`train_agent`): run
folders, the training config, parallel jobs, and the shipped agents reused instead."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from toolkit.repro import options
from toolkit.repro.options import Fig3Options, ReproOptions


def ppo_train() -> ModuleType:
    """``controllers.ppo.train``, imported on first use (it loads torch)."""
    import importlib

    return importlib.import_module("controllers.ppo.train")


def run_dir(results: Path, policy: str, seed: int) -> Path:
    """Folder of one Fig. 3 training run: ``<results>/fig3_runs/<policy>/seed<seed>``."""
    return Path(results) / "fig3_runs" / policy / f"seed{seed}"


def agent_dir(results: Path, policy: str) -> Path:
    """The agent that joins the comparison: Fig. 3's seed-0 run of ``policy``."""
    return run_dir(results, policy, 0)


def model_json(run: Path) -> Path:
    """``<run>/model/model.json``: the saved model's metadata (its ``iterations``)."""
    t = ppo_train()
    return run / t.MODEL_DIR / t.MODEL_JSON


def agent_config(policy: str, *, iterations: int, seed: int, opts: Fig3Options,
                 **overrides: Any) -> Any:
    """The :class:`controllers.ppo.config.TrainConfig` :func:`train_agent` trains with."""
    fields: dict[str, Any] = {
        "iterations": iterations,
        "seed": seed,
        "n_steps": opts.n_steps,
        "setting": opts.setting,
        "lr": opts.lr,
        "data_regime": opts.data_regime,
        "env_config": options.scale(opts.quick, opts.map_kind)["env"],
        "checkpoint_every": max(1, iterations // 10),
    }
    from controllers.ppo.config import make_train_config

    return make_train_config(policy, **{**fields, **overrides})


def train_agent(
    policy: str, run: Path, *, iterations: int, seed: int, resume: bool, opts: Fig3Options,
    progress: bool = True, **overrides: Any,
) -> None:
    """Train one PPO agent into ``run`` — the single call of ``controllers.ppo.train.train``.

    ``overrides``: :class:`controllers.ppo.config.TrainConfig` fields replacing those taken
    from ``opts`` (a protocol's ``setting``/``settings``/``seeds``)."""
    config = agent_config(policy, iterations=iterations, seed=seed, opts=opts, **overrides)
    ppo_train().train(config, run, resume=resume, progress=progress)


@dataclass(frozen=True)
class TrainJob:
    """One agent to train: :func:`train_agent`'s arguments."""

    policy: str
    run: Path
    iterations: int
    seed: int
    resume: bool
    opts: Fig3Options
    overrides: tuple[tuple[str, Any], ...] = ()


def _run_train_job(job: TrainJob, progress: bool) -> Path:
    """Train ``job`` in this (worker) process; one torch thread (the workers share the cores)."""
    import torch

    torch.set_num_threads(1)
    train_agent(job.policy, job.run, iterations=job.iterations, seed=job.seed,
                resume=job.resume, opts=job.opts, progress=progress, **dict(job.overrides))
    return job.run


def train_in_parallel(jobs: Sequence[TrainJob], workers: int) -> None:
    """Train ``jobs`` in ``workers`` processes (one torch thread each; the Transformers, the
    slowest, first), with one progress bar over the jobs; one job trains in this process with
    its own progress bar. Each run is resumable, as :func:`train_agent`'s."""
    if not jobs:
        return
    if workers <= 1 or len(jobs) == 1:
        for job in jobs:
            print(f"train {job.policy} seed {job.seed} ({job.iterations} iterations) -> "
                  f"{job.run}", flush=True)
            _run_train_job(job, progress=True)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    order = sorted(jobs, key=lambda j: j.policy != "transformer")
    print(f"training {len(order)} agents in {min(workers, len(order))} processes: "
          + ", ".join(f"{j.policy} seed {j.seed} -> {j.run}" for j in order), flush=True)
    with ProcessPoolExecutor(min(workers, len(order)), mp_context=mp.get_context("spawn")) as ex:
        futures = [ex.submit(_run_train_job, job, False) for job in order]
        for fut in tqdm(as_completed(futures), total=len(futures), desc="agents trained",
                        unit="agent"):
            fut.result()


#: Name of the shipped generalisation agents (``ppo-lstm:gen``, ``ppo-transformer:gen``).
SHIPPED_GEN_NAME = "gen"


#: Name of the shipped Fig. 3 seed-0 agents (``ppo-lstm:paper``, ``ppo-transformer:paper``).
SHIPPED_PAPER_NAME = "paper"


def reuse_shipped(name: str, policy: str, run: Path, config: Any) -> bool:
    """Copy the shipped agent ``ppo-<policy>:<name>`` (package data, ``controllers/ppo/agents``:
    its model, ``train.json`` and reward log) into ``run`` if ``run`` does not exist and the
    agent was trained with ``config`` (the same :meth:`TrainConfig.run_key` — network, PPO
    settings, trips, map — and iterations); True if it did."""
    import shutil

    from controllers.ppo.persistence import load_train_config
    from controllers.ppo.shipped import shipped_agent

    src = shipped_agent(policy, name)
    if src is None or run.exists() or not (src / "train.json").is_file():
        return False
    stored = load_train_config(src / "train.json")
    if (stored.run_key() != config.run_key()
            or json.loads(model_json(src).read_text()).get("iterations") != config.iterations):
        return False
    print(f"reuse the shipped agent ppo-{policy}:{name} (--retrain trains it instead) -> {run}",
          flush=True)
    shutil.copytree(src, run, ignore=shutil.ignore_patterns("README.md"))
    return True


def reuse_shipped_agents(opts: ReproOptions, agents: Sequence[Any], iterations: int) -> None:
    """Copy the shipped generalisation agents (``ppo-<policy>:gen``, :func:`reuse_shipped`)
    into the agents' run folders, so the paper-scale reproduction evaluates them without
    training — unless ``opts.retrain``, at the quick scale, or where a run folder already
    holds a model. Only an agent trained exactly as the protocol would train it (its pool,
    ``iterations``, the run's map) is reused."""
    if opts.retrain or opts.quick:
        return
    for a in agents:
        reuse_shipped(SHIPPED_GEN_NAME, a.policy, a.run, agent_config(
            a.policy, iterations=iterations, seed=0, opts=opts.fig3_options(), **a.overrides))
