"""The ``sleepcruise`` command line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from envs.config import ConfigError, load_config_file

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
    from envs.config import make_env_config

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
    import numpy as np

    from controllers.baselines import FixedLevel
    from controllers.episode import run_episode
    from envs.env import SleepCruiseEnv
    from envs.reward import late_rate

    if not 0.0 <= level <= 10.0:
        _fail(f"--level = {level}: allowed 0..10")
    cfg = _env_config(config)
    if setting is not None:
        cfg = cfg.model_copy(
            update={"traffic": cfg.traffic.model_copy(update={"setting_index": setting})}
        )
    episode = run_episode(FixedLevel(level), SleepCruiseEnv(cfg), seed=seed,
                          action_dtype=np.float64)
    info, total = episode.info, episode.total_reward
    sec = episode.record.sections
    late = late_rate(float(sec.eta_s.iloc[-1]), float(sec.ata_s.iloc[-1]))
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


def _int_list(text: str, flag: str) -> list[int]:
    """'0-4,7' → [0,1,2,3,4,7]."""
    out: list[int] = []
    try:
        for part in filter(None, (p.strip() for p in text.split(","))):
            if "-" in part:
                lo, hi = part.split("-", 1)
                out += list(range(int(lo), int(hi) + 1))
            else:
                out.append(int(part))
    except ValueError:
        _fail(f"{flag} = {text!r}: expected integers like 0-9 or 0,3,5")
    if not out or min(out) < 0:
        _fail(f"{flag} = {text!r}: expected non-negative integers like 0-9 or 0,3,5")
    return out


@app.command()
def evaluate(
    controllers: Annotated[
        str, typer.Option(help="controller specs, comma-separated (see `sleepcruise controllers`)")
    ] = "actn:2,actn:8,rand",
    settings: Annotated[
        str | None,
        typer.Option(help="traffic condition settings, e.g. 0-9 or 0,3 ('none': the config's "
                     "own); default 0-4"),
    ] = None,
    seeds: Annotated[str | None, typer.Option(help="trip seeds, e.g. 0-19; default 0-9")] = None,
    split: Annotated[
        str | None,
        typer.Option(help="protocol split train | validation | test (`sleepcruise splits`): "
                     "its settings × seeds instead of --settings/--seeds"),
    ] = None,
    out: Annotated[Path, typer.Option(help="results folder (re-running resumes)")] = Path(
        "results/evaluate"
    ),
    config: ConfigOpt = None,
    workers: Annotated[int, typer.Option(help="parallel processes", min=1)] = 2,
    ray: Annotated[
        str | None,
        typer.Option("--ray", help="run on a Ray cluster at ADDRESS ('local' starts one)"),
    ] = None,
    plugin: Annotated[
        list[str] | None, typer.Option(help="import MODULE that registers controllers (repeatable)")
    ] = None,
) -> None:
    """Run controllers on the same trips; write results.parquet/csv, summary.csv, manifest."""
    from analysis.claims import print_claims
    from controllers.registry import split_specs
    from toolkit.runner import run_comparison

    specs = split_specs(controllers)
    if split is not None:
        from toolkit.protocol import get_split

        if settings is not None or seeds is not None:
            _fail("--split is an alternative to --settings/--seeds: give one or the other")
        try:
            sp = get_split(split)
        except ValueError as err:
            _fail(f"--split: {err}")
        sets: list[int | None] = list(sp.settings)
        seed_list = list(sp.seeds)
    else:
        settings = settings or "0-4"
        sets = [None] if settings == "none" else _int_list(settings, "--settings")
        seed_list = _int_list(seeds or "0-9", "--seeds")
    try:
        df = run_comparison(
            specs,
            sets,
            seed_list,
            out,
            env_config=_env_config(config),
            workers=workers,
            ray_address=ray,
            plugins=tuple(plugin or ()),
        )
    except ValueError as err:
        _fail(str(err))
    print_claims(df)
    typer.echo(f"\nresults: {out}/results.parquet, {out}/results.csv, {out}/summary.csv")


@app.command()
def sensitivity(
    quick: Annotated[bool, typer.Option(
        "--quick", help="small run: 2 held-out settings × 2 seeds on 1.5 km routes")] = False,
    out: Annotated[Path, typer.Option(help="results folder, one subfolder per variant "
                                      "(re-running resumes)")] = Path("results/sensitivity"),
    settings: Annotated[str | None, typer.Option(
        help="traffic settings, e.g. 0-9 (default: the held-out test split's)")] = None,
    seeds: Annotated[str | None, typer.Option(
        help="trip seeds, e.g. 1000-1009 (default: the test split's)")] = None,
    variants: Annotated[str | None, typer.Option(
        help="comma-separated variants (default: all): default, wake-1.5, wake-2.5, "
             "accel-0.5-1.5, lat-1.0-1.8, ramps-below-wake, ramps-steep, wrist-paper, "
             "sleep-vdv")] = None,
    config: Annotated[Path | None, typer.Option(
        "--config", help="base env config file (JSON or TOML), varied by each variant; "
        "replaces --quick's short routes")] = None,
    workers: Annotated[int, typer.Option(help="parallel processes", min=1)] = 2,
    n_boot: Annotated[int, typer.Option(help="bootstrap resamples per claim test",
                                        min=100)] = 2000,
) -> None:
    """Rerun the baseline claims (Actn8 wakes most, Actn2 latest, Rand between) with each
    invented part varied in turn; print claim × variant verdicts, write CSV, Markdown, figure."""
    from toolkit.sensitivity import SensitivityOptions, default_trips, run_sensitivity

    sets, seed_list, env = default_trips(quick)
    if settings is not None:
        sets = tuple(_int_list(settings, "--settings"))
    if seeds is not None:
        seed_list = tuple(_int_list(seeds, "--seeds"))
    if config is not None:
        env = _env_config(config).model_dump(mode="json")
    names = None if variants is None else tuple(v.strip() for v in variants.split(",")
                                                if v.strip())
    try:
        run_sensitivity(SensitivityOptions(
            out=out, settings=tuple(sets), seeds=tuple(seed_list), env=env, variants=names,
            workers=workers, n_boot=n_boot))
    except ValueError as err:
        _fail(str(err))
    typer.echo("\n" + (out / "sensitivity.md").read_text())
    typer.echo(f"table: {out}/sensitivity.csv, {out}/sensitivity.md; "
               f"figure: {out}/fig_sensitivity.png/.pdf")


@app.command("splits")
def splits_cmd() -> None:
    """Print the protocol's splits (train, validation, held-out test): settings, seeds, strata."""
    from toolkit.protocol import format_splits

    typer.echo(format_splits())


@app.command()
def figures(
    results_dir: Annotated[Path, typer.Argument(help="folder written by `sleepcruise evaluate`")],
) -> None:
    """Draw figures 4–6 and the trade-off figure from saved results (no simulation)."""
    from analysis.figures import fig_cloud, fig_late_rate, fig_tradeoff, fig_wakeup_rate
    from analysis.stats import controller_summary
    from toolkit.runner import load_results

    try:
        df = load_results(results_dir)
    except FileNotFoundError as err:
        _fail(str(err))
    summary = controller_summary(df)
    fig_dir = results_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    paths = fig_cloud(df, fig_dir / "fig4_cloud")
    paths += fig_late_rate(summary, fig_dir / "fig5_late_rate")
    paths += fig_wakeup_rate(summary, fig_dir / "fig6_wakeup_rate")
    fixed = sorted(
        (c for c in df.controller.unique() if c.startswith("actn:")),
        key=lambda c: float(c.split(":")[1]),
    )
    mpc = sorted(c for c in df.controller.unique() if c.startswith("mpc-osqp"))
    curves = {k: v for k, v in {"fixed levels": fixed, "mpc-osqp": mpc}.items() if len(v) > 1}
    paths += fig_tradeoff(summary, fig_dir / "fig_tradeoff", curves or None)
    typer.echo("\n".join(map(str, paths)))


@app.command()
def repro(
    figure: Annotated[
        list[str] | None,
        typer.Argument(
            help="figures to make: fig3 fig4 fig5 fig6 reward route timeseries (default: all)"
        ),
    ] = None,
    quick: Annotated[
        bool, typer.Option("--quick", help="small run (seconds) instead of the paper's scale")
    ] = False,
    out: Annotated[Path, typer.Option(help="results and figures folder")] = Path("results/paper"),
    workers: Annotated[int, typer.Option(help="parallel processes", min=1)] = 2,
    protocol: Annotated[str, typer.Option(
        help="agent protocol(s): generalisation (one model across the train settings, tested "
        "on the held-out test settings; joins the main table), paper (one model per setting, "
        "tested on other trips of it; its own table), both, or none")] = "generalisation",
) -> None:
    """Reproduce the paper's figures and print its claims with confidence intervals."""
    from toolkit.repro import PROTOCOLS, ReproOptions, run

    choices = {"none": (), "both": tuple(PROTOCOLS), **{p: (p,) for p in PROTOCOLS}}
    if protocol not in choices:
        _fail(f"--protocol {protocol!r}: allowed {', '.join(choices)}")
    try:
        run(ReproOptions(out=out, quick=quick, workers=workers, protocols=choices[protocol]),
            figure or None)
    except SystemExit as err:
        if err.code not in (0, None):
            _fail(str(err.code))
    sub = "quick" if quick else "full"
    typer.echo(f"\nfigures: {out}/{sub}/figures/")


@app.command("train")
def train_cmd(
    policy: Annotated[str, typer.Option(help="network: lstm | transformer | mlp")],
    out: Annotated[Path, typer.Option(help="run folder (train.json, logs, checkpoints, model/)")],
    iterations: Annotated[int, typer.Option(help="PPO iterations (paper: 2000)", min=1)] = 2000,
    n_steps: Annotated[int, typer.Option(help="env steps per update (paper: 20)", min=2)] = 20,
    setting: Annotated[int | None, typer.Option(help="traffic setting (one model per setting, "
                                                "the paper); default: the config's", min=0)
                       ] = None,
    settings: Annotated[str | None, typer.Option(
        help="multi-setting pool: comma-separated traffic settings, one drawn per episode "
        "(instead of --setting)")] = None,
    seed: Annotated[int, typer.Option(help="training seed", min=0)] = 0,
    lr: Annotated[float, typer.Option(help="Adam learning rate (paper: 1e-4)")] = 1e-4,
    gamma: Annotated[float, typer.Option(help="discount (paper: 0.99)")] = 0.99,
    data_regime: Annotated[str, typer.Option(
        help="fresh: a new trip each episode; pool: the paper's fixed pool of trips")] = "fresh",
    pool_size: Annotated[int, typer.Option(help="trips in the pool (paper: 100)", min=1)] = 100,
    pool_seed: Annotated[int, typer.Option(help="which pool of trips (independent of --seed)",
                                           min=0)] = 0,
    n_envs: Annotated[int, typer.Option(help="parallel envs (DummyVecEnv)", min=1)] = 1,
    n_epochs: Annotated[int, typer.Option(help="passes over each rollout per update",
                                          min=1)] = 10,
    batch_size: Annotated[int | None, typer.Option(
        help="minibatch in env steps; default: the whole rollout (n-steps × n-envs)", min=1)
    ] = None,
    log_std_init: Annotated[float | None, typer.Option(
        help="initial log σ of the Gaussian policy, normalised action units; default: "
        "TrainConfig's")
    ] = None,
    checkpoint_every: Annotated[int, typer.Option(help="iterations between checkpoints",
                                                  min=1)] = 100,
    keep_checkpoints: Annotated[int, typer.Option(help="checkpoints kept (the latest)",
                                                  min=1)] = 3,
    resume: Annotated[bool, typer.Option("--resume", help="continue from the last checkpoint "
                                         "(the settings must match the run's train.json)")
                      ] = False,
    config: ConfigOpt = None,
) -> None:
    """Train a PPO aggressiveness policy (paper §IV–V); the registry loads it as ppo-POLICY:OUT."""
    from controllers.ppo.config import make_train_config
    from controllers.ppo.train import train

    try:
        setting_list = (None if settings is None else
                        [int(k) for k in settings.replace(" ", "").split(",") if k])
    except ValueError:
        _fail(f"--settings {settings!r}: expected comma-separated integers, e.g. 0,5,7")
    try:
        train_config = make_train_config(
            policy=policy, iterations=iterations, n_steps=n_steps, setting=setting,
            settings=setting_list, seed=seed,
            lr=lr, gamma=gamma, data_regime=data_regime, pool_size=pool_size,
            pool_seed=pool_seed, n_envs=n_envs, n_epochs=n_epochs, batch_size=batch_size,
            checkpoint_every=checkpoint_every, keep_checkpoints=keep_checkpoints,
            env_config=_env_config(config),
            **({} if log_std_init is None else {"log_std_init": log_std_init}),
        )
        model_dir = train(train_config, out, resume=resume, progress=True)
    except (ValueError, FileExistsError) as err:
        _fail(str(err))
    typer.echo(f"model: {model_dir}  (use it as ppo-{policy}:{out})")


@bench_app.command("train")
def bench_train_cmd(
    iterations: Annotated[int, typer.Option(help="iterations timed per policy", min=2)] = 50,
    policies: Annotated[str, typer.Option(help="comma-separated policies")
                        ] = "lstm,transformer,mlp",
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """PPO training speed per policy, extrapolated to the paper's 2000 × 20 schedule."""
    from controllers.ppo.bench import bench_train

    res = bench_train(policies=tuple(p for p in policies.split(",") if p), iterations=iterations)
    if json_out:
        typer.echo(json.dumps(res))
        return
    for name, r in res.get("policies", res).items():
        if isinstance(r, dict) and "iterations_per_second" in r:
            typer.echo(f"{name:<12} {r['iterations_per_second']:6.2f} it/s   paper schedule "
                       f"{r['seconds_for_paper_schedule']:7.0f} s")


@bench_app.command("mpc")
def bench_mpc_cmd(
    sections: Annotated[int, typer.Option(help="sections driven per trip", min=1)] = 3,
    seeds: Annotated[str, typer.Option(help="trip seeds, e.g. 0-1")] = "0-1",
    level: Annotated[float, typer.Option(help="MPC trade-off level 0..10")] = 5.0,
    solvers: Annotated[str, typer.Option(help="MPCs, comma-separated")] = "mpc-osqp,mpc-casadi",
    replay: Annotated[bool, typer.Option(
        "--replay/--no-replay",
        help="also replay contexts recorded on a default trip through both MPCs: cold and "
             "warm solve times and the OSQP-vs-CasADi first-move check")
    ] = True,
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """MPCs in closed loop on default trips: sim-s per wall-s (autopilot as reference),
    decision and solve times (median, p95, max), fallbacks per 1000 decisions by category."""
    from toolkit.bench import bench_mpc_env

    if not 0.0 <= level <= 10.0:
        _fail(f"--level = {level}: allowed 0..10")
    names = tuple(x.strip() for x in solvers.split(",") if x.strip())
    unknown = sorted(set(names) - {"mpc-osqp", "mpc-casadi"})
    if unknown or not names:
        _fail(f"--solvers = {solvers!r}: allowed a comma-separated list of mpc-osqp, mpc-casadi")
    res = bench_mpc_env(solvers=names, n_sections=sections,
                        seeds=tuple(_int_list(seeds, "--seeds")), level=level,
                        progress=not json_out)
    if replay:
        from toolkit.mpc_bench import bench_mpc_replay

        res["replay"] = bench_mpc_replay(level=level)
    if json_out:
        typer.echo(json.dumps(res, default=float))
        return
    typer.echo(f"{'autopilot':<11} {res['autopilot']['sim_seconds_per_wall_second']:8.0f} "
               "sim-s/wall-s (reference)")
    for name in names:
        r = res[name]
        if "error" in r:
            typer.echo(f"{name:<11} failed: {r['error']}")
            continue
        d, sv = r["decision_ms"], r["solve_ms"]
        fb = ", ".join(f"{k} {v:.1f}" for k, v in r["fallbacks_per_1000_decisions"].items())
        typer.echo(f"{name:<11} {r['sim_seconds_per_wall_second']:8.1f} sim-s/wall-s; decision "
                   f"median {d['median']:.3f} ms, p95 {d['p95']:.3f} ms, max {d['max']:.1f} ms; "
                   f"solve median {sv['median']:.3f} ms, p95 {sv['p95']:.3f} ms over "
                   f"{r['solves']} solves; fallbacks per 1000 decisions: {fb}")
    if replay:
        fm = res["replay"]["first_move"]
        typer.echo(f"first move |OSQP − CasADi| on recorded trip problems: {fm}")


@app.command("controllers")
def list_controllers() -> None:
    """List the registered controller names and their spec syntax."""
    from controllers.registry import available

    for name, text in available().items():
        typer.echo(f"{name:<16} {text}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
