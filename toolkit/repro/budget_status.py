"""Where a run of the equal-budget stage stands (``sleepcruise repro budget --status``), read
from its folder alone: nothing is tuned, trained or driven.

A paper-scale run takes hours over several sittings (its RL-over-MPC seeds alone are hours
each); the same command resumes it, and this says how far it is and what is left: each
study's trials and the CPU hours it spent of its budget, each training unit's iterations and
CPU hours (from its ``rewards.csv`` and ``train_cpu.json``) with the CPU hours still to go at
its own rate so far, and the trips the comparison has driven.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import pandas as pd

from toolkit.repro import budget
from toolkit.repro.options import ReproOptions


@dataclass(frozen=True)
class UnitStatus:
    """One training unit: iterations done of its schedule, CPU seconds so far (every sitting's,
    killed ones included), whether it finished, and the CPU seconds still to go at its own rate
    so far (None before its first iteration)."""

    label: str
    iterations_done: int
    iterations: int
    cpu_s: float
    done: bool

    @property
    def remaining_cpu_s(self) -> float | None:
        if self.done:
            return 0.0
        if self.iterations_done <= 0:
            return None
        left = max(self.iterations - self.iterations_done, 0)
        return self.cpu_s / self.iterations_done * left


def study_lines(opts: ReproOptions) -> list[str]:
    """One line per family: trials per state, CPU h spent of the budget, the best so far."""
    lines = []
    for job in budget.tune_jobs(opts):
        csv = job.out / "study.csv"
        if not csv.is_file():
            lines.append(f"  {job.family}: not started (budget {job.budget_cpu_h:g} CPU h)")
            continue
        trials = pd.read_csv(csv)
        counts = budget.trial_counts(trials["state"].value_counts().to_dict())
        complete = trials[trials["state"] == "COMPLETE"]
        best = (f"; best so far trial {int(complete.loc[complete['value'].idxmax(), 'trial'])}: "
                f"{complete['value'].max():.3f}") if len(complete) else ""
        spent_h = float(trials["cpu_s"].fillna(0.0).sum()) / 3600
        lines.append(f"  {job.family}: {len(trials)} trials ({counts}), {spent_h:.3f} of "
                     f"{job.budget_cpu_h:g} CPU h{best}")
    return lines


def _winners(opts: ReproOptions) -> dict[str, dict[str, Any]] | None:
    """Each family's ``best.json`` as :func:`budget.plan_rows` takes it (None: a study has no
    ``best.json`` yet, so the units to train are not known)."""
    tuned = {}
    for job in budget.tune_jobs(opts):
        path = job.out / "best.json"
        if not path.is_file():
            return None
        tuned[job.family] = {"family": job.family, "best": json.loads(path.read_text())}
    return tuned


def _schedule(unit: budget.TrainUnit) -> int:
    """The iterations a unit trains (every member of a population the same)."""
    if unit.configs:
        from controllers.ppo.config import TrainConfig

        return TrainConfig.model_validate_json(unit.configs[0]).iterations
    return int((unit.best or {}).get("train_config", {}).get("iterations", 0))


def unit_status(unit: budget.TrainUnit) -> UnitStatus:
    """A unit's standing from its folder (:func:`budget.iterations_done`, its CPU ledger)."""
    ledger = unit.out / budget.TRAIN_CPU_JSON
    stored = json.loads(ledger.read_text()) if ledger.is_file() else {}
    return UnitStatus(unit.label, budget.iterations_done(unit.out), _schedule(unit),
                      float(stored.get("cpu_s", 0.0)), bool(stored.get("done", False)))


def training_status(opts: ReproOptions) -> list[UnitStatus] | None:
    """Every training unit's standing (None until every study has a winner file)."""
    tuned = _winners(opts)
    if tuned is None:
        return None
    _, units = budget.plan_rows(opts, tuned)
    return [unit_status(u) for u in units]


def comparison_line(opts: ReproOptions) -> str:
    """How many trips the comparison has driven, and whether it finished."""
    out = budget.stage_dir(opts) / "comparison"
    if (out / "results.parquet").is_file():
        return f"  finished: {len(pd.read_parquet(out / 'results.parquet'))} trips driven"
    n = sum(1 for _ in (out / "trips").glob("*/*.json")) if (out / "trips").is_dir() else 0
    return f"  {n} trips driven so far" if n else "  not started"


def status_text(opts: ReproOptions, cores: int = 2) -> str:
    """The stage's standing (module docstring), as printed by ``--status``; ``cores``: the
    cores the wall-time estimate spreads the remaining training over."""
    d = budget.stage_dir(opts)
    lines = [f"equal-budget stage in {d}", "tuning:", *study_lines(opts), "training:"]
    units = training_status(opts)
    if units is None:
        lines.append("  waits for every study's winner (best.json)")
    else:
        for u in units:
            state = ("done" if u.done else
                     f"{u.remaining_cpu_s / 3600:.2f} CPU h to go at its rate so far"
                     if u.remaining_cpu_s is not None else "not started")
            lines.append(f"  {u.label}: {u.iterations_done} of {u.iterations} iterations, "
                         f"{u.cpu_s / 3600:.2f} CPU h so far; {state}")
        left = [u.remaining_cpu_s for u in units if not u.done]
        if left and all(x is not None for x in left):
            total_h = sum(left) / 3600  # type: ignore[arg-type]
            lines.append(f"  left: {total_h:.2f} CPU h of training, about "
                         f"{total_h / max(min(cores, len(left)), 1):.1f} h on {cores} cores")
    lines += ["comparison:", comparison_line(opts)]
    return "\n".join(lines)
