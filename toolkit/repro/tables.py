"""What the reproduction prints and writes besides figures: a protocol's table and where
the run's wall time went (``timing.json``)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from envs.io import atomic_write_text
from toolkit.repro.options import ReproOptions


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
