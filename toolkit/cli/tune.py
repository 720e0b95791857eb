"""``sleepcruise tune FAMILY``: equal-budget hyper-parameter tuning on Optuna (docs/tuning.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.options import DEFAULT_MAP, ConfigOpt, MapOpt


def tune_cmd(
    family: Annotated[str, typer.Argument(
        help="what to tune: ppo-lstm, ppo-transformer, ppo-mlp, mpc-osqp, mpc-casadi, actn "
        "(docs/tuning.md lists each family's search space)", show_default=False)],
    out: Annotated[Path, typer.Option(
        "--out", help="the study's folder: its SQLite storage (unless --storage), the trial "
        "table, the plots, best.json, PPO trials' runs", show_default=False)],
    trials: Annotated[int, typer.Option(
        "--trials", help="the study's total of finished trials (every process's together); "
        "the same command again resumes the study up to this many")] = 50,
    budget_cpu_h: Annotated[float | None, typer.Option(
        "--budget-cpu-h", help="the family's CPU-hour budget (PPO's training included): no "
        "trial starts once every trial's CPU time adds up to it, and a running trial stops "
        "at its next evaluation; default: no budget", show_default=False)] = None,
    validation_trips: Annotated[int | None, typer.Option(
        "--validation-trips", help="score on a subset of this many validation trips, drawn "
        "with --seed (a quick study); default: the whole validation split",
        show_default=False)] = None,
    storage: Annotated[str | None, typer.Option(
        "--storage", help="an Optuna database URL (sqlite:///PATH, postgresql://…, "
        "mysql+pymysql://…) shared by every process tuning this study, on one machine or "
        "several; default: sqlite:///OUT/study.db", show_default=False)] = None,
    seed: Annotated[int, typer.Option(
        "--seed", help="seed of the TPE sampler (and of the validation subset and PPO's "
        "training)")] = 0,
    objective: Annotated[str, typer.Option(
        "--objective", help="what a trial maximises over its trips: paper (the mean episode "
        "return, rewards up to the first wake-up) or whole_route (the whole route's rewards "
        "less a price per wake-up)")] = "paper",
    space: Annotated[list[str] | None, typer.Option(
        "--space", help="change one parameter's range: NAME=LOW:HIGH, NAME=A,B,C (choices) or "
        "NAME=VALUE (fixed); repeatable", show_default=False)] = None,
    option: Annotated[list[str] | None, typer.Option(
        "--option", help="one of the family's own options, KEY=VALUE (PPO: iterations, "
        "eval_every, n_steps, n_envs); repeatable", show_default=False)] = None,
    patience: Annotated[int | None, typer.Option(
        "--patience", help="stop early once this many finished trials in a row bring no "
        "better value (converged); default: never", show_default=False)] = None,
    prune: Annotated[bool, typer.Option(
        "--prune/--no-prune", help="let the median pruner stop trials whose intermediate "
        "validation return is below the median of earlier trials at the same step")] = True,
    final: Annotated[bool, typer.Option(
        "--final", help="after the study, retrain (PPO) or re-evaluate the winner once on the "
        "whole validation split and write final.json with its controller spec")] = False,
    progress: Annotated[bool, typer.Option(
        "--progress/--no-progress", help="show a progress bar")] = True,
    config: ConfigOpt = None,
    map_kind: MapOpt = DEFAULT_MAP,
) -> None:
    """Tune FAMILY's hyper-parameters on the validation split, with the same budget for every
    family, so RL and MPC are compared after equal tuning effort.

    Trials are scored on validation trips only (PPO trains on the train split; the test split
    is never driven). The study lives in --storage (default OUT/study.db): the same command
    resumes it after a kill, and several processes or machines given one --storage share it.
    Writes OUT/study.csv and study.md (trial, state, value, CPU seconds, parameters),
    history.png, importance.png and best.json (parameters, spec or training config, seed,
    versions); with --final also final.json.
    """
    from toolkit.cli.options import env_config
    from toolkit.tuning import run_final, tune

    env = env_config(config, map_kind)
    result = tune(family, out, trials=trials, budget_cpu_h=budget_cpu_h,
                  validation=validation_trips, storage=storage, seed=seed,
                  objective=objective, space=space or (), options=option or (),
                  patience=patience, prune=prune, env_config=env, progress=progress)
    typer.echo(f"{result.family.name}: stopped: {result.stopped}")
    best = result.files.get("best")
    if best is not None:
        import json

        rec = json.loads(best.read_text())
        typer.echo(f"best trial {rec['trial']}: value {rec['value']:.4f} ({objective}) "
                   f"params {rec['params']}")
    for name, path in result.files.items():
        typer.echo(f"  {name}: {path}")
    if final:
        rec = run_final(result, progress=progress)
        typer.echo(f"final: {rec['spec']} value {rec['value']:.4f} on "
                   f"{len(rec['validation_trips'])} validation trips; "
                   f"{out / 'final.json'}")
