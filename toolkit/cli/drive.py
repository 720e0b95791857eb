"""``sleepcruise drive``: one trip at a fixed level, its summary."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from envs.config import ConfigError
from toolkit.cli.errors import fail, one_line
from toolkit.cli.options import DEFAULT_MAP, ConfigOpt, MapOpt, env_config, map_line, map_record


def drive(
    level: Annotated[
        float, typer.Option(help="aggressiveness level 0..10 at every checkpoint")
    ] = 5.0,
    seed: Annotated[int, typer.Option(help="trip seed (same seed, same trip)", min=0)] = 0,
    setting: Annotated[
        int | None, typer.Option(help="traffic condition setting index", min=0)
    ] = None,
    config: ConfigOpt = None,
    map_kind: MapOpt = DEFAULT_MAP,
    json_out: Annotated[bool, typer.Option("--json", help="print the summary as JSON")] = False,
) -> None:
    """Drive one trip at a fixed level and print its summary."""
    import numpy as np

    from controllers.baselines import FixedLevel
    from controllers.episode import run_episode
    from envs.gym.env import SleepCruiseEnv
    from envs.gym.record import early_end_mask
    from envs.gym.reward import late_rate
    from toolkit.early_end import echo_warning, trip_warning

    if not 0.0 <= level <= 10.0:
        fail(f"--level = {level}: allowed 0..10")
    cfg = env_config(config, map_kind)
    if setting is not None:
        from envs.config import make_env_config

        try:
            cfg = make_env_config(cfg, traffic__setting_index=setting)
        except ConfigError as err:
            fail(f"--setting = {setting}: {one_line(str(err))}")
    episode = run_episode(FixedLevel(level), SleepCruiseEnv(cfg), seed=seed,
                          action_dtype=np.float64)
    info, total = episode.info, episode.total_reward
    sec = episode.record.sections
    late = late_rate(float(sec.eta_s.iloc[-1]), float(sec.ata_s.iloc[-1]))
    summary = {
        "trip_seed": seed,
        "map": map_record(cfg),
        "level": level,
        "setting": setting,
        "sections_driven": len(sec),
        "sections_route": info["n_sections"],
        "woke": bool(sec.woke.any()),
        "wake_time_s": float(sec.wake_time_s.dropna().iloc[0]) if sec.woke.any() else None,
        "eta_s": float(sec.eta_s.iloc[-1]),
        "ata_s": float(sec.ata_s.iloc[-1]),
        "late_rate": float(late),
        "accumulated_reward": float(total),
        "peak_wrist_mps2": float(sec.peak_wrist_true_mps2.max()),
        "rel_max_movement": float(sec.peak_wrist_true_mps2.max() / cfg.sleep.threshold_mps2),
        "mean_speed_mps": float(sec.s_avg_mps.mean()),
        "collisions": int(sec.collisions.sum()),
        "aeb_events": int(sec.aeb_events.sum()),
        "end_reason": str(sec.end_reason.iloc[-1]),
        "early_ends": int(early_end_mask(sec).sum()),
    }
    echo_warning(trip_warning(sec))  # stderr: an early end's ATA is no arrival
    if json_out:
        typer.echo(json.dumps(summary))
        return
    typer.echo(map_line(cfg))
    typer.echo(
        f"trip seed {seed}, level {level:g}: drove {summary['sections_driven']}/"
        f"{summary['sections_route']} sections"
    )
    woke = f"yes, at t = {summary['wake_time_s']:.1f} s" if summary["woke"] else "no"
    typer.echo(f"  infant woke:        {woke}")
    typer.echo(
        f"  ETA / ATA:          {summary['eta_s']:.1f} s / {summary['ata_s']:.1f} s "
        f"(late rate {late:.2f})"
    )
    typer.echo(
        f"  peak wrist accel:   {summary['peak_wrist_mps2']:.2f} m/s² "
        f"(relative movement {summary['rel_max_movement']:.2f})"
    )
    typer.echo(f"  accumulated reward: {total:.2f}")
    typer.echo(f"  mean speed:         {summary['mean_speed_mps']:.1f} m/s")
    typer.echo(f"  collisions / AEB:   {summary['collisions']} / {summary['aeb_events']}")
    typer.echo(f"  ended:              {summary['end_reason']} "
               f"(early ends: {summary['early_ends']})")
