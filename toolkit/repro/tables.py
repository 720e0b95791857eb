"""What the reproduction prints and writes besides figures: a protocol's table and where
the run's wall time went (``timing.json``)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from envs.io import atomic_write_text
from toolkit.repro.options import ReproOptions
from toolkit.repro.results import ALIASES_FILE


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


def trip_seconds(df: pd.DataFrame, aliases: Sequence[str] = ()) -> dict[str, float]:
    """Controller → summed wall seconds of its trips in ``df`` (each trip runs on one worker,
    so this is the controller's share of the evaluation's CPU time; resumed trips count the
    time of the run that drove them); ``aliases``: labels whose rows are another
    controller's, driven once (:mod:`toolkit.repro.lineup`), left out."""
    if "wall_s" not in df.columns:
        return {}
    df = df[~df["controller"].isin(list(aliases))]
    per = df.groupby("controller", sort=False)["wall_s"].sum().sort_values(ascending=False)
    return {str(k): float(v) for k, v in per.items()}


TIMING_FILE = "timing.json"


def new_sitting_id() -> str:
    """A sitting's id: its start (UTC, ISO), then the process and a nanosecond clock (two
    sittings may start in the same second)."""
    import os
    import time
    from datetime import UTC, datetime

    start = datetime.now(UTC).isoformat(timespec="seconds")
    return f"{start}#{os.getpid()}-{time.perf_counter_ns()}"


def _earlier_sittings(path: Path, sitting_id: str) -> list[dict[str, Any]]:
    """The sittings recorded in ``path`` before this one (``sitting_id``: this sitting's,
    whose own checkpoints are replaced); a file from before sittings were recorded counts as
    one finished sitting."""
    if not path.is_file():
        return []
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    if "sittings" not in old:
        old = {"sittings": [{"id": None, "started": None, "stages": old.get("stages", []),
                             "wall_s": old.get("total_wall_s", 0.0),
                             "parts_wall_s": old.get("parts_wall_s", {}), "finished": True}]}
    return [s for s in old["sittings"] if s.get("id") != sitting_id]


def write_timing(opts: ReproOptions, names: Sequence[str], total_s: float,
                 parts_s: dict[str, float], df: pd.DataFrame | None, *,
                 sitting_id: str | None = None, finished: bool = True) -> Path:
    """Write ``<results_dir>/timing.json`` — where the wall time went over every sitting
    that built these results (a run resumed after a kill adds a sitting): the total and each
    part (training up front, the evaluation, every stage without the evaluation it
    triggered) summed over the sittings, each sitting on its own (``sittings``), and each
    controller's summed trip seconds. ``sitting_id`` (:func:`new_sitting_id`) and
    ``finished=False`` write a checkpoint of an unfinished sitting, replaced by its next one,
    so a sitting killed part-way still counts up to its last checkpoint. Printed when
    finished; returns the path."""
    sitting_id = sitting_id or new_sitting_id()
    path = opts.results_dir / TIMING_FILE
    sittings = [*_earlier_sittings(path, sitting_id),
                {"id": sitting_id, "started": sitting_id.split("#")[0], "stages": list(names),
                 "wall_s": total_s, "parts_wall_s": dict(parts_s), "finished": finished}]
    parts_all: dict[str, float] = {}
    for s in sittings:
        for part, sec in s["parts_wall_s"].items():
            parts_all[part] = parts_all.get(part, 0.0) + float(sec)
    aliases_file = opts.results_dir / ALIASES_FILE
    aliases = json.loads(aliases_file.read_text()) if aliases_file.is_file() else {}
    per_ctrl = trip_seconds(df, list(aliases)) if df is not None else {}
    info = {"stages": list(names), "workers": opts.workers, "quick": opts.quick,
            "map_kind": opts.map_kind,
            "total_wall_s": sum(float(s["wall_s"]) for s in sittings),
            "parts_wall_s": parts_all, "sittings": sittings,
            "trip_seconds_per_controller": per_ctrl}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(info, indent=2))
    if not finished:
        return path
    n = len(sittings)
    print(f"\nwall time {info['total_wall_s'] / 60:.1f} min on {opts.workers} worker(s)"
          + (f", over {n} sittings (this one {total_s / 60:.1f} min)" if n > 1 else "") + ":")
    for part, sec in sorted(parts_all.items(), key=lambda kv: -kv[1]):
        if sec >= 0.05:
            print(f"  {part:<28} {sec / 60:7.1f} min")
    if per_ctrl:
        print("trip seconds per controller (summed over its trips; the workers run in parallel):")
        for ctrl, sec in per_ctrl.items():
            print(f"  {ctrl:<28} {sec / 60:7.1f} min")
    return path
