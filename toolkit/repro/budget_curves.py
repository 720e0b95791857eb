"""The equal-budget stage's tuning curves: each family's best validation score so far against
the CPU hours its study has spent, read from the studies' trial tables
(:func:`toolkit.tuning.outputs.trials_table`, written as ``study.csv``), all families on one
axis."""

from __future__ import annotations

import io
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from envs.io import atomic_write_bytes


def tuning_curve(trials: pd.DataFrame) -> pd.DataFrame:
    """One row per trial of a study's trial table (numbers ascending): ``trial``, ``state``,
    ``cpu_h`` (every trial's CPU time so far, all states, this one's included) and
    ``best_value`` (the best value of the COMPLETE trials so far — what the study would
    pick —, NaN before the first). ``best_value`` never decreases."""
    t = trials.sort_values("trial", kind="stable")
    cpu_h = np.cumsum(t["cpu_s"].astype(float).fillna(0.0).to_numpy()) / 3600.0
    values = np.where(t["state"].astype(str) == "COMPLETE", t["value"].astype(float), np.nan)
    best = pd.Series(values).cummax().ffill().to_numpy()  # NaN before the first complete
    return pd.DataFrame({"trial": t["trial"].to_numpy(), "state": t["state"].to_numpy(),
                         "cpu_h": cpu_h, "best_value": best})


def tuning_curves(tables: Mapping[str, pd.DataFrame]) -> pd.DataFrame:
    """:func:`tuning_curve` of every family's trial table (family → table), stacked with a
    ``family`` column first."""
    frames = [tuning_curve(t).assign(family=name) for name, t in tables.items() if len(t)]
    if not frames:
        return pd.DataFrame(columns=["family", "trial", "state", "cpu_h", "best_value"])
    out = pd.concat(frames, ignore_index=True)
    return out[["family", "trial", "state", "cpu_h", "best_value"]]


def read_trials(study_dir: Path) -> pd.DataFrame:
    """A study's trial table (``study.csv``); empty when the study has none yet."""
    path = Path(study_dir) / "study.csv"
    if not path.is_file() or path.stat().st_size == 0:
        return pd.DataFrame(columns=["trial", "state", "value", "cpu_s"])
    return pd.read_csv(path)


def fig_tuning_curves(curves: pd.DataFrame, budget_cpu_h: float, path: Path,
                      objective: str = "mean validation episode return") -> Path:
    """Every family's best validation score so far against its CPU hours, one step line per
    family on one axis, the budget a dashed line; a PNG written atomically (Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for family, g in curves.groupby("family", sort=False):
        ok = g[~g["best_value"].isna()]
        if ok.empty:
            ax.plot([], [], label=f"{family} (no complete trial)")
            continue
        x = np.r_[ok["cpu_h"].to_numpy(), g["cpu_h"].max()]
        y = np.r_[ok["best_value"].to_numpy(), ok["best_value"].iloc[-1]]
        ax.step(x, y, where="post", marker="o", markersize=3, label=f"{family} ({len(g)} trials)")
    if math.isfinite(budget_cpu_h):
        ax.axvline(budget_cpu_h, color="0.4", linestyle="--", linewidth=1,
                   label=f"budget {budget_cpu_h:g} CPU h")
    ax.set_xlabel("CPU hours spent by the family's study")
    ax.set_ylabel(f"best {objective} so far")
    ax.set_title("Tuning at equal budget: best validation score so far")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return path
