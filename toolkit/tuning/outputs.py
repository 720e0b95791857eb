"""What a study leaves in its folder, every file written atomically (envs/io.py):

* ``study.csv`` / ``study.md`` — one row per trial: number, state, value, CPU seconds, the
  parameters, whether it re-runs a dead trial (``retry_of``) or was a surplus start, and
  whether it scores the family's untuned point (``default``);
* ``history.png`` / ``importance.png`` — Optuna's optimization history and parameter
  importances (:mod:`optuna.visualization.matplotlib`, headless);
* ``best.json`` — the best trial: value, parameters, the controller spec or training config,
  the study's settings (seed, trips, objective), package versions.
"""

from __future__ import annotations

import io
import json
import math
import warnings
from pathlib import Path
from typing import Any

import pandas as pd
from optuna.trial import TrialState

from envs.io import atomic_write_bytes, atomic_write_text
from toolkit.tuning.budget import CPU_ATTR
from toolkit.tuning.families import DEFAULT_ATTR


def trials_table(study: Any) -> pd.DataFrame:
    """One row per trial (numbers ascending); parameters as ``param_<name>`` columns."""
    rows = []
    for t in sorted(study.get_trials(deepcopy=False), key=lambda t: t.number):
        state = "SURPLUS" if t.user_attrs.get("surplus") else t.state.name
        row: dict[str, Any] = {
            "trial": t.number, "state": state,
            "value": t.value if t.value is not None else math.nan,
            "cpu_s": float(t.user_attrs.get(CPU_ATTR, 0.0)),
            "retry_of": t.system_attrs.get("failed_trial", ""),
            "cut": t.user_attrs.get("cut", ""),
            "default": bool(t.user_attrs.get(DEFAULT_ATTR, False)),
        }
        for k, v in t.params.items():
            row[f"param_{k}"] = v
        rows.append(row)
    return pd.DataFrame(rows)


def _markdown(df: pd.DataFrame) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return "" if math.isnan(v) else f"{v:.6g}"
        return str(v)

    head = "| " + " | ".join(df.columns) + " |"
    rule = "| " + " | ".join("---" for _ in df.columns) + " |"
    body = ["| " + " | ".join(cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([head, rule, *body]) + "\n"


def _save_axes(ax: Any, path: Path) -> None:
    fig = ax.figure if hasattr(ax, "figure") else ax.flat[0].figure
    fig.set_size_inches(8, 5)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    atomic_write_bytes(path, buf.getvalue())
    import matplotlib.pyplot as plt

    plt.close(fig)


def write_plots(study: Any, out: Path) -> dict[str, Path]:
    """history.png once a trial is complete, importance.png once two are (where Optuna can
    compute importances)."""
    import matplotlib

    matplotlib.use("Agg")
    import optuna
    from optuna.visualization import matplotlib as ovm

    files: dict[str, Path] = {}
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not complete:
        return files
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        warnings.simplefilter("ignore", UserWarning)  # "too few trials for importances"
        _save_axes(ovm.plot_optimization_history(study), out / "history.png")
        files["history"] = out / "history.png"
        ax = None
        if len(complete) >= 2:
            try:
                ax = ovm.plot_param_importances(study)
            except (ValueError, RuntimeError, ZeroDivisionError):
                ax = None  # too few trials or parameters to rank
        if ax is not None:
            _save_axes(ax, out / "importance.png")
            files["importance"] = out / "importance.png"
    return files


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    from envs.gym.env import package_versions

    out = package_versions()
    for name in ("optuna", "torch", "stable-baselines3", "osqp", "casadi"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def best_record(result: Any) -> dict[str, Any] | None:
    study, fam = result.study, result.family
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not complete:
        return None
    best = study.best_trial
    params = dict(best.params)
    for p in result.space.params:  # fixed parameters are not Optuna's: add them
        if p.kind == "fixed":
            params.setdefault(p.name, p.value)
    rec: dict[str, Any] = {
        "family": fam.name, "trial": best.number, "value": best.value,
        "objective": result.settings["objective"], "params": params,
        "cpu_s": float(best.user_attrs.get(CPU_ATTR, 0.0)),
        "default": bool(best.user_attrs.get(DEFAULT_ATTR, False)),
        "returns": best.user_attrs.get("returns"),
        "seed": result.settings["seed"],
        "validation_trips": result.settings["validation_trips"],
        "settings": result.settings, "versions": versions(),
        "trials": {s.name: sum(t.state == s for t in study.get_trials(deepcopy=False))
                   for s in TrialState},
        "cpu_s_total": float(sum(float(t.user_attrs.get(CPU_ATTR, 0.0))
                                 for t in study.get_trials(deepcopy=False))),
    }
    if fam.config is not None:
        rec["train_config"] = fam.config(params, result.options, result.settings["seed"])
        if result.env_config is not None:  # the study's world: a retraining needs it
            rec["train_config"]["env_config"] = json.loads(result.env_config.model_dump_json())
        rec["run_dir"] = str((result.out_dir / "trials" / f"{best.number:05d}" / "run").resolve())
        rec["spec"] = fam.spec(params, result.options, Path(rec["run_dir"]))
    else:
        rec["spec"] = fam.spec(params, result.options, None)
    return rec


def write_outputs(result: Any) -> dict[str, Path]:
    out = result.out_dir
    df = trials_table(result.study)
    atomic_write_text(out / "study.csv", df.to_csv(index=False))
    atomic_write_text(out / "study.md", _markdown(df))
    files = {"csv": out / "study.csv", "md": out / "study.md"}
    files.update(write_plots(result.study, out))
    rec = best_record(result)
    if rec is not None:
        atomic_write_text(out / "best.json", json.dumps(rec, indent=1, default=str))
        files["best"] = out / "best.json"
    return files
