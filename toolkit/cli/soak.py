"""``sleepcruise soak``: random valid configurations, counting what must never happen."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from toolkit.cli.options import DEFAULT_MAP, MapOnlyOpt, map_line, map_overrides


def soak_cmd(
    trips: Annotated[int, typer.Option("--trips", help="random trips to drive", min=1)] = 200,
    seed: Annotated[int, typer.Option("--seed", help="seed of the draws", min=0)] = 0,
    json_out: Annotated[bool, typer.Option("--json", help="print the counts as JSON")] = False,
    map_kind: MapOnlyOpt = DEFAULT_MAP,
) -> None:
    """Drive random valid configurations on --map and count what must never happen.

    Every trip drives the map of --map (printed first; the JSON's map). Each trip draws (from
    --seed and its index) a third default traffic, a third a traffic setting 0–9,999, a third
    custom traffic, vehicle and autopilot values in their validated ranges; dt from {0.01, 0.02,
    0.05, 0.1} s (one in five from 0.0125–0.08 s); a 200–1,200 m route with checkpoints every
    50–400 m, one trip in twenty a 1.2–10 km route with checkpoints every 400 m up to its
    length; wearable faults in one trip in five; the built-in autopilot at a random level per
    section. Counts: ego and traffic–traffic collisions, sections that ended early (deadlocks:
    no progress of 1 m in 300 s; time walls: sim.max_section_time_s + 10 × the section's ETA),
    the silent cut-offs among them (a time wall while the ego still moved), ticks in which the
    ego moved backwards, trips with NaN, exceptions; and the drawn configurations refused at
    validation (docs/robustness.md).
    Exit status 1 if any count of a failure is not zero.
    """
    from envs.config import make_env_config
    from toolkit.early_end import echo_warning
    from toolkit.soak import soak, soak_warning

    env = make_env_config(map_overrides(map_kind))
    if not json_out:
        typer.echo(map_line(env))
    counts = soak(trips, seed, env_config=map_overrides(map_kind))
    echo_warning(soak_warning(counts))  # stderr
    out = counts.as_dict()
    if json_out:
        typer.echo(json.dumps(out))
    else:
        for key, value in out.items():
            if key not in ("failures", "map"):
                typer.echo(f"  {key:20s} {value}")
        for f in out["failures"]:
            if f["kind"] != "refused":
                typer.echo(f"  trip {f['trip']}: {f['kind']} {f.get('counts', f.get('why'))}")
    if not counts.ok():
        raise typer.Exit(1)
