"""One tuning study: the family's trials on Optuna, resumable, shared over processes, within a
trial count and a CPU-hour budget (docs/tuning.md).

:func:`tune` opens (or resumes) the study ``<family>`` in the storage, then runs one trial at
a time until the study holds ``trials`` finished trials (COMPLETE or PRUNED, every process's
together), the budget is spent, or the family has converged (an exhaustive grid is done, or
``patience`` trials brought no improvement). A process that finds the remaining trials all
claimed by other processes leaves them to finish. Trials whose process died are failed and
queued again (:mod:`toolkit.tuning.storage`). The study's settings (family, objective,
validation trips, seed, space, options, env config) are stored with it; resuming with other
settings is refused, naming the first that differs.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from envs.gym.reward import check_objective
from toolkit.tuning.budget import CPU_ATTR, check_budget, cpu_clock, spent_cpu_s
from toolkit.tuning.families import DEFAULT_ATTR, Family, TrialContext
from toolkit.tuning.registry import get_family
from toolkit.tuning.space import Space
from toolkit.tuning.storage import make_storage, owner, recover_dead_trials, storage_url
from toolkit.tuning.trips import validation_trips

FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)
#: trials the median pruner lets finish before it prunes, and steps it waits within a trial
PRUNER_STARTUP_TRIALS = 5
PRUNER_WARMUP_STEPS = 0
TRIALS_MAX = 100_000


class Surplus(Exception):
    """A trial beyond the study's ``trials`` (started by a process racing another): failed
    at once, never run, not counted."""


@dataclass
class Tuned:
    """What :func:`tune` returns."""

    study: optuna.Study
    family: Family
    space: Space
    options: Any
    settings: dict[str, Any]
    out_dir: Path
    stopped: str
    env_config: Any = None
    files: dict[str, Path] = field(default_factory=dict)


def study_settings(family: Family, space: Space, options: Any, objective: str,
                   trips: Sequence[tuple[int, int]], seed: int, env_config: Any) -> dict[str, Any]:
    from toolkit.runner import config_id

    return {
        "family": family.name, "objective": objective,
        "validation_trips": [list(t) for t in trips], "seed": int(seed),
        "space": space.as_dict(), "options": options.model_dump(mode="json"),
        "env_config_id": config_id(env_config),
    }


def _check_settings(study: optuna.Study, settings: dict[str, Any]) -> None:
    stored = study.user_attrs.get("settings")
    if stored is None:
        study.set_user_attr("settings", settings)
        return
    flags = {"validation_trips": "--validation-trips", "seed": "--seed", "space": "--space",
             "options": "--option", "objective": "--objective", "env_config_id": "--config/--map"}
    for key, value in settings.items():
        if json.loads(json.dumps(stored.get(key))) != json.loads(json.dumps(value)):
            raise ValueError(
                f"{flags.get(key, key)}: the study {study.study_name!r} in this storage was "
                f"started with {key} = {json.dumps(stored.get(key))}, now "
                f"{json.dumps(value)}; resume it with the same settings or use another --out "
                "or --storage")


def _counts(study: optuna.Study) -> dict[str, int]:
    out = {s.name: 0 for s in TrialState}
    for t in study.get_trials(deepcopy=False):
        out[t.state.name] += 1
    return out


def _converged(study: optuna.Study, family: Family, space: Space, patience: int | None) -> bool:
    done = [t for t in study.get_trials(deepcopy=False) if t.state in FINISHED]
    grid = space.grid() if family.exhaustive else None
    if grid is not None:
        points = {tuple(t.params.get(k) for k in grid) for t in done}
        size = 1
        for values in grid.values():
            size *= len(values)
        if len(points) >= size:
            return True
    if patience is not None:
        complete = sorted((t for t in done if t.state == TrialState.COMPLETE),
                          key=lambda t: t.number)
        if complete:
            best = max(complete, key=lambda t: t.value)
            later = [t for t in done if t.number > best.number]
            if len(later) >= patience:
                return True
    return False


def _sampler(family: Family, space: Space, seed: int) -> optuna.samplers.BaseSampler:
    grid = space.grid() if family.exhaustive else None
    if grid is not None:
        return optuna.samplers.GridSampler(grid, seed=seed)
    return optuna.samplers.TPESampler(seed=seed)


def _pruner(family: Family, prune: bool) -> optuna.pruners.BasePruner:
    if not (prune and family.prunable):
        return optuna.pruners.NopPruner()
    return optuna.pruners.MedianPruner(n_startup_trials=PRUNER_STARTUP_TRIALS,
                                       n_warmup_steps=PRUNER_WARMUP_STEPS)


def enqueue_defaults(study: optuna.Study, family: Family, space: Space, options: Any) -> None:
    """Queue the family's untuned point (:attr:`Family.defaults`, moved into the space by
    :meth:`Space.nearest`) as the study's next trial unless a trial already has it: the
    study then scores the defaults, so its winner is never below them on the validation
    trips. Nothing for a family without defaults, an exhaustive one, or a point the space
    cannot hold."""
    if family.defaults is None or family.exhaustive:
        return
    point = space.nearest(family.defaults(options))
    if point:
        study.enqueue_trial(point, user_attrs={DEFAULT_ATTR: True}, skip_if_exists=True)


def _trial_line(budget_cpu_h: float | None):
    """An Optuna callback printing one line per finished trial: its state, value, and the
    study's CPU hours spent (of the budget)."""
    def line(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        if trial.user_attrs.get("surplus"):
            return
        value = "" if trial.value is None else f" {trial.value:.4f}"
        last = max(trial.intermediate_values, default=None)
        at = f" (at step {last})" if trial.state == TrialState.PRUNED and last is not None else ""
        of = f" of {budget_cpu_h:g}" if budget_cpu_h is not None else ""
        print(f"tune {study.study_name}: trial {trial.number} {trial.state.name}{value}{at}; "
              f"{spent_cpu_s(study) / 3600:.3f}{of} CPU h spent", flush=True)

    return line


def check_trials(trials: int) -> int:
    if isinstance(trials, bool) or not 1 <= int(trials) <= TRIALS_MAX:
        raise ValueError(f"--trials = {trials!r}: allowed 1 to {TRIALS_MAX} (the study's total)")
    return int(trials)


def prepare(family: str, *, space: Sequence[str] = (), options: Sequence[str] | dict = (),
            trials: int = 1, budget_cpu_h: float | None = None,
            validation: int | None = None, seed: int = 0, objective: str = "paper",
            patience: int | None = None) -> tuple[Family, Space, Any, tuple]:
    """Check every input before any work: the family, its space and options, the counts."""
    fam = get_family(family)
    sp = fam.space.override(space)
    opts = fam.make_options(options if isinstance(options, dict) else list(options))
    fam.check(sp, opts)
    check_trials(trials)
    check_budget(budget_cpu_h)
    if objective not in ("paper", "whole_route"):
        check_objective(objective)
    if patience is not None and (isinstance(patience, bool) or int(patience) < 1):
        raise ValueError(f"--patience = {patience!r}: allowed an integer >= 1 (or leave it out)")
    if isinstance(seed, bool) or not 0 <= int(seed) <= 2**31 - 1:
        raise ValueError(f"--seed = {seed!r}: allowed 0 to {2**31 - 1}")
    return fam, sp, opts, validation_trips(validation, seed)


def open_study(family: Family, space: Space, out_dir: Path, storage: str | None,
               seed: int, prune: bool = True) -> optuna.Study:
    out_dir.mkdir(parents=True, exist_ok=True)
    store = make_storage(storage_url(storage, out_dir))
    return optuna.create_study(study_name=family.name, storage=store, direction="maximize",
                               sampler=_sampler(family, space, seed),
                               pruner=_pruner(family, prune), load_if_exists=True)


def tune(family: str, out_dir: str | Path, *, trials: int = 50,
         budget_cpu_h: float | None = None, validation: int | None = None,
         storage: str | None = None, seed: int = 0, objective: str = "paper",
         space: Sequence[str] = (), options: Sequence[str] | dict = (),
         patience: int | None = None, prune: bool = True, env_config: Any = None,
         progress: bool = True, write: bool = True, log_trials: bool = False) -> Tuned:
    """Run (or resume) the study of ``family`` in ``out_dir`` (module docstring).

    ``validation``: a seeded subset of that many validation trips (None: all);
    ``space``: ``NAME=LOW:HIGH`` / ``NAME=A,B`` / ``NAME=VALUE`` overrides; ``options``: the
    family's ``KEY=VALUE`` options; ``log_trials``: print one line per finished trial (for
    a process whose progress bar is off). Every bad input is a ValueError of one line,
    raised before any trial runs."""
    from envs.config import make_env_config

    fam, sp, opts, trips = prepare(family, space=space, options=options, trials=trials,
                                   budget_cpu_h=budget_cpu_h, validation=validation,
                                   seed=seed, objective=objective, patience=patience)
    budget_s = check_budget(budget_cpu_h)
    env = make_env_config(env_config)
    out = Path(out_dir)
    settings = study_settings(fam, sp, opts, objective, trips, seed, env)
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    study = open_study(fam, sp, out, storage, seed, prune)
    _check_settings(study, settings)
    enqueue_defaults(study, fam, sp, opts)

    def objective_fn(trial: optuna.Trial) -> float:
        for key, value in owner().items():
            trial.set_user_attr(key, value)
        claims = [t for t in study.get_trials(deepcopy=False,
                                              states=(*FINISHED, TrialState.RUNNING,
                                                      TrialState.WAITING))
                  if t.number < trial.number]
        if len(claims) >= trials:
            trial.set_user_attr("surplus", True)
            raise Surplus(trial.number)
        t0 = cpu_clock()
        params = sp.suggest(trial)

        def charge() -> None:
            trial.set_user_attr(CPU_ATTR, cpu_clock() - t0)

        def report(step: int, value: float, last: bool = False) -> None:
            charge()
            trial.report(float(value), int(step))
            # a trial's last value is its result: the budget stops the next trial, not this one
            if not last and budget_s is not None and spent_cpu_s(study) >= budget_s:
                trial.set_user_attr("cut", "budget spent")
                raise optuna.TrialPruned("the CPU budget is spent")
            if trial.should_prune():
                raise optuna.TrialPruned(f"pruned at step {step}")

        ctx = TrialContext(trial=trial, params=params, options=opts, trips=trips,
                           objective=objective, env_config=env,
                           work_dir=out / "trials" / f"{trial.number:05d}", seed=int(seed),
                           report=report, progress=False)
        try:
            value = fam.score(ctx)
            if "returns" in ctx.extra:
                trial.set_user_attr("returns", [float(v) for v in ctx.extra["returns"]])
            return value
        finally:
            charge()

    from tqdm import tqdm

    counts = _counts(study)
    bar = tqdm(total=trials, initial=min(counts["COMPLETE"] + counts["PRUNED"], trials),
               desc=f"tune {fam.name}", unit="trial", disable=not progress, dynamic_ncols=True)
    stopped = ""
    try:
        while True:
            recover_dead_trials(study)
            counts = _counts(study)
            finished = counts["COMPLETE"] + counts["PRUNED"]
            bar.n = min(finished, trials)
            spent = spent_cpu_s(study)
            bar.set_postfix(cpu_h=f"{spent / 3600:.3f}")
            bar.refresh()
            if finished >= trials:
                stopped = f"{finished} trials finished (--trials {trials})"
                break
            if budget_s is not None and spent >= budget_s:
                stopped = (f"CPU budget spent: {spent / 3600:.4f} of {budget_cpu_h} CPU h "
                           f"after {finished} trials")
                break
            if _converged(study, fam, sp, patience):
                stopped = f"converged after {finished} trials"
                break
            if finished + counts["RUNNING"] >= trials and counts["WAITING"] == 0:
                stopped = (f"{finished} trials finished, {counts['RUNNING']} running in other "
                           "processes")
                break
            study.optimize(objective_fn, n_trials=1, catch=(Surplus,),
                           callbacks=[_trial_line(budget_cpu_h)] if log_trials else None)
    finally:
        bar.close()
    result = Tuned(study=study, family=fam, space=sp, options=opts, settings=settings,
                   out_dir=out, stopped=stopped, env_config=env)
    if write:
        from toolkit.tuning.outputs import write_outputs

        result.files = write_outputs(result)
    return result
