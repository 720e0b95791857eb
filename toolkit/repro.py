"""Reproduce the paper (arXiv 2506.06459): its controllers on its trips, its figures, its claims.

The orchestration behind ``sleepcruise repro`` and the ``paper_repro/`` scripts
(docs/architecture.md: toolkit sits above controllers and analysis and wires them):

* **results** — the paper's baselines (Actn2, Actn8, Rand), the tuned constant baseline
  (``BestFixed<k>``: the fixed level with the best mean reward on the protocol's ``train``
  split, :func:`toolkit.protocol.tune_fixed_level`), every registered optional family (MPCs)
  and the agents trained for Fig. 3 run on the same held-out trips (the protocol's ``test``
  split, :func:`scale`) through :func:`toolkit.runner.run_comparison`, which resumes from disk;
* **Fig. 3** — train (or reuse) PPO agents per network and seed, read their reward logs and
  judge convergence with :mod:`analysis.convergence` (:func:`fig3`);
* **figures** — Figs. 2, 4, 5, 6, the route map and trip time series from the saved results,
  drawn by :mod:`analysis.figures`;
* **claims** — the paper's §V-B claims as paired tests, holds / refuted / undecided with
  each difference and its interval (:func:`analysis.claims.print_claims`);
* **agent protocols** (:data:`PROTOCOLS`, :func:`protocol_agents`) — ``generalisation``: one
  model per network on a pool spanning the ``train`` split's settings × seeds, tested on the
  held-out ``test`` settings (it joins the main table, labels ``LSTM-gen``/``TF-gen``);
  ``paper``: one model per network and setting (a few ``train`` settings of different strata,
  :func:`paper_settings`), on that setting's pool of 100 trips, tested on the ``test`` seeds
  of that setting (``protocol_paper.csv``, labels ``LSTM-s<k>``/``TF-s<k>``).

Outputs go to ``<out>/quick/`` or ``<out>/full/`` (results, ``figures/``, ``fig3_*``).
PPO training is called in exactly one place, :func:`train_agent`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pandas as pd

from analysis import convergence as cv
from analysis import figures
from analysis.claims import print_claims
from analysis.stats import controller_summary
from envs.io import atomic_write_text

#: The paper's baselines (§V-B): fixed levels 2 and 8 and the random level.
PAPER_BASELINES = ("actn:2", "actn:8", "rand")
#: Extra controllers joined when their family is registered: family → (spec, in --quick?).
#: The nonlinear MPC costs ~3 ms a control step (≈ 30 s a trip), so quick runs leave it out.
OPTIONAL = {"mpc-osqp": ("mpc-osqp:level=5", True), "mpc-casadi": ("mpc-casadi:level=5", False)}
#: The clairvoyant bound (controllers/oracle.py): every controller's regret is measured
#: against it; it sees the trip's future and is labelled so.
ORACLE_SPEC = "Bound-clairvoyant=oracle"
#: The trained agents that join the comparison (Fig. 3's seed-0 runs), when on disk,
#: with their controller labels.
AGENT_POLICIES = {"lstm": "LSTM", "transformer": "TF"}

#: Fig. 3: the networks trained and their legend labels.
FIG3_POLICIES = ("lstm", "transformer")
FIG3_LABELS = {"lstm": "LSTM", "transformer": "Transformer"}
#: The map the reproduction drives by default: CARLA's Town07, as the paper did (shipped
#: package data, envs/data/town07). ``town07`` is the generated Town07-like map family, kept
#: for generalisation; every printed table names the map it ran on.
REPRO_MAP = "carla-town07"
#: ``map.kind`` → (what tables call it, results-folder suffix).
REPRO_MAPS: dict[str, tuple[str, str]] = {
    "carla-town07": ("CARLA Town07", ""),
    "town07": ("generated Town07-like maps (scenario family)", "-generated"),
}
#: The paper's claim (§V-B): "Both models converge within 500 iterations".
PAPER_CONVERGENCE_ITERATIONS = 500


# ----------------------------------------------------------------------------- set-up, scale
@dataclass(frozen=True)
class ReproOptions:
    """Where and at what scale the reproduction runs.

    out: results and figures folder (a ``quick``/``full`` subfolder is used, ``-generated``
    appended on the generated maps); quick: the small CI scale instead of the paper's;
    map_kind: the map (:data:`REPRO_MAPS`, default CARLA Town07); workers: parallel trip
    processes;
    extra_controllers: controller specs joined to the comparison; protocols: the agent
    protocols (:func:`protocol_agents`) whose agents are trained (or reused) and evaluated.
    """

    out: Path = Path("results/paper")
    quick: bool = False
    workers: int = 2
    map_kind: str = REPRO_MAP
    extra_controllers: tuple[str, ...] = ()
    #: agent protocols trained and evaluated (:data:`PROTOCOLS`); () leaves them out
    protocols: tuple[str, ...] = ("generalisation",)
    #: PPO iterations of the protocol agents; None: Fig. 3's (quick 30, else 2000)
    agent_iterations: int | None = None
    #: networks trained per protocol
    agent_policies: tuple[str, ...] = FIG3_POLICIES
    #: join the clairvoyant bound (:data:`ORACLE_SPEC`) to the comparison, for the regrets
    oracle: bool = True
    #: train the generalisation agents even where a shipped agent of the paper's scale exists
    #: (:func:`reuse_shipped_agents`)
    retrain: bool = False

    def __post_init__(self) -> None:
        check_map(self.map_kind)

    @property
    def results_dir(self) -> Path:
        """``<out>/quick`` or ``<out>/full`` (``…-generated`` on the generated maps): results,
        records, Fig. 3 runs."""
        return Path(self.out) / (("quick" if self.quick else "full")
                                 + REPRO_MAPS[self.map_kind][1])

    def fig3_options(self, **fields: Any) -> Fig3Options:
        """Fig. 3's set-up at this scale and on this map (``fields``: further options)."""
        return Fig3Options(quick=self.quick, map_kind=self.map_kind, **fields)

    def figure_stem(self, name: str) -> Path:
        """``<results_dir>/figures/<name>`` (folder created)."""
        d = self.results_dir / "figures"
        d.mkdir(parents=True, exist_ok=True)
        return d / name


def check_map(map_kind: str) -> str:
    """``map_kind`` if the reproduction drives it (:data:`REPRO_MAPS`); else ValueError."""
    if map_kind not in REPRO_MAPS:
        raise ValueError(f"map = {map_kind!r}: allowed {list(REPRO_MAPS)} (carla-town07: "
                         "CARLA's Town07; town07: the generated Town07-like maps)")
    return map_kind


def map_name(map_kind: str) -> str:
    """What the reproduction's tables call ``map_kind``."""
    return REPRO_MAPS[check_map(map_kind)][0]


def scale(quick: bool, map_kind: str = REPRO_MAP) -> dict[str, Any]:
    """Quick: a small run for CI. Default: the paper's scale (>= 100 trips per controller).

    Results are on the protocol's held-out ``test`` split (quick: its first 2 settings × 3
    seeds); ``tune``: the ``train`` trips the constant baseline is tuned on (quick: 2 × 2);
    ``env``: the env config overrides (the map; quick: 1.5 km routes).
    """
    from toolkit.protocol import get_split

    test, train = get_split("test"), get_split("train")
    env: dict[str, Any] = {"map": {"kind": check_map(map_kind)}}
    if quick:
        return {
            "settings": list(test.settings[:2]),
            "seeds": list(test.seeds[:3]),
            "env": {**env, "route": {"length_m": 1500.0}},
            "cloud_trips": 6,
            "tune": train.subset(2, 2),
        }
    return {"settings": list(test.settings), "seeds": list(test.seeds), "env": env,
            "cloud_trips": 10, "tune": train}


def _ppo_train() -> ModuleType:
    """``controllers.ppo.train``, imported on first use (it loads torch)."""
    import importlib

    return importlib.import_module("controllers.ppo.train")


def run_dir(results: Path, policy: str, seed: int) -> Path:
    """Folder of one Fig. 3 training run: ``<results>/fig3_runs/<policy>/seed<seed>``."""
    return Path(results) / "fig3_runs" / policy / f"seed{seed}"


def agent_dir(results: Path, policy: str) -> Path:
    """The agent that joins the comparison: Fig. 3's seed-0 run of ``policy``."""
    return run_dir(results, policy, 0)


def _model_json(run: Path) -> Path:
    t = _ppo_train()
    return run / t.MODEL_DIR / t.MODEL_JSON


def controllers(
    extra: Sequence[str] | None = None,
    results: Path | None = None,
    quick: bool = False,
    best_fixed: str | None = None,
) -> list[str]:
    """The paper's baselines, the tuned constant baseline ``best_fixed`` (a spec, from
    :func:`best_fixed_spec`) if given, every registered optional family, and the agents
    trained by :func:`fig3` in ``results`` (if any), then ``extra`` specs not already listed."""
    from controllers.registry import available

    names = available()
    specs = list(PAPER_BASELINES)
    if best_fixed is not None:
        specs.append(best_fixed)
    for family, (spec, in_quick) in OPTIONAL.items():
        if family in names and (in_quick or not quick):
            specs.append(spec)
    if results is not None:
        for policy, label in AGENT_POLICIES.items():
            if _model_json(agent_dir(results, policy)).is_file():
                specs.append(f"{label}=ppo-{policy}:{agent_dir(results, policy)}")
    for spec in extra or []:
        if spec not in specs:
            specs.append(spec)
    return specs


def best_fixed_spec(opts: ReproOptions) -> str:
    """Tune (or reuse, from ``<results_dir>/tune_fixed``) the constant baseline on the scale's
    ``train`` trips; its labelled spec ``BestFixed<k>=actn:<k>``. Writes ``tune_fixed.csv``."""
    from toolkit import protocol

    sc = scale(opts.quick, opts.map_kind)
    level, table = protocol.tune_fixed_level(
        sc["tune"], opts.results_dir / "tune_fixed", env_config=sc["env"],
        workers=opts.workers, progress=True)
    atomic_write_text(opts.results_dir / "tune_fixed.csv", table.to_csv(index=False))
    return protocol.best_fixed_spec(level)


#: Results tables already built during one :func:`run` (None outside it): each stage that
#: needs the table gets it once, not one resumed comparison per figure.
_RUN_RESULTS: dict[ReproOptions, pd.DataFrame] | None = None
#: Wall seconds per part of the current :func:`run` (``training``, ``evaluation``, each stage
#: without the evaluation it triggered), for ``timing.json`` (:func:`write_timing`).
_RUN_CLOCK: dict[str, float] = {}


def ensure_results(opts: ReproOptions) -> pd.DataFrame:
    """Run (or resume) the comparison of :func:`controllers` (with the tuned constant
    baseline, :func:`best_fixed_spec`, and the ``generalisation`` protocol's agents when
    ``opts.protocols`` holds it, trained or reused) on the scale's trips; the results table,
    one row per trip (:func:`toolkit.runner.run_comparison`)."""
    if _RUN_RESULTS is not None and opts in _RUN_RESULTS:
        return _RUN_RESULTS[opts]
    t0 = time.perf_counter()
    df = _build_results(opts)
    if _RUN_RESULTS is not None:
        _RUN_RESULTS[opts] = df
        _RUN_CLOCK["evaluation"] = _RUN_CLOCK.get("evaluation", 0.0) + time.perf_counter() - t0
    return df


def _build_results(opts: ReproOptions) -> pd.DataFrame:
    from toolkit.runner import run_comparison

    sc = scale(opts.quick, opts.map_kind)
    agents = ([a.spec for a in ensure_protocol_agents(opts, "generalisation")]
              if "generalisation" in opts.protocols else [])
    oracle = [ORACLE_SPEC] if opts.oracle else []
    return run_comparison(
        controllers(list(opts.extra_controllers) + agents + oracle, opts.results_dir,
                    opts.quick, best_fixed=best_fixed_spec(opts)),
        sc["settings"],
        sc["seeds"],
        opts.results_dir,
        env_config=sc["env"],
        workers=opts.workers,
        progress=True,
    )


def sampled_trips(df: pd.DataFrame, n: int) -> pd.DataFrame:
    """The paper's Fig. 4 sample: the same n trips (setting, seed) for every controller."""
    trips = df[["setting", "seed"]].drop_duplicates().sort_values(["setting", "seed"])
    chosen = trips.sample(n=min(n, len(trips)), random_state=0)
    return df.merge(chosen, on=["setting", "seed"])


# ------------------------------------------------------------------------ Figs. 2, 4, 5, 6, …
def fig4(opts: ReproOptions) -> list[Path]:
    """Paper Fig. 4: movement vs late rate over the sampled trips."""
    df = ensure_results(opts)
    sample = sampled_trips(df, scale(opts.quick, opts.map_kind)["cloud_trips"])
    return figures.fig_cloud(sample, opts.figure_stem("fig4_cloud"))


def fig5(opts: ReproOptions) -> list[Path]:
    """Paper Fig. 5: mean late rate per controller (95 % two-way cluster bootstrap CI)."""
    summary = controller_summary(ensure_results(opts))
    return figures.fig_late_rate(summary, opts.figure_stem("fig5_late_rate"))


def fig6(opts: ReproOptions) -> list[Path]:
    """Paper Fig. 6: wake-up rate per controller (95 % CI: cluster bootstrap ∪ Clopper–Pearson)."""
    summary = controller_summary(ensure_results(opts))
    return figures.fig_wakeup_rate(summary, opts.figure_stem("fig6_wakeup_rate"))


def fig_reward(opts: ReproOptions) -> list[Path]:
    """Paper Fig. 2: the reward R(ε) at the configured ε_th and rise rate."""
    from envs.config import RewardConfig
    from envs.gym.reward import reward

    cfg = RewardConfig()
    return figures.fig_reward(
        cfg.eps_threshold,
        cfg.rise_rate,
        opts.figure_stem("fig_reward"),
        lambda e: reward(e, cfg.eps_threshold, cfg.rise_rate),
    )


def route_geometry(quick: bool, map_kind: str = REPRO_MAP
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """The default route of the scale's env config: polyline, checkpoint and junction
    positions (m, x/y) and junction controls, as :func:`analysis.figures.draw_route` takes."""
    from envs.config import make_env_config
    from envs.maps.planner import build_route

    cfg = make_env_config(scale(quick, map_kind)["env"])
    _, route = build_route(cfg, 0)
    poly = route.polyline_xy_m
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))])
    ratio = cum[-1] / route.length_m  # the drawn polyline is approximate at junction corners

    def xy(s: Sequence[float]) -> np.ndarray:
        s = np.asarray(s) * ratio
        return np.column_stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])])

    return (poly, xy(route.checkpoints_m), xy([j.s_m for j in route.junctions]),
            [j.control for j in route.junctions])


def fig_route(opts: ReproOptions) -> list[Path]:
    """The default route on the reproduction's map, with checkpoints and junction controls."""
    return figures.fig_route(*route_geometry(opts.quick, opts.map_kind),
                             opts.figure_stem("fig_route"))


def fig_timeseries(opts: ReproOptions, ctrls: Sequence[str] = ("actn:2", "actn:8")) -> list[Path]:
    """One trip's time series per baseline (the first trip by setting and seed)."""
    from toolkit.runner import TripKey, load_record

    df = ensure_results(opts)
    first = df.sort_values(["setting", "seed"]).iloc[0]
    setting = None if first.setting != first.setting else int(first.setting)  # NaN: none
    paths: list[Path] = []
    for ctrl in ctrls:
        key = TripKey(ctrl, setting, int(first.seed))
        rec = load_record(opts.results_dir, key)
        paths += figures.fig_trip_timeseries(
            rec,
            rec.meta["wake_threshold_mps2"],
            opts.figure_stem(f"fig_timeseries_{ctrl.replace(':', '')}"),
        )
    return paths


# ---------------------------------------------------------------------- Fig. 3: PPO training
@dataclass(frozen=True)
class Fig3Options:
    """Fig. 3's training set-up (paper §V-A: 2000 iterations × 20 steps, Adam 1e-4, one
    model per traffic setting, a pool of trips). ``None`` fields take the scale's default:
    seeds 3 (quick 2), iterations 2000 (quick 30), window max(5, iterations / 20)."""

    out: Path = Path("results/paper")
    quick: bool = False
    seeds: int | None = None
    iterations: int | None = None
    reuse: bool = False
    setting: int = 0
    data_regime: str = "pool"
    lr: float = 1e-4
    n_steps: int = 20
    window: int | None = None
    policies: tuple[str, ...] = FIG3_POLICIES
    map_kind: str = REPRO_MAP

    def resolved(self) -> tuple[int, int, int]:
        """(seeds, iterations, window); ValueError if seeds or iterations < 1."""
        seeds = self.seeds if self.seeds is not None else (2 if self.quick else 3)
        iterations = self.iterations if self.iterations is not None else (
            30 if self.quick else 2000)
        if seeds < 1 or iterations < 1:
            raise ValueError("--seeds and --iterations must be >= 1")
        return seeds, iterations, self.window or cv.default_window(iterations)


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
        "env_config": scale(opts.quick, opts.map_kind)["env"],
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
    _ppo_train().train(config, run, resume=resume, progress=progress)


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


def pending_training(opts: ReproOptions, names: Sequence[str]) -> list[TrainJob]:
    """Every agent the stages ``names`` will train (and not reuse): Fig. 3's runs when fig3
    is named, the protocols' agents when a stage needs the results or ``protocols``."""
    jobs: list[TrainJob] = []
    t = _ppo_train()
    if "fig3" in names:
        f3 = opts.fig3_options(out=opts.results_dir, reuse=True)
        seeds, iterations, _ = f3.resolved()
        for policy in f3.policies:
            for seed in range(seeds):
                run = run_dir(f3.out, policy, seed)
                if seed == 0 and not (opts.retrain or opts.quick):
                    reuse_shipped(SHIPPED_PAPER_NAME, policy, run, agent_config(
                        policy, iterations=iterations, seed=0, opts=f3))
                final = run / t.MODEL_DIR / t.MODEL_JSON
                if not (final.is_file()
                        and json.loads(final.read_text()).get("iterations") == iterations):
                    jobs.append(TrainJob(policy, run, iterations, seed,
                                         (run / t.TRAIN_JSON).is_file(), f3))
    needs_results = any(n in RESULTS_STAGES for n in names)
    for protocol in opts.protocols:
        # generalisation agents join the main results; the other protocols have own tables
        if not (needs_results if protocol == "generalisation" else "protocols" in names):
            continue
        iterations = opts.agent_iterations or opts.fig3_options().resolved()[1]
        agents = protocol_agents(protocol, opts.results_dir, opts.quick, opts.agent_policies)
        if protocol == "generalisation":
            reuse_shipped_agents(opts, agents, iterations)
        for a in agents:
            if not _model_json(a.run).is_file() or json.loads(
                    _model_json(a.run).read_text()).get("iterations") != iterations:
                jobs.append(TrainJob(a.policy, a.run, iterations, 0, True,
                                     opts.fig3_options(),
                                     tuple(sorted(a.overrides.items()))))
    return jobs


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
            or json.loads(_model_json(src).read_text()).get("iterations") != config.iterations):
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


def train_agents(opts: Fig3Options) -> dict[str, list[Path]]:
    """Train (or, with ``reuse``, reuse finished and continue unfinished) every (policy,
    seed) run of Fig. 3; the run folders per policy."""
    seeds, iterations, _ = opts.resolved()
    t = _ppo_train()
    runs: dict[str, list[Path]] = {}
    for policy in opts.policies:
        runs[policy] = []
        for seed in range(seeds):
            run = run_dir(opts.out, policy, seed)
            final = run / t.MODEL_DIR / t.MODEL_JSON
            if run.exists() and not opts.reuse:
                raise SystemExit(
                    f"{run} exists: pass --reuse to reuse or continue it, or choose another --out"
                )
            if (
                opts.reuse
                and final.is_file()
                and json.loads(final.read_text()).get("iterations") == iterations
            ):
                print(f"reuse {policy} seed {seed}: {run}")
            else:
                print(f"train {policy} seed {seed} ({iterations} iterations) -> {run}", flush=True)
                train_agent(policy, run, iterations=iterations, seed=seed,
                            resume=opts.reuse and (run / t.TRAIN_JSON).is_file(), opts=opts)
            runs[policy].append(run)
    return runs


def reward_curves(runs: dict[str, list[Path]], iterations: int) -> dict[str, np.ndarray]:
    """policy → (seeds, iterations) accumulated episode reward, from each run's reward log."""
    csv = _ppo_train().REWARDS_CSV
    return {
        p: np.vstack([cv.reward_curve(pd.read_csv(r / csv), iterations) for r in rs])
        for p, rs in runs.items()
    }


def fig3(opts: Fig3Options) -> dict[str, Any]:
    """Paper Fig. 3: train/reuse the agents, judge convergence, draw and save the figure.

    Writes ``<out>/fig3_convergence.png/.pdf`` and ``<out>/fig3_convergence.json`` (the
    definition, set-up, per-policy convergence and run folders); returns that JSON's dict.
    """
    seeds, iterations, window = opts.resolved()
    runs = train_agents(opts)
    curves = reward_curves(runs, iterations)
    per_policy = cv.convergence_summary(curves, window, PAPER_CONVERGENCE_ITERATIONS)
    for policy, row in per_policy.items():
        row["runs"] = [str(r) for r in runs[policy]]
    result: dict[str, Any] = {
        "definition": cv.definition(window),
        "iterations": iterations,
        "seeds": seeds,
        "window": window,
        "setting": opts.setting,
        "data_regime": opts.data_regime,
        "quick": opts.quick,
        "paper_claim_iterations": PAPER_CONVERGENCE_ITERATIONS,
        "policies": per_policy,
    }
    conv = {p: r["convergence_iteration_mean_curve"] for p, r in per_policy.items()}
    out = Path(opts.out)
    figs = figures.fig_convergence(curves, conv, window, out / "fig3_convergence", FIG3_LABELS)
    result["figures"] = [str(f) for f in figs]
    atomic_write_text(out / "fig3_convergence.json", json.dumps(result, indent=2))
    print_convergence(result)
    return result


def print_convergence(result: dict[str, Any]) -> None:
    """The Fig. 3 result in a few lines: convergence per policy and the figure paths."""
    print(f"convergence ({result['definition']}):")
    for policy, r in result["policies"].items():
        print(
            f"  {FIG3_LABELS.get(policy, policy):12s} "
            f"mean curve: {r['convergence_iteration_mean_curve']}"
            f"  per seed: {r['convergence_iteration_per_seed']}"
            f"  (first reached: {r['reach_iteration_mean_curve']})"
            f"  reward {r['initial_reward']:.3f} -> plateau {r['plateau_reward']:.3f}"
        )
    print("figures:", ", ".join(result["figures"]))


# ------------------------------------------------------------------------- agent protocols
#: The agent protocols: name → label tag pattern (``{k}``: the paper protocol's setting).
PROTOCOLS = {"generalisation": "gen", "paper": "s{k}"}
#: Settings the paper protocol trains on (one model per network and setting).
PAPER_N_SETTINGS = 3
#: Trips in the paper protocol's per-setting pool (paper: 100).
PAPER_POOL_SIZE = 100


def paper_settings(n: int = PAPER_N_SETTINGS) -> list[int]:
    """``n`` settings of the ``train`` split for the paper protocol, chosen greedily (in the
    split's order) to cover distinct roughness classes and density bands first."""
    from toolkit.protocol import get_split, setting_stratum

    train = list(get_split("train").settings)
    chosen: list[int] = []
    for strict in (True, False):
        for k in train:
            if len(chosen) >= n or k in chosen:
                continue
            klass, band = setting_stratum(k)
            seen = [setting_stratum(c) for c in chosen]
            if not strict or all(klass != c and band != b for c, b in seen):
                chosen.append(k)
    return chosen


@dataclass(frozen=True)
class ProtocolAgent:
    """One agent of a protocol: what it trains on, what it is tested on, where it lives."""

    protocol: str
    policy: str
    label: str
    run: Path
    overrides: dict[str, Any]
    train_settings: tuple[int, ...]
    test_settings: tuple[int, ...]
    test_seeds: tuple[int, ...]

    @property
    def spec(self) -> str:
        """The labelled controller spec, ``<label>=ppo-<policy>:<run>``."""
        return f"{self.label}=ppo-{self.policy}:{self.run}"

    def train_trips(self) -> set[tuple[int, int]]:
        """Every (setting, trip seed) of the agent's training pool."""
        from controllers.ppo.config import make_train_config

        seeds = make_train_config(self.policy, data_regime="pool",
                                  **{k: v for k, v in self.overrides.items()
                                     if k in ("seeds", "pool_size", "pool_seed")}).pool_seeds()
        return {(int(k), int(s)) for k in self.train_settings for s in seeds}


def protocol_agents(protocol: str, results: Path, quick: bool = False,
                    policies: Sequence[str] = FIG3_POLICIES) -> list[ProtocolAgent]:
    """The agents of ``protocol`` (:data:`PROTOCOLS`) and their train/test trips.

    ``generalisation``: per network, one model on the pool ``train`` settings × ``train``
    seeds (one pair per episode), tested on the scale's ``test`` trips (settings it never
    saw). ``paper``: per network and :func:`paper_settings` setting (quick: 2), one model on
    a pool of :data:`PAPER_POOL_SIZE` trip seeds (the test seeds excluded), tested on the
    scale's ``test`` seeds of that setting. Run folders: ``<results>/protocols/<protocol>/``.
    """
    from controllers.ppo.data import trip_pool
    from toolkit.protocol import get_split

    if protocol not in PROTOCOLS:
        raise SystemExit(f"protocol {protocol!r}: unknown; available: {list(PROTOCOLS)}")
    sc = scale(quick)
    test_settings, test_seeds = tuple(sc["settings"]), tuple(int(s) for s in sc["seeds"])
    root = Path(results) / "protocols" / protocol
    agents: list[ProtocolAgent] = []
    if protocol == "generalisation":
        train = get_split("train")
        for policy in policies:
            label = f"{AGENT_POLICIES.get(policy, policy.upper())}-{PROTOCOLS[protocol]}"
            overrides = {"setting": None, "settings": tuple(train.settings),
                         "seeds": tuple(train.seeds), "data_regime": "pool"}
            agents.append(ProtocolAgent(protocol, policy, label, root / policy, overrides,
                                        tuple(train.settings), test_settings, test_seeds))
        return agents
    all_test = tuple(get_split("test").seeds)
    seeds = tuple(int(s) for s in trip_pool(PAPER_POOL_SIZE, 0, exclude=all_test))
    for k in paper_settings(2 if quick else PAPER_N_SETTINGS):
        for policy in policies:
            tag = PROTOCOLS[protocol].format(k=k)
            label = f"{AGENT_POLICIES.get(policy, policy.upper())}-{tag}"
            overrides = {"setting": k, "settings": None, "seeds": seeds, "data_regime": "pool"}
            agents.append(ProtocolAgent(protocol, policy, label, root / f"setting{k}" / policy,
                                        overrides, (k,), (k,), test_seeds))
    return agents


def ensure_protocol_agents(opts: ReproOptions, protocol: str) -> list[ProtocolAgent]:
    """Train (or reuse, or continue) every agent of ``protocol`` through :func:`train_agent`;
    the agents."""
    iterations = opts.agent_iterations or opts.fig3_options().resolved()[1]
    fig3_opts = opts.fig3_options()
    agents = protocol_agents(protocol, opts.results_dir, opts.quick, opts.agent_policies)
    for a in agents:
        if not _model_json(a.run).is_file() or json.loads(
                _model_json(a.run).read_text()).get("iterations") != iterations:
            print(f"train {a.label} ({iterations} iterations) -> {a.run}", flush=True)
            train_agent(a.policy, a.run, iterations=iterations, seed=0, resume=True,
                        opts=fig3_opts, **a.overrides)
    return agents


def ensure_protocol_results(opts: ReproOptions, protocol: str) -> pd.DataFrame:
    """Run (or resume) ``protocol``'s agents with the paper's baselines and the tuned constant
    baseline on the protocol's test trips (one runner call per test-settings group, into
    ``<results_dir>/protocol_<protocol>/``); the table, with a ``protocol`` column, also
    written to ``<results_dir>/protocol_<protocol>.csv``."""
    from toolkit.runner import run_comparison

    agents = ensure_protocol_agents(opts, protocol)
    baselines = [*PAPER_BASELINES, best_fixed_spec(opts)]
    groups: dict[tuple[tuple[int, ...], tuple[int, ...]], list[str]] = {}
    for a in agents:
        groups.setdefault((a.test_settings, a.test_seeds), []).append(a.spec)
    frames = [run_comparison(baselines + specs, list(sets), list(seeds),
                             opts.results_dir / f"protocol_{protocol}",
                             env_config=scale(opts.quick, opts.map_kind)["env"],
                             workers=opts.workers,
                             progress=True)
              for (sets, seeds), specs in groups.items()]
    df = pd.concat(frames, ignore_index=True).assign(protocol=protocol)
    atomic_write_text(opts.results_dir / f"protocol_{protocol}.csv", df.to_csv(index=False))
    return df


def print_protocol(df: pd.DataFrame) -> None:
    """Trips, mean reward, wake-up rate and late rate per controller of a protocol table
    (a baseline's row pools every test setting; an agent's, its own)."""
    cols = {"accumulated_reward": "reward", "woke": "wake_rate", "late_rate": "late_rate"}
    have = {k: v for k, v in cols.items() if k in df.columns}
    groups = df.groupby("controller", sort=False)
    table = groups[list(have)].mean().rename(columns=have)
    table.insert(0, "trips", groups.size())
    print(f"protocol {df['protocol'].iloc[0]}:")
    print(table.to_string(float_format=lambda x: f"{x:.3f}"))


# ----------------------------------------------------------------------------------- run all
def _fig3_in_run(opts: ReproOptions) -> list[Path]:
    result = fig3(opts.fig3_options(out=opts.results_dir, reuse=True))
    return [*(Path(p) for p in result["figures"]), opts.results_dir / "fig3_convergence.json"]


def oracle_label() -> str:
    """The bound's controller label in the results (:data:`ORACLE_SPEC`)."""
    from controllers.registry import split_label

    return split_label(ORACLE_SPEC)[0]


def regret(opts: ReproOptions) -> pd.DataFrame:
    """Every controller's regret against the bound on the scale's trips
    (:func:`analysis.regret.regret_table`); written to ``<results_dir>/regret.csv``."""
    from analysis.regret import regret_table

    df = ensure_results(opts)
    table = regret_table(df, oracle_label())
    atomic_write_text(opts.results_dir / "regret.csv", table.to_csv(index=False))
    return table


def fig_regret(opts: ReproOptions) -> list[Path]:
    """Regret against the clairvoyant bound (reward and lateness gaps, paired intervals)."""
    if not opts.oracle:
        raise SystemExit("the regret stage needs the bound: leave --no-oracle out")
    table = regret(opts)
    print(f"regret against the bound, map: {map_name(opts.map_kind)}")
    print(table.to_string(float_format=lambda x: f"{x:.3f}"))
    return [opts.results_dir / "regret.csv",
            *figures.fig_regret(table, opts.figure_stem("fig_regret"))]


#: Figure name → maker, in the order :func:`run` makes them. fig3 trains (or reuses) the
#: agents that then join figures 4–6.
FIGURES: dict[str, Callable[[ReproOptions], list[Path]]] = {
    "fig3": _fig3_in_run,
    "fig4": fig4,
    "fig5": fig5,
    "fig6": fig6,
    "reward": fig_reward,
    "route": fig_route,
    "timeseries": fig_timeseries,
    "regret": fig_regret,
}


#: Stages that only print (they write no file): ``claims`` (the paper's claims from the
#: results table) and ``protocols`` (each non-``generalisation`` protocol's own table).
PRINT_STAGES = ("claims", "protocols")
#: Stages that need the main results table (the comparison runs, or resumes, for them).
RESULTS_STAGES = ("fig4", "fig5", "fig6", "timeseries", "regret", "claims")


def stage_names() -> list[str]:
    """Every stage :func:`run` knows, in the order it runs them."""
    return [*FIGURES, *PRINT_STAGES]


def quick_description() -> str:
    """What ``--quick`` shortens, read from :func:`scale` and :class:`Fig3Options`."""
    sc = scale(True)
    seeds, iterations, _ = Fig3Options(quick=True).resolved()
    km = sc["env"]["route"]["length_m"] / 1000.0
    casadi = "" if OPTIONAL["mpc-casadi"][1] else ", no nonlinear MPC"
    return (f"routes {km:g} km, results on {len(sc['settings'])} test settings × "
            f"{len(sc['seeds'])} seeds ({sc['cloud_trips']} trips in Fig. 4), the constant "
            f"baseline tuned on {sc['tune'].n_trips} trips, PPO agents {iterations} iterations "
            f"× {seeds} seeds{casadi}")


def check_request(names: Sequence[str] | None, protocols: Sequence[str]) -> list[str]:
    """The stages to run (default: all, :func:`stage_names`); ValueError naming unknown
    stages or protocols — checked before any work starts."""
    names = list(names or stage_names())
    unknown = [f for f in names if f not in stage_names()]
    if unknown:
        raise ValueError(f"unknown figure(s) {unknown}; available: {stage_names()}")
    bad = [p for p in protocols if p not in PROTOCOLS]
    if bad:
        raise ValueError(f"unknown protocol(s) {bad}; available: {list(PROTOCOLS)}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"figure(s) {dup} named more than once")
    return names


def run(opts: ReproOptions, names: Sequence[str] | None = None) -> list[Path]:
    """Run the named stages (default: all, :func:`stage_names`) and nothing else; return the
    files written.

    Each figure stage prints the paths it wrote (Fig. 3 prints its own report); the paper's
    claims with their CIs are printed when a stage built the results table (fig4, fig5,
    fig6, timeseries) or ``claims`` is named; ``protocols`` (in the default run) prints each
    of ``opts.protocols`` other than ``generalisation`` (which joins the main table) as its
    own table (:func:`ensure_protocol_results`). ``fig3``, ``reward`` and ``route`` alone run
    no evaluation. Unknown names or protocols: SystemExit before any work.
    """
    global _RUN_RESULTS
    default = not names
    try:
        names = check_request(names, opts.protocols)
        if default and not opts.oracle:  # the default stages without the bound: no regret
            names = [n for n in names if n != "regret"]
    except ValueError as err:
        raise SystemExit(str(err)) from None
    paths: list[Path] = []
    print(f"map: {map_name(opts.map_kind)} (map.kind = {opts.map_kind!r}); results in "
          f"{opts.results_dir}", flush=True)
    _RUN_RESULTS = {}
    _RUN_CLOCK.clear()
    t_run = time.perf_counter()
    try:
        # every agent the stages need, trained up front in opts.workers processes
        jobs = pending_training(opts, names)
        t0 = time.perf_counter()
        train_in_parallel(jobs, opts.workers)
        _RUN_CLOCK[f"training ({len(jobs)} agents)"] = time.perf_counter() - t0
        for name in names:
            if name in PRINT_STAGES:
                continue
            t0, before = time.perf_counter(), _RUN_CLOCK.get("evaluation", 0.0)
            made = FIGURES[name](opts)
            _RUN_CLOCK[name] = (time.perf_counter() - t0
                                - (_RUN_CLOCK.get("evaluation", 0.0) - before))
            if name != "fig3":
                print("\n".join(map(str, made)))
            paths += made
        if any(n in RESULTS_STAGES for n in names):
            print(f"\nmap: {map_name(opts.map_kind)}")
            print_claims(ensure_results(opts))
        if "protocols" in names:
            for protocol in opts.protocols:
                if protocol != "generalisation":
                    print(f"map: {map_name(opts.map_kind)}")
                    print_protocol(ensure_protocol_results(opts, protocol))
                    table = opts.results_dir / f"protocol_{protocol}.csv"
                    print(table)
                    paths.append(table)
        tables = list(_RUN_RESULTS.values())
        paths.append(write_timing(opts, names, time.perf_counter() - t_run, dict(_RUN_CLOCK),
                                  tables[0] if tables else None))
    finally:
        _RUN_RESULTS = None
    return paths


def trip_seconds(df: pd.DataFrame) -> dict[str, float]:
    """Controller → summed wall seconds of its trips in ``df`` (each trip runs on one worker,
    so this is the controller's share of the evaluation's CPU time; resumed trips count the
    time of the run that drove them)."""
    if "wall_s" not in df.columns:
        return {}
    per = df.groupby("controller", sort=False)["wall_s"].sum().sort_values(ascending=False)
    return {str(k): float(v) for k, v in per.items()}


def write_timing(opts: ReproOptions, names: Sequence[str], total_s: float,
                 parts_s: dict[str, float], df: pd.DataFrame | None) -> Path:
    """Write ``<results_dir>/timing.json`` — where the run's wall time went: the total, each
    part (training up front, the evaluation, every stage without the evaluation it
    triggered) and each controller's summed trip seconds — print it, and return its path."""
    per_ctrl = trip_seconds(df) if df is not None else {}
    info = {"stages": list(names), "workers": opts.workers, "quick": opts.quick,
            "map_kind": opts.map_kind,
            "total_wall_s": total_s, "parts_wall_s": parts_s,
            "trip_seconds_per_controller": per_ctrl}
    path = opts.results_dir / "timing.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(info, indent=2))
    print(f"\nwall time {total_s / 60:.1f} min on {opts.workers} worker(s):")
    for part, sec in sorted(parts_s.items(), key=lambda kv: -kv[1]):
        if sec >= 0.05:
            print(f"  {part:<28} {sec / 60:7.1f} min")
    if per_ctrl:
        print("trip seconds per controller (summed over its trips; the workers run in parallel):")
        for ctrl, sec in per_ctrl.items():
            print(f"  {ctrl:<28} {sec / 60:7.1f} min")
    return path
