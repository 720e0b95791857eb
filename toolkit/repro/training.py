"""PPO training for the reproduction: run folders, the training config (:func:`agent_config`),
one agent (:func:`train_agent`, :func:`controllers.ppo.train.train`) or a population of one
network's agents in one process (:func:`train_population_job`,
:func:`controllers.ppo.population.train_population`), the pending agents grouped into
populations (:func:`plan_training`) and trained in parallel processes
(:func:`train_in_parallel`), and the shipped agents reused instead."""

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


@dataclass(frozen=True)
class PopulationJob:
    """Agents of one network trained together as one population in ``out``, the parent
    folder of their run folders (each member is named by its run folder: ``seed1``)."""

    policy: str
    out: Path
    jobs: tuple[TrainJob, ...]
    resume: bool  # False: a new population; True: continue the one in ``out``


def job_config(job: TrainJob) -> Any:
    """The :class:`controllers.ppo.config.TrainConfig` ``job`` trains with."""
    return agent_config(job.policy, iterations=job.iterations, seed=job.seed, opts=job.opts,
                        **dict(job.overrides))


def population_members(jobs: Sequence[TrainJob]) -> list[Any]:
    """The :class:`controllers.ppo.population.MemberSpec` of each job (its run folder's name)."""
    from controllers.ppo.population import MemberSpec

    return [MemberSpec(job.run.name, job_config(job)) for job in jobs]


def population_key(job: TrainJob) -> tuple[Any, ...]:
    """What the jobs of one population share: the network, the parent folder (the population's
    folder) and every field a population shares
    (:data:`controllers.ppo.population.members.SHARED_FIELDS`)."""
    from controllers.ppo.population.members import SHARED_FIELDS

    cfg = job_config(job)
    return (job.policy, str(job.run.parent), *(repr(getattr(cfg, f)) for f in SHARED_FIELDS))


def _stored_population(out: Path) -> dict[str, Any] | None:
    """``out/population.json`` (None: no population there, or unreadable)."""
    from controllers.ppo.population.trainer import POPULATION_JSON

    try:
        record = json.loads((out / POPULATION_JSON).read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def plan_training(jobs: Sequence[TrainJob]) -> list[TrainJob | PopulationJob]:
    """``jobs`` (the pending agents, :func:`toolkit.repro.stages.pending_training`) grouped into
    populations, in the order of their first job; what cannot join one stays a single run.

    Jobs of one :func:`population_key` (network, parent folder, shared fields) form one
    population in their parent folder — Fig. 3's pending seeds of a policy,
    ``<results>/fig3_runs/<policy>`` with members ``seed<k>``; a run folder that already holds
    a finished model (a reused shipped agent) is not pending, so not a member. The run
    folders are those the jobs name, so results and manifests find the agents as before.

    - The parent holds a population (``population.json``) of exactly these members and
      configs: that population continues (resume after a kill).
    - It holds another population (more seeds asked for since, or a changed config): each job
      trains as a single run in its folder, as before populations (a changed config is then
      refused by the single run's resume check, as it always was).
    - No population there: a job whose folder already holds a run (``train.json``, a single
      run begun earlier) continues as that single run; the others, when two or more, form a
      new population (one population per parent folder: a second group with the same parent,
      or members :func:`~controllers.ppo.population.check_members` refuses, train singly).
      A group of one trains as a single run, as it always did: the generalisation agents of
      LSTM and Transformer are different networks and share their parent folder
      (``<results>/protocols/generalisation/<policy>``), which could not hold two
      populations.
    """
    from controllers.ppo.population import check_members
    from controllers.ppo.population.members import population_record

    t = ppo_train()
    groups: dict[tuple[Any, ...], list[TrainJob]] = {}
    for job in jobs:
        groups.setdefault(population_key(job), []).append(job)
    claimed: set[Path] = set()
    plan: list[TrainJob | PopulationJob] = []
    for group in groups.values():
        out = group[0].run.parent
        stored = _stored_population(out)
        if stored is not None:
            record = json.loads(json.dumps(population_record(population_members(group))))
            if out not in claimed and stored.get("members") == record["members"]:
                claimed.add(out)
                plan.append(PopulationJob(group[0].policy, out, tuple(group), True))
            else:
                plan.extend(group)
            continue
        fresh = [j for j in group if not (j.run / t.TRAIN_JSON).is_file()]
        plan.extend(j for j in group if j not in fresh)
        if len(fresh) < 2 or out in claimed:
            plan.extend(fresh)
            continue
        try:
            check_members(population_members(fresh))
        except ValueError:
            plan.extend(fresh)
            continue
        claimed.add(out)
        plan.append(PopulationJob(group[0].policy, out, tuple(fresh), False))
    return plan


def train_population_job(job: PopulationJob, progress: bool = True) -> list[Path]:
    """Train the population ``job`` (continuing it where ``job.resume``) — the single call of
    :func:`controllers.ppo.population.train_population`; the members' run folders."""
    from controllers.ppo.population import train_population

    train_population(population_members(job.jobs), job.out, resume=job.resume,
                     progress=progress)
    return [j.run for j in job.jobs]


def _describe(unit: TrainJob | PopulationJob) -> str:
    if isinstance(unit, PopulationJob):
        seeds = ", ".join(j.run.name for j in unit.jobs)
        return (f"{'continue' if unit.resume else 'train'} {unit.policy} population "
                f"({seeds}; {unit.jobs[0].iterations} iterations) -> {unit.out}")
    return f"train {unit.policy} seed {unit.seed} ({unit.iterations} iterations) -> {unit.run}"


def _run_train_job(job: TrainJob | PopulationJob, progress: bool) -> list[Path]:
    """Train ``job`` (one agent or a population) in this (worker) process; one torch thread
    (the workers share the cores)."""
    import torch

    torch.set_num_threads(1)
    if isinstance(job, PopulationJob):
        return train_population_job(job, progress=progress)
    train_agent(job.policy, job.run, iterations=job.iterations, seed=job.seed,
                resume=job.resume, opts=job.opts, progress=progress, **dict(job.overrides))
    return [job.run]


def train_in_parallel(jobs: Sequence[TrainJob], workers: int) -> None:
    """Train ``jobs`` grouped into populations (:func:`plan_training`) in ``workers``
    processes (one torch thread each; the Transformers, the slowest, first, then the larger
    populations), with one progress bar over the agents; one population or single run trains
    in this process with its own progress bar. Every population and run is resumable."""
    if not jobs:
        return
    plan = plan_training(jobs)
    if workers <= 1 or len(plan) == 1:
        for unit in plan:
            print(_describe(unit), flush=True)
            _run_train_job(unit, progress=True)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    order = sorted(plan, key=lambda u: (u.policy != "transformer",
                                        -len(u.jobs) if isinstance(u, PopulationJob) else -1))
    print(f"training {len(jobs)} agents as {len(order)} populations / runs in "
          f"{min(workers, len(order))} processes: " + "; ".join(map(_describe, order)),
          flush=True)
    with ProcessPoolExecutor(min(workers, len(order)), mp_context=mp.get_context("spawn")) as ex:
        futures = [ex.submit(_run_train_job, unit, False) for unit in order]
        with tqdm(total=len(jobs), desc="agents trained", unit="agent") as bar:
            for fut in as_completed(futures):
                bar.update(len(fut.result()))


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
        if a.seed == 0:  # the shipped agents are seed 0
            reuse_shipped(SHIPPED_GEN_NAME, a.policy, a.run, agent_config(
                a.policy, iterations=iterations, seed=0, opts=opts.fig3_options(),
                **a.overrides))
