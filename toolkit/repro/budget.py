"""The equal-budget verdict, ``sleepcruise repro budget`` (docs/tuning.md): RL and MPC
compared after the same tuning effort, on the held-out trips.

1. **Tune** each family of :data:`~toolkit.repro.options.BUDGET_FAMILIES` with the same
   CPU-hour budget (:func:`toolkit.tuning.tune`: trials scored on the validation split only,
   PPO trials trained on the ``train`` split; studies in ``<results>/budget/<family>/``,
   resumed when run again), in ``workers`` processes.
2. **Winners**: a PPO family's best trial retrained from scratch with training seeds 0, 1, 2
   as one population (:func:`toolkit.tuning.final.retrain_seeds`, in
   ``<family>/winner/trial<n>/``); an MPC's or ``actn``'s winner is its spec (``actn``'s the
   constant level, ``BestFixed<k>``).
3. **RL over MPC**: an LSTM agent choosing the tuned ``mpc-osqp``'s level per section (the
   winner's weights and horizon in the agent's low-level seat), PPO at the paper's
   defaults and schedule (quick: tiny), the same seeds, in ``lstm-over-osqp/trial<n>/``.
4. **Drive** every row on the scale's held-out ``test`` trips (the main table's,
   :func:`~toolkit.repro.options.scale`) with :func:`toolkit.runner.run_comparison`
   (resumable, ``<results>/budget/comparison/``), with the main run's untuned agents found
   on disk and the clairvoyant bound (unless ``--no-oracle``) for the regrets; at the
   paper's scale, an agent not on disk and the bound come from the main run's shipped
   results bundle instead (:func:`stored_rows`: its records on the same trips, under the
   same env config id), and so does a tuned MPC or constant that is a controller the bundle
   drove (:func:`stored_equivalents`: a winner that is the defaults).
5. **Verdict** (:mod:`analysis.budget_verdict`): one row per controller, one line per
   pair "RL vs MPC at equal budget", written atomically with the tuning curves
   (:mod:`~toolkit.repro.budget_curves`), a manifest (``budget.json``: set-up, seeds,
   budget, spent CPU, winners, package versions) and a results bundle.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pandas as pd

from analysis import budget_verdict
from analysis.labels import seed_label
from envs.io import atomic_write_text
from toolkit.repro import budget_curves, options, training
from toolkit.repro.budget_rows import (
    ROLE_BOUND,
    ROLE_FIXED,
    ROLE_MPC,
    ROLE_ORDER,
    ROLE_OVER_MPC,
    ROLE_RL,
    Row,
    bound_rows,
    reference_rows,
    stored_equivalents,
    stored_rows,
)
from toolkit.repro.options import ReproOptions

#: Row label of each family's winner (``actn``: ``BestFixed<k>-tuned``, its level in it).
FAMILY_LABELS = {"ppo-lstm": "LSTM-tuned", "ppo-transformer": "TF-tuned",
                 "mpc-osqp": "OSQP-tuned", "mpc-casadi": "CasADi-tuned"}
#: The MPC family whose winner seats the RL-over-MPC agent, and that agent's row label.
OVER_MPC_SEAT = "mpc-osqp"
OVER_MPC_LABEL = "LSTM-over-OSQP"
#: Files the stage writes in its folder.
VERDICT_TXT = "verdict.txt"
ROWS_CSV = "verdict_rows.csv"
PAIRS_CSV = "verdict_pairs.csv"
CURVES_CSV = "tuning_curves.csv"
CURVES_PNG = "fig_tuning_curves.png"
MANIFEST_JSON = "budget.json"
TRAIN_CPU_JSON = "train_cpu.json"
#: Seconds between two writes of a running training's CPU seconds (:func:`cpu_ledger`).
LEDGER_EVERY_S = 60.0
#: Wall seconds between two progress lines of a training in a worker process (no bar there).
PROGRESS_EVERY_S = 600.0


def stage_dir(opts: ReproOptions) -> Path:
    """``<results_dir>/budget``: the stage's studies, agents, comparison and outputs."""
    return opts.results_dir / "budget"


# ------------------------------------------------------------------------------ tuning
@dataclass(frozen=True)
class TuneJob:
    """One family's study: :func:`toolkit.tuning.tune`'s arguments."""

    family: str
    out: Path
    budget_cpu_h: float
    trials: int
    validation: int | None
    seed: int
    options: tuple[tuple[str, Any], ...]
    space: tuple[str, ...]
    env: dict[str, Any]
    progress: bool = True


def tune_jobs(opts: ReproOptions) -> list[TuneJob]:
    """The studies of the stage, one per family, all with the same budget, trips and seed;
    the PPO families get the scale's schedule (:class:`~toolkit.repro.options.BudgetScale`)."""
    b = opts.budget
    env = options.scale(opts.quick, opts.map_kind)["env"]
    return [TuneJob(family=f, out=stage_dir(opts) / f, budget_cpu_h=b.budget_cpu_h,
                    trials=b.trials, validation=b.validation_trips, seed=b.seed,
                    options=b.ppo_options if f.startswith("ppo-") else (),
                    space=b.ppo_space if f.startswith("ppo-") else (), env=env)
            for f in b.families]


def check_jobs(jobs: Sequence[TuneJob]) -> None:
    """Every study's input checked before any work (:func:`toolkit.tuning.study.prepare`):
    ValueError of one line."""
    from toolkit.tuning.study import prepare

    for j in jobs:
        prepare(j.family, space=j.space, options=dict(j.options), trials=j.trials,
                budget_cpu_h=j.budget_cpu_h, validation=j.validation, seed=j.seed)


def warm_up(family: str) -> None:
    """Import what ``family``'s trials need and build its controller once, before its study:
    a trial's CPU time counts from its start, and loading torch (PPO) or the solvers is no
    tuning effort. Drives no trip."""
    import importlib

    importlib.import_module("toolkit.runner")
    if family.startswith("ppo-"):
        import torch

        torch.set_num_threads(1)
        importlib.import_module("controllers.ppo.fast_ppo")
        importlib.import_module("controllers.ppo.training_env")
    else:
        from controllers.registry import make

        make("actn:5" if family == "actn" else f"{family}:level=5")


def run_tune_job(job: TuneJob) -> dict[str, Any]:
    """Run (or resume) one study, after :func:`warm_up`; what it did: ``family``,
    ``stopped``, ``cpu_s`` (every trial's, all processes, all runs), ``states`` (trials per
    state) and ``best`` (its ``best.json`` record; None without a complete trial)."""
    from toolkit.tuning import tune
    from toolkit.tuning.budget import spent_cpu_s

    warm_up(job.family)
    r = tune(job.family, job.out, trials=job.trials, budget_cpu_h=job.budget_cpu_h,
             validation=job.validation, seed=job.seed, options=dict(job.options),
             space=job.space, env_config=job.env, progress=job.progress,
             log_trials=not job.progress)
    states: dict[str, int] = {}
    for t in r.study.get_trials(deepcopy=False):
        states[t.state.name] = states.get(t.state.name, 0) + 1
    best = r.files.get("best")
    return {"family": job.family, "stopped": r.stopped, "cpu_s": spent_cpu_s(r.study),
            "states": states, "best": json.loads(best.read_text()) if best else None}


#: The thread pools of the numerical libraries, one thread each in the stage's worker
#: processes: their idle threads spin, and on shared cores a trial then burnt several times
#: its CPU time (measured: a quick PPO trial 43 s instead of 5 s with two processes).
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                     "MKL_NUM_THREADS": "1"}


def _in_processes(fn: Any, jobs: Sequence[Any], workers: int) -> list[Any]:
    """``fn`` of every job, in order: here when ``workers`` ≤ 1 or one job, else in that many
    spawned processes, a fresh one per job (so every family starts alike: none finds
    another's compiled code or caches loaded), each with one thread per numerical library
    (:data:`SINGLE_THREAD_ENV`: the processes are the parallelism)."""
    if workers <= 1 or len(jobs) <= 1:
        return [fn(j) for j in jobs]
    import multiprocessing as mp
    import os
    from concurrent.futures import ProcessPoolExecutor

    saved = {k: os.environ.get(k) for k in SINGLE_THREAD_ENV}
    os.environ.update(SINGLE_THREAD_ENV)  # inherited by the spawned processes
    try:
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn"),
                                 max_tasks_per_child=1) as ex:
            return list(ex.map(fn, jobs))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def tune_families(opts: ReproOptions) -> dict[str, dict[str, Any]]:
    """Every family's study run (or resumed) to the budget in ``opts.workers`` processes;
    family → :func:`run_tune_job`'s record, each printed in one line."""
    jobs = tune_jobs(opts)
    if opts.workers > 1 and len(jobs) > 1:
        jobs = [replace(j, progress=False) for j in jobs]
        print(f"tuning {len(jobs)} families in {min(opts.workers, len(jobs))} processes: "
              f"{', '.join(j.family for j in jobs)}", flush=True)
    done = _in_processes(run_tune_job, jobs, opts.workers)
    for rec in done:
        best = rec["best"]
        tail = (f"best trial {best['trial']}: {best['value']:.4f} ({best['spec']})" if best
                else "no trial completed within the budget")
        print(f"tune {rec['family']}: {rec['stopped']}; {rec['cpu_s'] / 3600:.4f} CPU h; {tail}",
              flush=True)
    return {rec["family"]: rec for rec in done}


# ------------------------------------------------------------------------------ winners
@dataclass(frozen=True)
class TrainUnit:
    """One population to train (or resume): a PPO winner's seeds (``best``: its record), or
    one seed of the RL-over-MPC agent (``configs``: its TrainConfig JSON, a single run in
    ``out``: over an MPC the env's steps are the cost, which a population cannot batch, so
    the seeds train in parallel processes instead). ``row``: the table row it trains for
    (default ``label``)."""

    label: str
    out: Path
    seeds: tuple[int, ...]
    env: dict[str, Any]
    best: dict[str, Any] | None = None
    configs: tuple[str, ...] = ()
    progress: bool = True
    row: str = ""


def mpc_seat(spec: str) -> str:
    """The low-level seat of an MPC winner's spec: its options without ``level`` (the agent
    chooses the level, :func:`controllers.ppo.low_level.check_low_level`)."""
    from controllers.specs import parse_spec

    name, _, opts = parse_spec(spec)
    opts.pop("level", None)
    return f"{name}:{','.join(f'{k}={v}' for k, v in opts.items())}" if opts else name


#: iterations between the over-MPC agent's checkpoints: an iteration costs 6–9 CPU s (Town07,
#: measured), so a killed sitting loses at most ~4 CPU min a seed; a checkpoint is a 3 MB
#: zip (an execution field: changing it keeps a run resumable)
OVER_MPC_CHECKPOINT_EVERY = 25


def over_mpc_configs(opts: ReproOptions, seat: str) -> list[Any]:
    """The RL-over-MPC agent's TrainConfig per training seed: an LSTM with the paper's PPO
    defaults (not tuned: a trial over the MPC costs ~17 × one over the autopilot) over
    ``seat``, trained on the ``train`` split's pool as the tuned PPO families are, at the
    scale's schedule."""
    from controllers.ppo.config import make_train_config
    from toolkit.tuning.trips import train_trips

    b = opts.budget
    settings, seeds = train_trips()
    return [make_train_config(
        "lstm", iterations=b.over_mpc_iterations, n_steps=b.over_mpc_n_steps,
        settings=list(settings), seeds=list(seeds), data_regime="pool", seed=k,
        env_config=options.scale(opts.quick, opts.map_kind)["env"], low_level=seat,
        checkpoint_every=OVER_MPC_CHECKPOINT_EVERY, keep_checkpoints=1,
        num_threads=1) for k in range(b.seeds)]


def plan_rows(opts: ReproOptions, tuned: dict[str, dict[str, Any]]
              ) -> tuple[list[Row], list[TrainUnit]]:
    """The rows of the tuned families and the RL-over-MPC agent, and the populations to
    train for them. A family without a complete trial has no row."""
    b = opts.budget
    seeds = tuple(range(b.seeds))
    env = options.scale(opts.quick, opts.map_kind)["env"]
    rows: list[Row] = []
    units: list[TrainUnit] = []
    for family in b.families:
        best = tuned[family]["best"]
        if best is None:
            continue
        if family.startswith("ppo-"):
            out = stage_dir(opts) / family / "winner" / f"trial{int(best['trial']):05d}"
            label = FAMILY_LABELS[family]
            units.append(TrainUnit(label, out, seeds, env, best=best))
            rows.append(Row(label, ROLE_RL, family, tuple(
                f"{seed_label(label, k)}={family}:{(out / f'seed{k}').resolve()}"
                for k in seeds)))
        elif family == "actn":
            label = f"BestFixed{int(best['params']['level'])}-tuned"
            rows.append(Row(label, ROLE_FIXED, family, (f"{label}={best['spec']}",)))
        else:
            label = FAMILY_LABELS[family]
            rows.append(Row(label, ROLE_MPC, family, (f"{label}={best['spec']}",)))
    seat_best = tuned.get(OVER_MPC_SEAT, {}).get("best")
    if seat_best is not None:
        seat = mpc_seat(seat_best["spec"])
        out = stage_dir(opts) / "lstm-over-osqp" / f"trial{int(seat_best['trial']):05d}"
        configs = over_mpc_configs(opts, seat)
        units += [TrainUnit(seed_label(OVER_MPC_LABEL, k), out / f"seed{k}", (k,), env,
                            configs=(c.model_dump_json(),), row=OVER_MPC_LABEL)
                  for k, c in zip(seeds, configs, strict=True)]
        rows.insert(sum(r.role == ROLE_RL for r in rows), Row(
            OVER_MPC_LABEL, ROLE_OVER_MPC, f"ppo-lstm over {OVER_MPC_SEAT}", tuple(
                f"{seed_label(OVER_MPC_LABEL, k)}=ppo-lstm:path={(out / f'seed{k}').resolve()},"
                f"low_level={seat}" for k in seeds)))
    return rows, units


def run_train_unit(unit: TrainUnit) -> dict[str, Any]:
    """Train (or resume) one population; ``label``, ``out`` and ``cpu_s``: its training's CPU
    seconds, summed over the runs that trained it and kept in ``<out>/train_cpu.json``
    (:func:`cpu_ledger`: rewritten while it trains, so a killed sitting's CPU is counted),
    which marks it done (a finished population is not opened again)."""
    path = unit.out / TRAIN_CPU_JSON
    stored = json.loads(path.read_text()) if path.is_file() else {}
    if stored.get("done"):
        return {"label": unit.label, "out": str(unit.out), "cpu_s": float(stored["cpu_s"])}
    import torch

    torch.set_num_threads(1)
    report = None if unit.progress else _progress_line(unit)
    with cpu_ledger(path, float(stored.get("cpu_s", 0.0)), on_write=report) as spent:
        if unit.best is not None:
            from toolkit.tuning.final import retrain_seeds

            retrain_seeds(unit.best, unit.env, unit.seeds, unit.out, progress=unit.progress)
        else:
            from controllers.ppo.config import TrainConfig

            (config,) = unit.configs
            training.ppo_train().train(TrainConfig.model_validate_json(config), unit.out,
                                       resume=True, progress=unit.progress)
    total = spent()
    atomic_write_text(path, json.dumps({"cpu_s": total, "done": True}))
    if not unit.progress:  # a worker without a bar: one line when done
        print(f"trained {unit.label}: {total / 3600:.3f} CPU h -> {unit.out}", flush=True)
    return {"label": unit.label, "out": str(unit.out), "cpu_s": total}


def iterations_done(out: Path) -> int:
    """PPO iterations finished in the run folder ``out`` (its ``rewards.csv`` rows), or for a
    population the fewest of its members' (``out/<member>/rewards.csv``); 0 before any."""
    from controllers.ppo.callbacks import REWARDS_CSV

    files = [out / REWARDS_CSV] if (out / REWARDS_CSV).is_file() else sorted(
        out.glob(f"*/{REWARDS_CSV}"))
    counts = []
    for f in files:
        with f.open() as fh:
            counts.append(max(sum(1 for _ in fh) - 1, 0))
    return min(counts, default=0)


def _progress_line(unit: TrainUnit, every_s: float = PROGRESS_EVERY_S
                   ) -> Callable[[float], None]:
    """A ledger callback printing, at most every ``every_s`` wall seconds, one line of a
    unit's progress (iterations done, CPU hours so far): a worker's training has no bar."""
    last = [time.perf_counter()]

    def line(spent_s: float) -> None:
        if time.perf_counter() - last[0] >= every_s:
            last[0] = time.perf_counter()
            print(f"train {unit.label}: {iterations_done(unit.out)} iterations, "
                  f"{spent_s / 3600:.2f} CPU h so far", flush=True)

    return line


@contextmanager
def cpu_ledger(path: Path, base_s: float, every_s: float = LEDGER_EVERY_S,
               on_write: Callable[[float], None] | None = None
               ) -> Iterator[Callable[[], float]]:
    """While the block runs, ``path`` holds ``{"cpu_s": base_s + this process's CPU seconds
    since the block began, "done": false}``, rewritten every ``every_s`` seconds (``on_write``,
    if given, then gets the sum) and once more when the block ends, so a training killed
    midway keeps what it spent; yields the function that reads that sum."""
    import threading

    from toolkit.tuning.budget import cpu_clock

    t0 = cpu_clock()
    stop = threading.Event()

    def spent() -> float:
        return base_s + cpu_clock() - t0

    def write() -> None:
        atomic_write_text(path, json.dumps({"cpu_s": spent(), "done": False}))

    def loop() -> None:
        while not stop.wait(every_s):
            write()
            if on_write is not None:
                on_write(spent())

    path.parent.mkdir(parents=True, exist_ok=True)
    thread = threading.Thread(target=loop, name="cpu-ledger", daemon=True)
    thread.start()
    try:
        yield spent
    finally:
        stop.set()
        thread.join()
        write()


def train_units(units: Sequence[TrainUnit], workers: int) -> dict[str, dict[str, Any]]:
    """Every population trained (or resumed) in ``workers`` processes, the longest first (the
    RL-over-MPC seeds, hours each, before the PPO winners' populations, so the short ones
    fill the cores at the end); label → record, in the units' order."""
    if not units:
        return {}
    order = sorted(range(len(units)), key=lambda i: not units[i].configs)  # stable
    if workers > 1 and len(units) > 1:
        units = [replace(u, progress=False) for u in units]
        names = ", ".join(f"{units[i].label} (seed{'s' if len(units[i].seeds) > 1 else ''} "
                          f"{', '.join(map(str, units[i].seeds))})" for i in order)
        print(f"training {len(units)} units in {min(workers, len(units))} processes, the "
              f"longest first: {names}", flush=True)
    else:
        for i in order:
            print(f"train {units[i].label} (seeds {', '.join(map(str, units[i].seeds))}) -> "
                  f"{units[i].out}", flush=True)
    done = dict(zip(order, _in_processes(run_train_unit, [units[i] for i in order], workers),
                    strict=True))
    rows: dict[str, dict[str, Any]] = {}
    for i, unit in enumerate(units):
        rec = done[i]
        row = unit.row or unit.label  # a row trained as one run per seed sums their CPU
        if row in rows:
            rows[row]["cpu_s"] += rec["cpu_s"]
        else:
            rows[row] = {**rec, "label": row, "out": str(Path(rec["out"]).parent)
                         if unit.row else rec["out"]}
    return rows


# ------------------------------------------------------------------------------ comparison
def compare(opts: ReproOptions, rows: Sequence[Row]) -> pd.DataFrame:
    """Every driven row's specs (not those taken from a bundle) on the scale's held-out
    ``test`` trips (resumable): the per-trip table (:func:`toolkit.runner.run_comparison`)."""
    from toolkit.runner import run_comparison

    scaled = options.scale(opts.quick, opts.map_kind)
    specs = [s for r in rows if not r.bundle for s in r.specs]
    if not specs:  # every row taken from the main run's bundle
        return pd.DataFrame()
    return run_comparison(specs, scaled["settings"], scaled["seeds"],
                          stage_dir(opts) / "comparison", env_config=scaled["env"],
                          workers=opts.workers, progress=True)


# ------------------------------------------------------------------------------ outputs
def trial_counts(states: dict[str, int]) -> str:
    """A study's trials per state as text: ``"3 complete, 1 pruned"``."""
    return ", ".join(f"{n} {state.lower()}" for state, n in sorted(states.items()))


def caption(opts: ReproOptions, tuned: dict[str, dict[str, Any]],
            trained: dict[str, dict[str, Any]], rows: Sequence[Row]) -> str:
    """What the table is: the budget per family and what each family spent, the retraining,
    the RL-over-MPC agent, the trips."""
    b = opts.budget
    scaled = options.scale(opts.quick, opts.map_kind)
    n_val = b.validation_trips
    val = (f"{n_val} validation trip{'s' if n_val != 1 else ''}" if n_val
           else "the whole validation split")
    spent = []
    for family in b.families:
        rec = tuned[family]
        states = trial_counts(rec["states"])
        note = ("; no complete trial, no row" if rec["best"] is None else
                "; the winner is the defaults" if rec["best"].get("default") else "")
        spent.append(f"{family} {rec['cpu_s'] / 3600:.4f} ({states}{note})")
    lines = [f"Equal budget: {b.budget_cpu_h:g} CPU h of tuning per family (every trial's CPU "
             f"time, PPO's training included; trials scored on {val}, seed {b.seed}; the test "
             "split never driven while tuning; each study's first trial is the family's "
             "defaults: PPO's paper hyper-parameters, the MPC at level 5).",
             "CPU h spent tuning: " + "; ".join(spent) + "."]
    retrain = [f"{label} {rec['cpu_s'] / 3600:.4f}" for label, rec in trained.items()]
    if retrain:
        lines.append(f"Learned rows trained from scratch with training seeds "
                     f"{', '.join(map(str, range(b.seeds)))} after tuning (outside the "
                     f"budget), CPU h: {'; '.join(retrain)}.")
    if any(r.role == ROLE_OVER_MPC for r in rows):
        lines.append(f"{OVER_MPC_LABEL}: an LSTM choosing the tuned {OVER_MPC_SEAT}'s level per "
                     f"section (its weights and horizon in the seat), PPO at the paper's "
                     f"defaults, {b.over_mpc_iterations} iterations × {b.over_mpc_n_steps} "
                     "sections; no search of its own.")
    bundles = sorted({Path(r.bundle).name for r in rows if r.bundle})
    if bundles:
        taken = ", ".join(r.label + (f" (its records of {', '.join(r.bundle_labels)}: the same "
                                     "controller)" if r.bundle_labels else "")
                          for r in rows if r.bundle)
        lines.append(f"Taken from the main run's results bundle {', '.join(bundles)} (its "
                     f"per-trip records on these same trips, the same env config id), not "
                     f"driven again: {taken}.")
    lines.append(f"Held-out test trips: {len(scaled['settings'])} settings × "
                 f"{len(scaled['seeds'])} seeds, map {options.map_name(opts.map_kind)}"
                 f"{', 1.5 km routes (quick)' if opts.quick else ''}; '*': pooled over "
                 "training seeds (intervals resample them as a third factor).")
    return "\n".join(lines)


def tuning_summary(opts: ReproOptions, tuned: dict[str, dict[str, Any]]
                   ) -> list[dict[str, Any]]:
    """Each family's study, compact, for the bundle (the report's ``budget-tuning`` table):
    its budget and the CPU h it spent, its trials per state, and its winner (trial, whether it
    is the defaults, validation return, parameters); in the stage's family order."""
    out = []
    for family in opts.budget.families:
        rec = tuned[family]
        best = rec["best"]
        out.append({"family": family, "budget_cpu_h": opts.budget.budget_cpu_h,
                    "spent_cpu_h": rec["cpu_s"] / 3600, "stopped": rec["stopped"],
                    "trials": dict(rec["states"]),
                    "winner": None if best is None else {
                        "trial": best.get("trial"), "default": bool(best.get("default")),
                        "value": best.get("value"),
                        # name-value pairs: a manifest's keys are sorted, the space's order kept
                        "params": [[k, v] for k, v in best.get("params", {}).items()]}})
    return out


def write_outputs(opts: ReproOptions, tuned: dict[str, dict[str, Any]],
                  trained: dict[str, dict[str, Any]], rows: Sequence[Row],
                  df: pd.DataFrame, parts_s: dict[str, float]) -> list[Path]:
    """The verdict table (printed, ``verdict.txt``, rows and pairs as CSV), the tuning curves
    (CSV and PNG), the manifest ``budget.json`` and the results bundle; the paths."""
    from toolkit.tuning.outputs import versions

    d = stage_dir(opts)
    b = opts.budget
    roles = {r.label: r.role for r in sorted(rows, key=lambda r: ROLE_ORDER.index(r.role))}
    oracle = next((r.label for r in rows if r.role == ROLE_BOUND), None)
    table = budget_verdict.row_table(df, roles, oracle)
    rl = [r.label for r in rows if r.role in (ROLE_RL, ROLE_OVER_MPC)]
    mpc = [r.label for r in rows if r.role == ROLE_MPC]
    tests = budget_verdict.pair_tests(df, budget_verdict.verdict_pairs(rl, mpc))
    text = "\n".join([
        f"equal-budget verdict, map: {options.map_name(opts.map_kind)} "
        f"({'quick run' if opts.quick else 'paper scale'})",
        budget_verdict.format_rows(table), "", budget_verdict.format_pairs(tests), "",
        caption(opts, tuned, trained, rows)])
    print("\n" + text, flush=True)
    paths = [d / VERDICT_TXT, d / ROWS_CSV, d / PAIRS_CSV]
    atomic_write_text(paths[0], text + "\n")
    atomic_write_text(paths[1], table.to_csv(index=False))
    atomic_write_text(paths[2], tests.to_csv(index=False))
    curves = budget_curves.tuning_curves(
        {f: budget_curves.read_trials(d / f) for f in b.families})
    atomic_write_text(d / CURVES_CSV, curves.to_csv(index=False))
    paths += [d / CURVES_CSV,
              budget_curves.fig_tuning_curves(curves, b.budget_cpu_h, d / CURVES_PNG)]
    scaled = options.scale(opts.quick, opts.map_kind)
    manifest = {
        "stage": "budget", "command": " ".join(["sleepcruise", *sys.argv[1:]]),
        "quick": opts.quick, "map_kind": opts.map_kind, "workers": opts.workers,
        "setup": b.as_dict(), "training_seeds": list(range(b.seeds)),
        "test_trips": {"settings": list(scaled["settings"]), "seeds": list(scaled["seeds"])},
        "env_config": scaled["env"],
        "families": {f: {"budget_cpu_h": b.budget_cpu_h, "spent_cpu_h": rec["cpu_s"] / 3600,
                         "stopped": rec["stopped"], "trials": rec["states"],
                         "winner": None if rec["best"] is None else {
                             k: rec["best"].get(k) for k in
                             ("trial", "value", "params", "spec", "train_config")}}
                     for f, rec in tuned.items()},
        "training_cpu_h": {k: v["cpu_s"] / 3600 for k, v in trained.items()},
        "rows": [{"label": r.label, "role": r.role, "family": r.family, "specs": list(r.specs)}
                 for r in rows],
        "verdicts": {f"{a} vs {bb}": g["verdict"].iloc[0]
                     for (a, bb), g in tests.groupby(["a", "b"], sort=False)},
        "parts_wall_s": parts_s, "versions": versions(),
    }
    atomic_write_text(d / MANIFEST_JSON, json.dumps(manifest, indent=1, default=str))
    paths.append(d / MANIFEST_JSON)
    paths.append(write_bundle(opts, {
        "roles": roles, "order": list(roles), "oracle": oracle, "rl": rl, "mpc": mpc,
        "families": tuning_summary(opts, tuned),
        "caption": caption(opts, tuned, trained, rows)}, stored=[r for r in rows if r.bundle]))
    return paths


def write_bundle(opts: ReproOptions, verdict: dict[str, Any] | None = None,
                 stored: Sequence[Row] = ()) -> Path:
    """The stage's results bundle (:func:`toolkit.report.bundle.export_bundle`) in
    ``<results>/budget/bundle``: the comparison's per-trip table (and the ``stored`` rows'
    records, from the main run's bundle, as its run ``main``) and its manifest, with
    ``verdict`` (the rows' roles, the bound, the RL and MPC rows, the caption) as its
    ``budget`` entry, from which ``sleepcruise report`` rebuilds the verdict tables."""
    from toolkit.report.bundle import export_bundle

    scale_name = "quick run" if opts.quick else "paper scale"
    driven = stage_dir(opts) / "comparison"
    runs: dict[str, Path] = ({"budget": driven} if (driven / "results.parquet").is_file()
                             else {})
    select: dict[str, dict[str, str]] = {}
    for r in stored:
        runs["main"] = Path(r.bundle)
        select.setdefault("main", {}).update(r.relabel)
    out = export_bundle(
        stage_dir(opts) / "bundle", runs, select=select,
        name=("quick-" if opts.quick else "") + f"{opts.map_kind}-budget",
        title=f"equal-budget verdict, {options.map_name(opts.map_kind)}, {scale_name}",
        map_kind=opts.map_kind, map_label=options.map_name(opts.map_kind),
        command=" ".join(["sleepcruise", *sys.argv[1:]]) if sys.argv[1:] else
        "sleepcruise repro budget", results_dir=stage_dir(opts),
        extra=None if verdict is None else {"budget": verdict})
    print(f"results bundle: {out}")
    return out


def run_budget(opts: ReproOptions) -> list[Path]:
    """The whole stage (module docstring); the files written."""
    b = opts.budget
    jobs = tune_jobs(opts)
    check_jobs(jobs)
    print(f"equal-budget stage: {len(b.families)} families × {b.budget_cpu_h:g} CPU h, "
          f"learned rows × {b.seeds} training seeds; in {stage_dir(opts)}", flush=True)
    parts: dict[str, float] = {}
    t0 = time.perf_counter()
    tuned = tune_families(opts)
    parts["tuning"] = time.perf_counter() - t0
    rows, units = plan_rows(opts, tuned)
    t0 = time.perf_counter()
    trained = train_units(units, opts.workers)
    parts["training"] = time.perf_counter() - t0
    references = reference_rows(opts)
    stored, stored_trips = stored_rows(opts, driven=[r.label for r in references])
    taken = {r.label for r in stored}
    rows, same_trips = stored_equivalents(opts, rows)
    rows += references + stored + [r for r in bound_rows(opts) if r.label not in taken]
    t0 = time.perf_counter()
    df = compare(opts, rows)
    bundled = [t for t in (stored_trips, same_trips) if len(t)]
    if bundled:
        df = pd.concat([df, *bundled], ignore_index=True)
    parts["evaluation"] = time.perf_counter() - t0
    return write_outputs(opts, tuned, trained, rows, df, parts)
