"""The ``sleepcruise`` command line.

It speaks to people: a user error (bad flag value, spec, file or config) is one line on
stderr starting ``error:`` and a non-zero exit (2); anything unexpected is one line too
(exit 1). ``sleepcruise --debug COMMAND`` shows the full traceback instead.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

try:  # typer >= 0.2x parses with its own copy of click
    from typer._click import exceptions as _cx
except ImportError:  # older typer: click itself
    from click import exceptions as _cx

from envs.config import ConfigError, load_config_file

#: Exceptions that are the user's to fix (bad values, files, configs): exit 2, their message.
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError,
               IsADirectoryError, PermissionError, ImportError)
_STATE = {"debug": False}


def one_line(msg: str) -> str:
    """A (possibly multi-line) message as one line: ``head: a; b`` for ``head:\n a\n b``."""
    lines = [ln.strip() for ln in str(msg).splitlines() if ln.strip()]
    if not lines:
        return ""
    head, rest = lines[0], lines[1:]
    if not rest:
        return head
    return f"{head} {'; '.join(rest)}" if head.endswith(":") else "; ".join(lines)


def _error(msg: str, code: int) -> typer.Exit:
    typer.secho(f"error: {one_line(msg)}", fg=typer.colors.RED, err=True)
    return typer.Exit(code)


class _ErrorBoundary(TyperGroup):
    """Turns every exception of a command into one ``error:`` line (``--debug``: traceback)."""

    def make_context(self, info_name: str | None, args: list[str], parent: Any = None,
                     **extra: Any) -> Any:
        """Parse the top-level flags; a bad one is one line too."""
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except getattr(_cx, "NoArgsIsHelpError", ()):
            raise
        except _cx.UsageError as err:
            if "--debug" in args:
                raise
            raise _error(f"{err.format_message()} (see `sleepcruise --help`)", 2) from None

    def invoke(self, ctx: typer.Context) -> Any:
        try:
            return super().invoke(ctx)
        except getattr(_cx, "NoArgsIsHelpError", ()):
            raise
        except _cx.UsageError as err:  # a bad or missing flag of a command
            if _STATE["debug"]:
                raise
            where = err.ctx.command_path if err.ctx is not None else ctx.command_path
            raise _error(f"{err.format_message()} (see `{where} --help`)", 2) from None
        except (_cx.ClickException, typer.Exit, typer.Abort):
            raise
        except KeyboardInterrupt:
            if _STATE["debug"]:
                raise
            raise _error("interrupted", 130) from None
        except USER_ERRORS as err:
            if _STATE["debug"]:
                raise
            raise _error(str(err) or type(err).__name__, 2) from None
        except Exception as err:
            if _STATE["debug"]:
                raise
            raise _error(f"internal error ({type(err).__name__}: {err}); rerun with "
                         "`sleepcruise --debug ...` for the traceback", 1) from None


app = typer.Typer(
    cls=_ErrorBoundary,
    help="sleepcruise: compare cruise controllers that keep an infant asleep yet on schedule.",
    no_args_is_help=True,
    add_completion=False,
)
bench_app = typer.Typer(
    help="Benchmarks; each prints its figures (or one JSON object).", no_args_is_help=True
)
app.add_typer(bench_app, name="bench")


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"sleepcruise {version('sleepcruise')}")
        except PackageNotFoundError:
            typer.echo("sleepcruise (not installed; version unknown)")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option(
        "--version", callback=_version, is_eager=True, help="print the version and exit")
    ] = False,
    debug: Annotated[bool, typer.Option(
        "--debug", help="on an error, show the full traceback instead of one line")
    ] = False,
) -> None:
    """sleepcruise: compare cruise controllers that keep an infant asleep yet on schedule."""
    _STATE["debug"] = debug


ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="env config file (JSON or TOML) with EnvConfig fields"),
]


def _fail(msg: str) -> None:
    raise _error(msg, 2)


def _env_config(config: Path | None):
    """The env config of ``--config FILE`` (default: EnvConfig's defaults); a bad file or
    field is one line naming the file, the key, the value and what is allowed."""
    from pydantic import ValidationError

    from envs.config import EnvConfig, make_env_config
    from toolkit.experiment import format_error

    try:
        data = load_config_file(config) if config else None
        if isinstance(data, dict):
            EnvConfig.model_validate(data)  # for the message; make_env_config builds it
        return make_env_config(data)
    except ValidationError as err:
        _fail(format_error(err, f"--config {config}", EnvConfig))
    except ConfigError as err:
        _fail(f"--config: {err}")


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
    from envs.gym.env import SleepCruiseEnv
    from envs.gym.reward import late_rate

    if not 0.0 <= level <= 10.0:
        _fail(f"--level = {level}: allowed 0..10")
    cfg = _env_config(config)
    if setting is not None:
        from envs.config import make_env_config

        try:
            cfg = make_env_config(cfg, traffic__setting_index=setting)
        except ConfigError as err:
            _fail(f"--setting = {setting}: {one_line(str(err))}")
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
    backend: Annotated[
        str, typer.Option(help="sim.backend: numba (built-in) or sumo (extra [sumo])")
    ] = "numba",
    setting: Annotated[int | None, typer.Option(
        help="traffic setting of the trips (its road class, traffic, …); default: the "
        "default config's (a smooth road)", min=0)] = None,
) -> None:
    """Simulation speed: simulated seconds per wall second, env step and reset times."""
    from toolkit.bench.sim import bench_sim

    if backend not in ("numba", "sumo"):
        raise typer.BadParameter(f"--backend {backend!r}: allowed numba, sumo")
    res = bench_sim(n_trips=trips, seed=seed, progress=not json_out, backend=backend,
                    setting=setting)
    if json_out:
        typer.echo(json.dumps(res))
        return
    typer.echo(
        f"simulated seconds per wall second: {res['sim_seconds_per_wall_second']:,.0f} "
        f"({res['backend']}, {res['vehicles_mean']:.1f} vehicles around the ego)"
    )
    if "reference" in res:
        ref = res["reference"]
        typer.echo(
            f"  reference (built-in, same trips): {ref['sim_seconds_per_wall_second']:,.0f} "
            f"({ref['vehicles_mean']:.1f} vehicles)"
        )
    typer.echo(
        f"env step (one section):            median {res['env_step_ms_median']:.2f} ms, "
        f"p95 {res['env_step_ms_p95']:.2f} ms over {res['env_steps']} steps"
    )


def _int_list(text: str, flag: str) -> list[int]:
    """'0-4,7' → [0,1,2,3,4,7]; empty or descending ranges, repeated entries and lists of more
    than :data:`toolkit.experiment.MAX_LIST_ENTRIES` are refused, naming the flag."""
    from toolkit.experiment import ExperimentError, parse_int_list

    try:
        return parse_int_list(text, flag)
    except ExperimentError as err:
        _fail(str(err))
    raise AssertionError  # unreachable: _fail raises


#: Experiment keys → the evaluate flags that give them (for error messages).
_FLAG_KEYS = {"controllers": "--controllers", "settings": "--settings", "seeds": "--seeds",
              "env_config": "--config"}


def _check_ray() -> None:
    """``--ray`` needs Ray: say which extra installs it, before any work starts."""
    try:
        import ray  # noqa: F401
    except ImportError:
        _fail("--ray needs Ray, which is not installed: pip install 'sleepcruise[ray]'")


@app.command()
def evaluate(
    controllers: Annotated[
        str | None, typer.Option(help="controller specs, comma-separated (see `sleepcruise "
                                 "controllers`); default actn:2,actn:8,rand")
    ] = None,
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
    experiment: Annotated[
        Path | None,
        typer.Option("--experiment", help="experiment file (TOML/JSON: controllers, settings, "
                     "seeds, env_config and a runner table; see experiments/example.toml) or "
                     "a run's manifest.json to rerun it; --out/--workers/--ray override its "
                     "runner"),
    ] = None,
    out: Annotated[Path | None, typer.Option(
        help="results folder (re-running resumes); default results/evaluate")] = None,
    config: ConfigOpt = None,
    workers: Annotated[int | None, typer.Option(help="parallel processes; default 2",
                                                min=1)] = None,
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
    from toolkit.experiment import (
        check_runnable,
        load_experiment,
        make_experiment,
        manifest_drift,
    )
    from toolkit.runner import run_comparison

    if experiment is not None:
        given = [f for f, v in (("--controllers", controllers), ("--settings", settings),
                                ("--seeds", seeds), ("--split", split), ("--config", config),
                                ("--plugin", plugin)) if v]
        if given:
            _fail(f"--experiment holds the experiment: leave out {', '.join(given)} (only "
                  "--out, --workers and --ray may override it)")
        exp = load_experiment(experiment)
        drift = manifest_drift(experiment, exp)
        if drift:
            typer.secho(f"warning: {drift}", fg=typer.colors.YELLOW, err=True)
    else:
        from controllers.registry import split_specs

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
        env = _env_config(config)
        specs = split_specs(controllers or "actn:2,actn:8,rand")
        exp = make_experiment(
            {"controllers": specs, "settings": sets, "seeds": seed_list,
             "env_config": env.model_dump(mode="json"),
             "runner": {"plugins": list(plugin or ())}},
            source="", keys=_FLAG_KEYS)
    overrides = {k: v for k, v in (("out", out), ("workers", workers), ("ray", ray))
                 if v is not None}
    if overrides:
        exp = exp.model_copy(update={"runner": exp.runner.model_copy(update=overrides)})
    if exp.runner.ray is not None:
        _check_ray()
    check_runnable(exp, str(experiment) if experiment else "", _FLAG_KEYS)
    r = exp.runner
    df = run_comparison(
        list(exp.controllers),
        list(exp.settings),
        list(exp.seeds),
        r.out,
        env_config=exp.env_config,
        workers=r.workers,
        keep_records=r.keep_records,
        ray_address=r.ray,
        plugins=tuple(r.plugins),
    )
    print_claims(df)
    o = r.out
    typer.echo(f"\nresults: {o}/results.parquet, {o}/results.csv, {o}/summary.csv, "
               f"{o}/manifest.json (rerun: --experiment {o}/manifest.json)")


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


@app.command("diagnose")
def diagnose(
    out: Annotated[Path, typer.Option(help="results folder: PPO runs, diagnosis.csv, figures/ "
                                      "(re-running resumes every run)")] = Path(
                                          "results/diagnosis"),
    policy: Annotated[str, typer.Option(help="network diagnosed: transformer, lstm or mlp")] = (
        "transformer"),
    reference: Annotated[str, typer.Option(
        help="network trained under the default set-up beside it ('none': no reference)")] = (
        "lstm"),
    seeds: Annotated[int, typer.Option(help="training seeds per set-up", min=1)] = 5,
    iterations: Annotated[int, typer.Option(
        help="PPO iterations of each run (the paper's schedule: 2000 × 20 sections)",
        min=1)] = 2000,
    long_iterations: Annotated[int, typer.Option(
        help="the default set-up's runs continued to this many iterations (0: none)",
        min=0)] = 4000,
    variants: Annotated[str | None, typer.Option(
        help="comma-separated set-ups at the paper's schedule (default: default, sigma-narrow "
             "(initial log σ −2.5), lr-3e-5, entropy-0.01)")] = None,
    early_variants: Annotated[str, typer.Option(
        help="comma-separated set-ups trained for --early-iterations only, a mechanism test "
             "('none': no such runs); separate-extractors: actor and critic without a shared "
             "feature extractor; output-scaled: the Transformer's output features × "
             "1/sqrt(128)")] = "separate-extractors,output-scaled",
    early_iterations: Annotated[int, typer.Option(
        help="PPO iterations of the early runs", min=1)] = 500,
    map_kind: Annotated[str, typer.Option(
        "--map", help="the map of training and evaluation: town07 (the generated maps, as "
        "the README's Fig. 3 agents) or carla-town07")] = "town07",
    trip_settings: Annotated[int, typer.Option(
        help="held-out test settings each agent drives", min=1, max=10)] = 10,
    trip_seeds: Annotated[int, typer.Option(
        help="held-out test seeds per setting", min=1, max=10)] = 3,
    stages: Annotated[str, typer.Option(
        help="comma-separated stages: train, evaluate, figure")] = "train,evaluate,figure",
    workers: Annotated[int, typer.Option(help="parallel processes", min=1)] = 2,
) -> None:
    """Why does an agent collapse to one level? Train a network on Fig. 3's set-up for several
    seeds under a small grid (initial σ, learning rate, entropy bonus) and a longer schedule,
    drive every agent on held-out trips, and report its level, rates and raw policy mean."""
    from toolkit.diagnosis import GRID_VARIANTS, DiagnosisOptions, run_diagnosis, summary

    names = GRID_VARIANTS if variants is None else tuple(
        v.strip() for v in variants.split(",") if v.strip())
    early = () if early_variants == "none" else tuple(
        v.strip() for v in early_variants.split(",") if v.strip())
    try:
        opts = DiagnosisOptions(out=out, policy=policy,
                                reference=None if reference == "none" else reference,
                                seeds=seeds, iterations=iterations,
                                long_iterations=long_iterations, variants=names,
                                early_variants=early, early_iterations=early_iterations,
                                map_kind=map_kind,
                                workers=workers, trip_settings=trip_settings,
                                trip_seeds=trip_seeds)
        paths = run_diagnosis(opts, tuple(s.strip() for s in stages.split(",") if s.strip()))
    except ValueError as err:
        _fail(str(err))
    csv = out / "diagnosis.csv"
    if csv.is_file():
        import pandas as pd

        typer.echo(summary(pd.read_csv(csv)).to_string(
            index=False, float_format=lambda x: f"{x:.3f}"))
    scale = out / "feature_scale.json"
    if scale.is_file():
        for net, v in json.loads(scale.read_text()).items():
            typer.echo(f"untrained {net}: features |f|_1 {v['l1']:.1f}, |f|_2 {v['l2']:.2f} "
                       f"(mean over {v['decisions']} decisions of one held-out trip)")
    typer.echo("\n".join(map(str, paths)))


@app.command("compare")
def compare_cmd(
    base: Annotated[Path, typer.Argument(help="results folder of the reference run")],
    changed: Annotated[Path, typer.Argument(
        help="results folder of the changed run (e.g. the same experiment with wearable "
        "faults)")],
    metrics: Annotated[str, typer.Option(
        help="comma-separated per-trip metrics (columns of results.csv)")
    ] = "late_rate_route,woke,accumulated_reward",
    out: Annotated[Path | None, typer.Option(help="also write the table as CSV here")] = None,
) -> None:
    """Every controller of both runs: CHANGED − BASE per metric, paired on the trips both
    drove, with two-way cluster bootstrap intervals (McNemar's test too for woke)."""
    from analysis.regret import between_runs
    from envs.io import atomic_write_text
    from toolkit.runner import load_results

    try:
        a, b = load_results(base), load_results(changed)
    except FileNotFoundError as err:
        _fail(str(err))
    names = [m for m in metrics.split(",") if m]
    missing = [m for m in names if m not in a.columns or m not in b.columns]
    if missing:
        _fail(f"--metrics = {metrics!r}: {missing} not in both results; allowed columns: "
              f"{', '.join(sorted(set(a.columns) & set(b.columns)))}")
    try:
        table = between_runs(a, b, names)
    except ValueError as err:
        _fail(str(err))
    typer.echo(table.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    if out is not None:
        atomic_write_text(out, table.to_csv(index=False))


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
    from analysis.figures import (
        fig_cloud,
        fig_late_rate,
        fig_tradeoff,
        fig_wakeup_rate,
        tradeoff_curves,
    )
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
    curves = tradeoff_curves(df.controller.unique())
    paths += fig_tradeoff(summary, fig_dir / "fig_tradeoff", curves or None)
    typer.echo("\n".join(map(str, paths)))


#: What `repro --quick` shortens (tests/test_cli.py checks it against toolkit.repro's
#: quick_description(), which reads the scale itself; kept literal so `--help` stays fast).
REPRO_QUICK_HELP = ("small run instead of the paper's scale: routes 1.5 km, results on 2 test "
                    "settings × 3 seeds (6 trips in Fig. 4), the constant baseline tuned on 4 "
                    "trips, PPO agents 30 iterations × 2 seeds, no nonlinear MPC")
#: The stages of `repro` (toolkit.repro.stage_names(), checked by tests/test_cli.py).
REPRO_STAGES = ("fig3", "fig4", "fig5", "fig6", "reward", "route", "timeseries", "regret",
                "claims", "protocols")


@app.command()
def repro(
    figure: Annotated[
        list[str] | None,
        typer.Argument(
            help=f"stages to run, only these: {' '.join(REPRO_STAGES)} (default: all). fig3 "
            "trains (or reuses) the PPO agents; fig4-6 and timeseries run (or resume) the "
            "evaluation and print the claims; reward and route need neither",
            show_default=False,
        ),
    ] = None,
    quick: Annotated[bool, typer.Option("--quick", help=REPRO_QUICK_HELP)] = False,
    out: Annotated[Path, typer.Option(help="results and figures folder (a quick/ or full/ "
                                      "subfolder is used; quick-generated/ or full-generated/ "
                                      "with --map town07)")] = Path("results/paper"),
    map_kind: Annotated[str, typer.Option(
        "--map", help="the map: carla-town07 (CARLA's Town07, as the paper drove) or town07 "
        "(the generated Town07-like maps, a scenario family for generalisation)")] = (
        "carla-town07"),
    workers: Annotated[int, typer.Option(help="parallel processes", min=1)] = 2,
    protocol: Annotated[str, typer.Option(
        help="agent protocol(s): generalisation (one model across the train settings, tested "
        "on the held-out test settings; joins the main table), paper (one model per setting, "
        "tested on other trips of it; its own table), both, or none")] = "generalisation",
    oracle: Annotated[bool, typer.Option(
        "--oracle/--no-oracle",
        help="join the clairvoyant bound (a beam search that sees each trip's future, ~10 s "
        "a trip) to the comparison; the regret stage measures every controller against it")
    ] = True,
    retrain: Annotated[bool, typer.Option(
        "--retrain", help="train the generalisation agents instead of reusing the shipped "
        "ones (ppo-lstm:gen, ppo-transformer:gen; paper scale on the map they were trained "
        "on only)")] = False,
) -> None:
    """Reproduce the paper's figures and print its claims with confidence intervals."""
    from toolkit.repro import PROTOCOLS, ReproOptions, check_map, check_request, run

    try:
        check_map(map_kind)
    except ValueError as err:
        _fail(f"--{err}")
    choices = {"none": (), "both": tuple(PROTOCOLS), **{p: (p,) for p in PROTOCOLS}}
    if protocol not in choices:
        _fail(f"--protocol = {protocol!r}: allowed {', '.join(choices)}")
    try:
        check_request(figure, choices[protocol])
    except ValueError as err:
        _fail(str(err))
    if not oracle and "regret" in (figure or []):
        _fail("the regret stage needs the bound: drop --no-oracle")
    paths = run(ReproOptions(out=out, quick=quick, workers=workers, map_kind=map_kind,
                             protocols=choices[protocol], oracle=oracle, retrain=retrain),
                figure or None)
    if paths:
        folders = sorted({str(Path(p).parent) for p in paths})
        typer.echo(f"\nwrote {len(paths)} file(s) in {', '.join(folders)}")
    else:
        typer.echo("\nwrote no files (the stages named only print)")


def _opt(help_text: str, **kw: Any) -> Any:
    return typer.Option(help=help_text, **kw)


def _check_device(device: str) -> None:
    """``--device``: cpu, cuda, cuda:N or mps, and available here (before training starts)."""
    import re

    if not re.fullmatch(r"cpu|cuda(:\d+)?|mps", device):
        _fail(f"--device = {device!r}: allowed cpu, cuda, cuda:N or mps")
    if device == "cpu":
        return
    import torch

    if device == "mps":
        if not torch.backends.mps.is_available():
            _fail("--device = 'mps': no MPS device on this machine; use --device cpu")
        return
    n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    index = int(device.partition(":")[2] or 0)
    if index >= n:
        _fail(f"--device = {device!r}: this machine has {n} CUDA device(s)"
              + ("; use --device cpu" if n == 0 else f"; allowed cuda:0..cuda:{n - 1}"))


def _train_base(train_config: Path | None, policy: str | None) -> dict[str, Any]:
    """The training fields of ``--train-config FILE`` (:meth:`TrainConfig.from_file`; a file
    without ``policy`` takes ``--policy``), as a dict the flags then override."""
    from controllers.ppo.config import TrainConfig, make_train_config

    if train_config is None:
        return {}
    raw = load_config_file(train_config)  # a missing or unreadable file: ConfigError, named
    if isinstance(raw, dict) and "policy" not in raw:
        if policy is None:
            _fail(f"--train-config {train_config}: no 'policy' key; add one or give --policy")
        try:
            cfg = make_train_config({**raw, "policy": policy})
        except ConfigError as err:
            _fail(f"training config file {str(train_config)!r}: {err}")
    else:
        cfg = TrainConfig.from_file(train_config)
    return {k: getattr(cfg, k) for k in (*raw, "policy") if k in TrainConfig.model_fields}


@app.command("train")
def train_cmd(
    out: Annotated[Path, typer.Option(help="run folder (train.json, logs/ with TensorBoard "
                                      "events, checkpoints, model/)")],
    policy: Annotated[str | None, _opt("network: lstm | transformer | mlp (or the "
                                       "--train-config file's)")] = None,
    train_config: Annotated[Path | None, typer.Option(
        "--train-config", help="training config file (TOML/JSON) of TrainConfig fields, e.g. "
        "a run's train.json; the flags below override it")] = None,
    iterations: Annotated[int | None, _opt("PPO iterations (default / paper: 2000)",
                                           min=1)] = None,
    n_steps: Annotated[int | None, _opt("env steps per update (default / paper: 20)",
                                        min=2)] = None,
    setting: Annotated[int | None, _opt("traffic setting (one model per setting, the paper); "
                                        "default: the config's", min=0)] = None,
    settings: Annotated[str | None, _opt(
        "multi-setting pool: traffic settings, e.g. 0,5,7 or 0-4, one drawn per episode "
        "(instead of --setting)")] = None,
    seed: Annotated[int | None, _opt("training seed (default 0)", min=0)] = None,
    lr: Annotated[float | None, _opt("Adam learning rate (default / paper: 1e-4)")] = None,
    gamma: Annotated[float | None, _opt("discount (default / paper: 0.99)")] = None,
    data_regime: Annotated[str | None, _opt(
        "fresh (default): a new trip each episode; pool: the paper's fixed pool of trips")
    ] = None,
    pool_size: Annotated[int | None, _opt("trips in the pool (default / paper: 100)",
                                          min=1)] = None,
    pool_seed: Annotated[int | None, _opt("which pool of trips (independent of --seed; "
                                          "default 0)", min=0)] = None,
    n_envs: Annotated[int | None, _opt("parallel envs (default 1)", min=1)] = None,
    n_epochs: Annotated[int | None, _opt("passes over each rollout per update (default 10)",
                                         min=1)] = None,
    batch_size: Annotated[int | None, _opt(
        "minibatch in env steps; default: the whole rollout (n-steps × n-envs)", min=1)
    ] = None,
    log_std_init: Annotated[float | None, _opt(
        "initial log σ of the Gaussian policy, normalised action units (default -1.5)")
    ] = None,
    ent_coef: Annotated[float | None, _opt("entropy bonus coefficient, 0..1 (default 0)")
                        ] = None,
    clip_range: Annotated[float | None, _opt("PPO clip range of the probability ratio, "
                                             "(0, 1] (default 0.2)")] = None,
    gae_lambda: Annotated[float | None, _opt("GAE λ, 0..1 (default 0.95)")] = None,
    vf_coef: Annotated[float | None, _opt("value-loss coefficient, 0..10 (default 0.5)")
                       ] = None,
    max_grad_norm: Annotated[float | None, _opt("gradient-norm clip (default 0.5)")] = None,
    low_level: Annotated[str | None, _opt(
        "controller spec in the longitudinal seat under the agent, e.g. mpc-osqp or "
        "mpc-casadi:horizon=6 (the MPC plans at each level the agent picks); default: the "
        "autopilot")] = None,
    device: Annotated[str | None, _opt("torch device: cpu (default), cuda, cuda:N, mps")
                      ] = None,
    checkpoint_every: Annotated[int | None, _opt("iterations between checkpoints "
                                                 "(default 100)", min=1)] = None,
    keep_checkpoints: Annotated[int | None, _opt("checkpoints kept, the latest (default 3)",
                                                 min=1)] = None,
    resume: Annotated[bool, typer.Option("--resume", help="continue from the last checkpoint "
                                         "(the settings must match the run's train.json)")
                      ] = False,
    config: ConfigOpt = None,
) -> None:
    """Train a PPO aggressiveness policy (paper §IV–V); the registry loads it as ppo-POLICY:OUT.

    Hyper-parameters come from --train-config FILE (if given), then the flags; TensorBoard
    logs go to OUT/logs/ (tensorboard --logdir OUT/logs)."""
    from controllers.ppo.config import make_train_config

    fields = _train_base(train_config, policy)
    flags = {
        "policy": policy, "iterations": iterations, "n_steps": n_steps, "seed": seed,
        "lr": lr, "gamma": gamma, "data_regime": data_regime, "pool_size": pool_size,
        "pool_seed": pool_seed, "n_envs": n_envs, "n_epochs": n_epochs,
        "batch_size": batch_size, "log_std_init": log_std_init, "ent_coef": ent_coef,
        "clip_range": clip_range, "gae_lambda": gae_lambda, "vf_coef": vf_coef,
        "max_grad_norm": max_grad_norm, "low_level": low_level, "device": device,
        "checkpoint_every": checkpoint_every, "keep_checkpoints": keep_checkpoints,
    }
    fields.update({k: v for k, v in flags.items() if v is not None})
    if setting is not None and settings is not None:
        _fail("--setting and --settings: give one setting or a multi-setting pool, not both")
    if setting is not None:
        fields.update(setting=setting, settings=None)
    if settings is not None:
        fields.update(settings=_int_list(settings, "--settings"), setting=None)
    if config is not None:
        fields["env_config"] = _env_config(config)
    if "policy" not in fields:
        _fail("--policy is required (lstm | transformer | mlp), or a --train-config file "
              "with a 'policy' key")
    try:
        train_config_obj = make_train_config(**fields)
    except ConfigError as err:
        _fail(str(err).replace("invalid training configuration:",
                               "invalid training configuration (flags / --train-config):"))
    _check_device(train_config_obj.device)
    from controllers.ppo.train import train

    try:
        model_dir = train(train_config_obj, out, resume=resume, progress=True)
    except FileExistsError:
        _fail(f"--out {out} already holds a training run (train.json): pass --resume to "
              "continue it, or choose another --out")
    typer.echo(f"model: {model_dir}  (use it as ppo-{train_config_obj.policy}:{out}; "
               f"TensorBoard: tensorboard --logdir {out}/logs)")


@bench_app.command("train")
def bench_train_cmd(
    iterations: Annotated[int, typer.Option(help="iterations timed per policy", min=2)] = 50,
    policies: Annotated[str, typer.Option(help="comma-separated policies")
                        ] = "lstm,transformer,mlp",
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """PPO training speed per policy, extrapolated to the paper's 2000 × 20 schedule."""
    from toolkit.bench.train import bench_train

    res = bench_train(policies=tuple(p for p in policies.split(",") if p), iterations=iterations)
    if json_out:
        typer.echo(json.dumps(res))
        return
    for name, r in res.get("policies", res).items():
        if isinstance(r, dict) and "iterations_per_second" in r:
            typer.echo(f"{name:<12} {r['iterations_per_second']:6.2f} it/s   paper schedule "
                       f"{r['seconds_for_paper_schedule']:7.0f} s")


@bench_app.command("oracle")
def bench_oracle_cmd(
    seeds: Annotated[str, typer.Option(help="trip seeds, e.g. 0-1")] = "0-1",
    setting: Annotated[int, typer.Option(help="traffic setting of the trips", min=0,
                                         max=9999)] = 0,
    beam: Annotated[int, typer.Option(help="nodes kept per section", min=1, max=4096)] = 8,
    levels: Annotated[int, typer.Option(
        help="candidate levels per section, evenly spaced over 0..10", min=2, max=101)] = 11,
    objective: Annotated[str, typer.Option(help="reward (the paper's return) or late")
                         ] = "reward",
    refine: Annotated[int, typer.Option(
        help="local-search passes after the beam, each halving the level step", min=0, max=6)
    ] = 3,
    convergence: Annotated[bool, typer.Option(
        help="also search with the beam doubled and the level grid refined (x3 the time)")
    ] = True,
    json_out: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Clairvoyant bound: seconds per default trip (target <= 30 s) and its relative change
    when the beam doubles or the level grid is refined (converged: < 1 %)."""
    from toolkit.bench.oracle import bench_oracle

    if objective not in ("reward", "late"):
        _fail(f"--objective = {objective!r}: allowed reward, late")
    res = bench_oracle(seeds=tuple(_int_list(seeds, "--seeds")), setting=setting, beam=beam,
                       levels=levels, objective=objective, refine=refine,
                       convergence=convergence)
    if json_out:
        typer.echo(json.dumps(res))
        return
    typer.echo(f"bound: {res['seconds_per_trip_median']:.1f} s per trip (median; max "
               f"{res['seconds_per_trip_max']:.1f} s; target <= 30 s)")
    for name in ("beam_x2", "levels_x2"):
        change = res.get(f"{name}_max_rel_change")
        if change is not None:
            typer.echo(f"{name}: bound changes by at most {100 * change:.2f} %")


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
    from toolkit.bench.mpc import bench_mpc_env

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
        from toolkit.bench.mpc_replay import bench_mpc_replay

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


@app.command("soak")
def soak_cmd(
    trips: Annotated[int, typer.Option("--trips", help="random trips to drive", min=1)] = 200,
    seed: Annotated[int, typer.Option("--seed", help="seed of the draws", min=0)] = 0,
    json_out: Annotated[bool, typer.Option("--json", help="print the counts as JSON")] = False,
) -> None:
    """Drive random valid configurations and count what must never happen.

    Each trip draws (from --seed and its index) a third default traffic, a third a traffic
    setting 0–9,999, a third custom traffic, vehicle and autopilot values in their validated
    ranges; dt from {0.01, 0.02, 0.05, 0.1} s (one in five from 0.0125–0.08 s); a 200–1,200 m
    route with checkpoints every 50–400 m; wearable faults in one trip in five; the built-in
    autopilot at a random level per section. Counts: ego and traffic–traffic collisions,
    sections cut at sim.max_section_time_s (stuck), ticks in which the ego moved backwards,
    trips with NaN, exceptions; and the drawn configurations refused at validation
    (docs/robustness.md). Exit status 1 if any count of a failure is not zero.
    """
    from toolkit.soak import soak

    counts = soak(trips, seed)
    out = counts.as_dict()
    if json_out:
        typer.echo(json.dumps(out))
    else:
        for key, value in out.items():
            if key != "failures":
                typer.echo(f"  {key:20s} {value}")
        for f in out["failures"]:
            if f["kind"] != "refused":
                typer.echo(f"  trip {f['trip']}: {f['kind']} {f.get('counts', f.get('why'))}")
    if not counts.ok():
        raise typer.Exit(1)


@app.command("controllers")
def list_controllers() -> None:
    """List the registered controller names and their spec syntax."""
    from controllers.registry import available

    for name, text in available().items():
        typer.echo(f"{name:<16} {text}")


@app.command("show")
def show_cmd(
    results_dir: Annotated[Path, typer.Argument(help="a results folder of `sleepcruise evaluate`")],
    trip: Annotated[
        str,
        typer.Option(
            help="the trip, as the results table names it: CONTROLLER/SETTING/SEED "
            "(controller label or spec; setting 'none' without one; '*' for any), or a "
            "record's file stem"
        ),
    ],
    out: Annotated[Path, typer.Option(help="video file to write: .mp4 or .gif")],
    fps: Annotated[float, typer.Option(help="frames per second of video", min=1, max=60)] = 10.0,
    speedup: Annotated[
        float, typer.Option(help="trip seconds per video second", min=0.1, max=1000)
    ] = 10.0,
) -> None:
    """Write a video of a recorded trip (from its saved per-tick trip record)."""
    from toolkit.show import show

    try:
        saved, n = show(results_dir, trip, out, fps=fps, speedup=speedup)
    except (ValueError, FileNotFoundError) as err:
        _fail(str(err))
    typer.echo(f"{out}: {n} frames of trip {saved.name} ({n / fps:.1f} s at {fps:g} fps)")


maps_app = typer.Typer(help="Road maps: import OpenDRIVE networks.", no_args_is_help=True)
app.add_typer(maps_app, name="maps")


@maps_app.command("import")
def maps_import_cmd(
    xodr: Annotated[Path, typer.Argument(help="an OpenDRIVE (.xodr) file")],
    out: Annotated[Path, typer.Option(help="map file to write (JSON, map format version 2)")],
    name: Annotated[str | None, typer.Option(help="map name; default: the file's stem")] = None,
) -> None:
    """Convert an OpenDRIVE road network into a map file (needs `pip install sleepcruise[carla]`);
    use it with map.kind = "file", map.path = OUT."""
    from envs.maps.mapfile import save_map
    from envs.maps.opendrive import import_opendrive

    lane_map = import_opendrive(xodr, name)
    save_map(lane_map, out)
    n_sig = len({t.node for t in lane_map.turns if t.control == "signal"})
    typer.echo(
        f"{out}: map {lane_map.name!r}: {len(lane_map.nodes)} nodes, {len(lane_map.edges)} "
        f"roads, {len(lane_map.turns)} turns, {n_sig} signalised junctions"
    )


def main() -> None:
    app()


if __name__ == "__main__":
    main()
