"""The ``sleepcruise`` command line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from toolkit.config import ConfigError, load_config_file

app = typer.Typer(
    help="sleepcruise: compare cruise controllers that keep an infant asleep yet on schedule.",
    no_args_is_help=True,
    add_completion=False,
)
bench_app = typer.Typer(
    help="Benchmarks; each prints its figures (or one JSON object).", no_args_is_help=True
)
app.add_typer(bench_app, name="bench")

ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="env config file (JSON or TOML) with EnvConfig fields"),
]


def _fail(msg: str) -> None:
    typer.secho(f"error: {msg}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


def _env_config(config: Path | None):
    from toolkit.config import make_env_config

    try:
        return make_env_config(load_config_file(config) if config else None)
    except ConfigError as err:
        _fail(str(err))


@app.command()
def drive(
    level: Annotated[
        float, typer.Option(help="aggressiveness level 0..10 at every checkpoint")
    ] = 5.0,
    seed: Annotated[int, typer.Option(help="trip seed (same seed, same trip)", min=0)] = 0,
    setting: Annotated[
        int | None, typer.Option(help="traffic condition setting index", min=0)
    ] = None,
    config: ConfigOpt = None,
    json_out: Annotated[bool, typer.Option("--json", help="print the summary as JSON")] = False,
) -> None:
    """Drive one trip at a fixed level and print its summary."""
    from envs.env import SleepCruiseEnv

    if not 0.0 <= level <= 10.0:
        _fail(f"--level = {level}: allowed 0..10")
    cfg = _env_config(config)
    if setting is not None:
        cfg = cfg.model_copy(
            update={"traffic": cfg.traffic.model_copy(update={"setting_index": setting})}
        )
    env = SleepCruiseEnv(cfg)
    env.reset(seed=seed)
    done = False
    total = 0.0
    while not done:
        _, r, term, trunc, info = env.step([level])
        total += r
        done = term or trunc
    sec = env.trip_record().sections
    late = max((sec.ata_s.iloc[-1] - sec.eta_s.iloc[-1]) / sec.eta_s.iloc[-1], 0.0)
    summary = {
        "trip_seed": seed,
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
    }
    if json_out:
        typer.echo(json.dumps(summary))
        return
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


@bench_app.command("sim")
def bench_sim_cmd(
    trips: Annotated[int, typer.Option(help="full default trips to drive", min=1)] = 6,
    seed: Annotated[int, typer.Option(help="seed of trips and levels", min=0)] = 0,
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Simulation speed: simulated seconds per wall second and env step time."""
    from toolkit.bench import bench_sim

    res = bench_sim(n_trips=trips, seed=seed, progress=not json_out)
    if json_out:
        typer.echo(json.dumps(res))
        return
    typer.echo(f"simulated seconds per wall second: {res['sim_seconds_per_wall_second']:,.0f}")
    typer.echo(
        f"env step (one section):            median {res['env_step_ms_median']:.2f} ms, "
        f"p95 {res['env_step_ms_p95']:.2f} ms over {res['env_steps']} steps"
    )


def main() -> None:
    app()


if __name__ == "__main__":
    main()
