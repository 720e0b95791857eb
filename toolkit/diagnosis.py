"""Why does the Transformer agent collapse? A seed × setting grid of PPO runs (issue #12).

``sleepcruise diagnose`` trains one network (default: the Transformer) on Fig. 3's set-up
(paper §V-A: traffic setting 0, the pool of 100 trips, 2000 iterations × 20 sections, Adam)
for several seeds under a small one-factor-at-a-time grid of the settings that matter
(:data:`GRID_VARIANTS`: the initial action σ, the learning rate, the entropy bonus),
continues the default runs to a longer schedule, trains the reference network (the LSTM)
under the default, and trains mechanism variants (separate actor and critic extractors; the
Transformer's output features scaled to the LSTM's) over the first ``early_iterations``.
Every agent then drives the same held-out trips (:func:`diagnosis_trips`) and is summarised by
its mean level, wake-up and late rates, accumulated reward and the *raw* Gaussian mean of its
policy before the action is clipped to [−1, 1] (:func:`raw_action_stats`): a mean far outside
[−1, 1] means every sampled action clips to the same level, the absorbing state of a clipped
Gaussian policy.

Layout under ``out``: ``<policy>/<variant>/<schedule>/seed<k>/`` (PPO run folders, each
resumable), ``diagnosis.csv`` (one row per run) and ``figures/fig_diagnosis.{pdf,png}``.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from envs.io import atomic_write_text
from toolkit.repro.options import Fig3Options
from toolkit.repro.training import train_agent

#: variant → TrainConfig fields changed from the paper's set-up (one factor at a time).
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "sigma-narrow": {"log_std_init": -2.5},  # σ ≈ 0.08 (0.4 levels), default −1.5: σ ≈ 0.22
    "lr-3e-5": {"lr": 3e-5},  # paper: 1e-4
    "entropy-0.01": {"ent_coef": 0.01},  # sb3 default 0.0
    # mechanism tests: the critic's value loss no longer trains the actor's features; the
    # Transformer's output features at the LSTM's scale (1/sqrt(d_model), no new parameter)
    "separate-extractors": {"share_features_extractor": False},
    "output-scaled": {"transformer_output_scale": 128 ** -0.5},
}
#: The grid's σ / learning-rate / entropy variants (the paper's schedule, and the default
#: continued to the long one).
GRID_VARIANTS = ("default", "sigma-narrow", "lr-3e-5", "entropy-0.01")
#: The schedule names: ``paper`` = Fig. 3's iterations, ``long`` = the default runs continued,
#: ``early`` = the mechanism variants over the first iterations (where the default collapses).
PAPER, LONG, EARLY = "paper", "long", "early"


@dataclass(frozen=True)
class DiagnosisOptions:
    """The grid: ``policy`` under every variant for ``seeds`` seeds at ``iterations``; the
    default variant continued to ``long_iterations``; ``reference`` (a second network) under
    the default at ``iterations``; ``early_variants`` for ``early_iterations`` only (a
    mechanism test); ``workers`` training / evaluation processes; each agent drives
    ``trip_settings`` × ``trip_seeds`` held-out trips; ``map_kind`` and ``env_config``
    (further overrides): the env of training and evaluation (default: the generated maps of
    Fig. 3's paper-scale agents, where the collapse was seen)."""

    out: Path = Path("results/diagnosis")
    policy: str = "transformer"
    reference: str | None = "lstm"
    seeds: int = 5
    iterations: int = 2000
    long_iterations: int = 4000
    variants: tuple[str, ...] = GRID_VARIANTS
    early_variants: tuple[str, ...] = ("separate-extractors", "output-scaled")
    early_iterations: int = 500
    workers: int = 2
    trip_settings: int = 10
    trip_seeds: int = 3
    env_config: dict[str, Any] | None = None
    map_kind: str = "town07"

    def __post_init__(self) -> None:
        from controllers.ppo.config import POLICIES

        for name, value in (("policy", self.policy), ("reference", self.reference)):
            if value is not None and value not in POLICIES:
                raise ValueError(f"{name} = {value!r}: allowed {list(POLICIES)}")
        if not self.variants:
            raise ValueError("variants: name at least one of " + ", ".join(VARIANTS))
        bad = [v for v in (*self.variants, *self.early_variants) if v not in VARIANTS]
        if bad:
            raise ValueError(f"variants {bad}: allowed {list(VARIANTS)}")
        if self.seeds < 1 or self.iterations < 1:
            raise ValueError(f"seeds = {self.seeds}, iterations = {self.iterations}: "
                             "both must be >= 1")
        if self.long_iterations and self.long_iterations <= self.iterations:
            raise ValueError(f"long_iterations = {self.long_iterations}: must exceed "
                             f"iterations = {self.iterations} (or be 0: no long schedule)")
        if self.early_variants and self.early_iterations < 1:
            raise ValueError(f"early_iterations = {self.early_iterations}: must be >= 1")
        from toolkit.repro.options import check_map

        check_map(self.map_kind)

    @property
    def env(self) -> dict[str, Any]:
        """The env config overrides of training and evaluation: the map, then ``env_config``."""
        return {"map": {"kind": self.map_kind}, **(self.env_config or {})}


@dataclass(frozen=True)
class DiagnosisRun:
    """One PPO run of the grid; ``start_from``: the finished run a ``long`` run continues."""

    policy: str
    variant: str
    schedule: str
    seed: int
    iterations: int
    run: Path
    start_from: Path | None = None
    overrides: tuple[tuple[str, Any], ...] = field(default=())

    @property
    def label(self) -> str:
        return f"{self.policy}/{self.variant}/{self.schedule}/seed{self.seed}"


def run_path(out: Path, policy: str, variant: str, schedule: str, seed: int) -> Path:
    """``<out>/<policy>/<variant>/<schedule>/seed<k>``."""
    return Path(out) / policy / variant / schedule / f"seed{seed}"


def _variant_run(opts: DiagnosisOptions, policy: str, variant: str, schedule: str, seed: int,
                 iterations: int) -> DiagnosisRun:
    """One run of ``variant`` (its :data:`VARIANTS` overrides) in the grid's layout."""
    return DiagnosisRun(policy, variant, schedule, seed, iterations,
                        run_path(opts.out, policy, variant, schedule, seed),
                        overrides=tuple(sorted(VARIANTS[variant].items())))


def grid(opts: DiagnosisOptions) -> list[DiagnosisRun]:
    """Every run of the grid, paper-schedule runs first, seed by seed, the long runs last."""
    runs: list[DiagnosisRun] = []
    for seed in range(opts.seeds):
        runs += [_variant_run(opts, opts.policy, v, PAPER, seed, opts.iterations)
                 for v in opts.variants]
        if opts.reference:
            runs.append(_variant_run(opts, opts.reference, "default", PAPER, seed,
                                     opts.iterations))
    for seed in range(opts.seeds):
        runs += [_variant_run(opts, opts.policy, v, EARLY, seed, opts.early_iterations)
                 for v in opts.early_variants]
    if opts.long_iterations:
        for seed in range(opts.seeds):
            paper = run_path(opts.out, opts.policy, "default", PAPER, seed)
            runs.append(DiagnosisRun(opts.policy, "default", LONG, seed, opts.long_iterations,
                                     run_path(opts.out, opts.policy, "default", LONG, seed),
                                     start_from=paper))
    return runs


def _model_iterations(run: Path) -> int | None:
    import json

    from controllers.ppo.persistence import MODEL_DIR, MODEL_JSON

    meta = run / MODEL_DIR / MODEL_JSON
    return json.loads(meta.read_text()).get("iterations") if meta.is_file() else None


def is_done(r: DiagnosisRun) -> bool:
    """The run folder holds the final model of ``r.iterations`` iterations."""
    return _model_iterations(r.run) == r.iterations


def _train_run(r: DiagnosisRun, env_config: dict[str, Any]) -> Path:
    """Train (or resume) one run in this process, one torch thread. A ``long`` run starts as
    a copy of its finished paper-schedule run and continues it to ``r.iterations``."""
    import torch

    from controllers.ppo.persistence import TRAIN_JSON

    torch.set_num_threads(1)
    if r.start_from is not None and not (r.run / TRAIN_JSON).is_file():
        tmp = r.run.with_name(r.run.name + ".copying")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(r.start_from, tmp)
        tmp.rename(r.run)
    opts = Fig3Options(setting=0, data_regime="pool", lr=1e-4, n_steps=20)
    extra = {**dict(r.overrides), "env_config": env_config}
    train_agent(r.policy, r.run, iterations=r.iterations, seed=r.seed,
                resume=(r.run / TRAIN_JSON).is_file(), opts=opts, progress=False, **extra)
    return r.run


def train_grid(opts: DiagnosisOptions, progress: bool = True,
               runs: Sequence[DiagnosisRun] | None = None) -> list[DiagnosisRun]:
    """Train every unfinished run of ``runs`` (default: the grid, :func:`grid`), in that
    order, in ``opts.workers`` processes (resumable: a finished run is kept, an unfinished one
    continued); a long run waits for its paper run."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from tqdm import tqdm

    runs = list(grid(opts) if runs is None else runs)
    todo = [r for r in runs if not is_done(r)]
    if not todo:
        return runs
    bar = tqdm(total=len(todo), desc="diagnosis runs trained", unit="run", disable=not progress)
    if opts.workers <= 1:  # in this process, in grid order (a long run after its paper run)
        for r in todo:
            _train_run(r, opts.env)
            bar.update(1)
        bar.close()
        return runs
    with ProcessPoolExecutor(max(1, opts.workers), mp_context=mp.get_context("spawn")) as ex:
        pending = list(todo)
        running: dict[Any, DiagnosisRun] = {}
        while pending or running:
            ready = [r for r in pending
                     if r.start_from is None or _model_iterations(r.start_from) == opts.iterations]
            while ready and len(running) < max(1, opts.workers):
                r = ready.pop(0)
                pending.remove(r)
                running[ex.submit(_train_run, r, opts.env)] = r
            if not running:
                raise RuntimeError(f"runs {[r.label for r in pending]} wait for paper-schedule "
                                   "runs that are not in the grid")
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in done:
                fut.result()
                bar.update(1)
                bar.set_postfix_str(running.pop(fut).label)
    bar.close()
    return runs


# ------------------------------------------------------------------------------ evaluation
def diagnosis_trips(opts: DiagnosisOptions) -> tuple[list[int], list[int]]:
    """The held-out trips every agent drives: the protocol's ``test`` split, its first
    ``trip_settings`` settings × first ``trip_seeds`` seeds (the main table's trips)."""
    from toolkit.protocol import get_split

    test = get_split("test")
    return list(test.settings[:opts.trip_settings]), list(test.seeds[:opts.trip_seeds])


def _spec(r: DiagnosisRun) -> str:
    from controllers.ppo.persistence import MODEL_DIR

    label = f"{r.policy}-{r.variant}-{r.schedule}-s{r.seed}"
    return f"{label}=ppo-{r.policy}:{r.run / MODEL_DIR}"


def raw_action_stats(ctrl: Any, settings: Sequence[int], seed: int,
                     env_config: dict[str, Any] | None = None) -> dict[str, float]:
    """The policy's Gaussian mean μ (normalised action units, *before* the clip to [−1, 1]
    that maps it to a level 5 + 5·a) and σ over every decision of one trip per setting.

    ``policy_level_mean``: the mean over the decisions of the level the policy chooses,
    5 + 5·clip(μ, −1, 1) (its deterministic action); ``clipped_share``: the share of
    decisions where μ lies more than 3σ outside [−1, 1], so that > 99.8 % of sampled actions
    clip to the same boundary level — the policy gets the same trip whatever it samples, and
    PPO's gradient on μ carries no reward signal.
    ``ctrl``: a continuous-action :class:`controllers.ppo.agent.PPOController`."""
    import torch

    from controllers.episode import run_episode
    from envs.config import make_env_config
    from envs.gym.env import SleepCruiseEnv

    policy = ctrl.model.policy
    means: list[float] = []
    sigmas: list[float] = []
    inner_act = ctrl.act

    def act(observation: np.ndarray, info: dict[str, Any]) -> float:
        obs, _ = policy.obs_to_tensor(np.asarray(observation, dtype=np.float32))
        with torch.no_grad():
            dist = policy.get_distribution(obs).distribution
        means.append(float(dist.mean.reshape(-1)[0]))
        sigmas.append(float(dist.stddev.reshape(-1)[0]))
        return inner_act(observation, info)

    ctrl.act = act  # type: ignore[method-assign]  (this instance only)
    for setting in settings:
        cfg = make_env_config(env_config, traffic__setting_index=int(setting))
        run_episode(ctrl, SleepCruiseEnv(config=cfg), seed=int(seed))
    mu, sd = np.asarray(means), np.asarray(sigmas)
    outside = np.maximum(mu - 1.0, -1.0 - mu)
    return {"policy_level_mean": float(np.mean(5.0 + 5.0 * np.clip(mu, -1.0, 1.0))),
            "raw_mean_median": float(np.median(mu)), "raw_mean_min": float(mu.min()),
            "raw_mean_max": float(mu.max()), "sigma_mean": float(sd.mean()),
            "clipped_share": float(np.mean(outside > 3.0 * sd))}


def collapse_iteration(rewards: pd.DataFrame, raw_mean: float) -> int | None:
    """The iteration from which a collapsed run's training episodes all drove its boundary
    level, read from its reward log (``rewards.csv``): below the clip (level 0) the first
    iteration after its last wake-up; above it (level 10) the first from which every episode
    woke the infant. None if that iteration is the run's last (no evidence of a collapse)."""
    eps = rewards[rewards["episodes"] > 0]
    if raw_mean < 0.0:
        woke = eps[eps["wake_rate"] > 0.0]
        start = int(woke["iteration"].max()) + 1 if len(woke) else 1
    else:
        calm = eps[eps["wake_rate"] < 1.0]
        start = int(calm["iteration"].max()) + 1 if len(calm) else 1
    return start if start < int(rewards["iteration"].max()) else None


def untrained_feature_scale(policy: str, env_config: dict[str, Any], setting: int,
                            trip_seed: int, level: float = 2.0, seed: int = 0
                            ) -> dict[str, float]:
    """What an untrained ``policy`` network's action head reads: the mean |f|₁ and |f|₂ of its
    extractor's features over the observations of one trip driven at ``level`` (network
    seed ``seed``; eval mode). The Transformer's end in a LayerNorm, so |f|₂ ≈ √d_model."""
    import torch

    from controllers.ppo.config import make_train_config
    from controllers.ppo.persistence import build_model
    from envs.config import make_env_config
    from envs.gym.env import SleepCruiseEnv

    env = SleepCruiseEnv(config=make_env_config(env_config, traffic__setting_index=setting))
    obs, _ = env.reset(seed=trip_seed)
    observations, done = [obs], False
    while not done:
        obs, _, terminated, truncated, _ = env.step(np.array([level], dtype=np.float32))
        done = terminated or truncated
        if not done:
            observations.append(obs)
    policy_net = build_model(make_train_config(policy, seed=seed)).policy
    policy_net.set_training_mode(False)
    with torch.no_grad():
        f = policy_net.extract_features(torch.as_tensor(np.asarray(observations)),
                                        policy_net.features_extractor)
    return {"l1": float(f.abs().sum(1).mean()), "l2": float(f.norm(dim=1).mean()),
            "decisions": len(observations)}


DIAGNOSIS_CSV = "diagnosis.csv"
#: ``<out>/feature_scale.json``: :func:`untrained_feature_scale` of the diagnosed networks.
FEATURE_SCALE_JSON = "feature_scale.json"
#: Per run: :func:`raw_action_stats` with the model and trips it was measured on.
RAW_STATS_JSON = "raw_action_stats.json"


def _cached_raw_stats(r: DiagnosisRun, settings: Sequence[int], seed: int,
                      env: dict[str, Any]) -> dict[str, float]:
    """:func:`raw_action_stats` of run ``r``, from ``<run>/raw_action_stats.json`` when it
    was measured on the same model (iterations), trips and env; else measured and stored."""
    import json

    from controllers.registry import make

    key = {"version": 2, "iterations": r.iterations, "settings": [int(k) for k in settings],
           "seed": int(seed), "env": env}
    path = r.run / RAW_STATS_JSON
    if path.is_file():
        stored = json.loads(path.read_text())
        if stored.get("key") == key:
            return stored["stats"]
    stats = raw_action_stats(make(_spec(r)), settings, seed, env)
    atomic_write_text(path, json.dumps({"key": key, "stats": stats}, indent=1))
    return stats


def evaluate_grid(opts: DiagnosisOptions, progress: bool = True) -> pd.DataFrame:
    """Every finished run on the held-out trips (the runner: resumable, ``<out>/eval``) plus
    :func:`raw_action_stats`; one row per run, written to ``<out>/diagnosis.csv``."""
    from controllers.ppo.callbacks import REWARDS_CSV
    from toolkit.runner import run_comparison

    runs = [r for r in grid(opts) if is_done(r)]
    if not runs:
        raise ValueError(f"no finished run under {opts.out}: train the grid first")
    settings, seeds = diagnosis_trips(opts)
    df = run_comparison([_spec(r) for r in runs], settings, seeds, Path(opts.out) / "eval",
                        env_config=opts.env, workers=opts.workers, progress=progress)
    per_run = df.groupby("controller", sort=False)
    rows = []
    for r in runs:
        trips = per_run.get_group(_spec(r).split("=", 1)[0])
        rows.append({
            "policy": r.policy, "variant": r.variant, "schedule": r.schedule, "seed": r.seed,
            "iterations": r.iterations, "trips": len(trips),
            "mean_level": float(trips["mean_level"].mean()),
            "wake_rate": float(trips["woke"].mean()),
            "late_rate": float(trips["late_rate"].mean()),
            "reward": float(trips["accumulated_reward"].mean()),
            **_cached_raw_stats(r, settings, seeds[0], opts.env),
        })
    table = pd.DataFrame(rows)
    table["collapsed"] = table["clipped_share"] > 0.99
    table["collapse_iteration"] = [
        collapse_iteration(pd.read_csv(r.run / REWARDS_CSV), mu) if done else None
        for r, mu, done in zip(runs, table["raw_mean_median"], table["collapsed"], strict=True)]
    atomic_write_text(Path(opts.out) / DIAGNOSIS_CSV, table.to_csv(index=False))
    import json

    scale = {p: untrained_feature_scale(p, opts.env, settings[0], seeds[0])
             for p in dict.fromkeys([opts.policy, opts.reference]) if p}
    atomic_write_text(Path(opts.out) / FEATURE_SCALE_JSON, json.dumps(scale, indent=1))
    return table


def summary(table: pd.DataFrame) -> pd.DataFrame:
    """Per (policy, variant, schedule): seeds, collapsed seeds and the means over seeds."""
    keys = ["policy", "variant", "schedule"]
    g = table.groupby(keys, sort=False)
    out = g[["policy_level_mean", "mean_level", "wake_rate", "late_rate", "reward"]].mean()
    out.insert(0, "collapsed", g["collapsed"].sum().astype(int))
    out.insert(0, "seeds", g.size())
    out["raw_mean_median"] = g["raw_mean_median"].median()
    if "collapse_iteration" in table:
        out["collapsed_by_iteration"] = g["collapse_iteration"].max()
    return out.reset_index()


def run_diagnosis(opts: DiagnosisOptions, stages: Sequence[str] = ("train", "evaluate",
                                                                   "figure")) -> list[Path]:
    """Train the grid, evaluate it, draw ``figures/fig_diagnosis``; the files written.
    Stages: ``train`` (:func:`train_grid`), ``evaluate`` (:func:`evaluate_grid`) and
    ``figure`` (from ``diagnosis.csv``)."""
    from analysis.figures import fig_diagnosis

    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise ValueError(f"stages {bad}: allowed {list(STAGES)}")
    out = Path(opts.out)
    paths: list[Path] = []
    if "train" in stages:
        train_grid(opts)
    if "evaluate" in stages:
        evaluate_grid(opts)
        paths.append(out / DIAGNOSIS_CSV)
    if "figure" in stages:
        csv = out / DIAGNOSIS_CSV
        if not csv.is_file():
            raise ValueError(f"{csv} does not exist: run the evaluate stage first")
        (out / "figures").mkdir(parents=True, exist_ok=True)
        paths += fig_diagnosis(pd.read_csv(csv), out / "figures" / "fig_diagnosis")
    return paths


#: The stages of :func:`run_diagnosis`, in order.
STAGES = ("train", "evaluate", "figure")
