"""``sleepcruise evaluate``: controllers on the same trips, from flags or an experiment file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.errors import fail
from toolkit.cli.options import (
    DEFAULT_MAP,
    ConfigOpt,
    MapOpt,
    env_config,
    int_list,
    map_line,
    sets_map,
    with_map,
)

#: Experiment keys → the evaluate flags that give them (for error messages).
_FLAG_KEYS = {"controllers": "--controllers", "settings": "--settings", "seeds": "--seeds",
              "env_config": "--config"}
#: What the runner's pre-flight calls its inputs (toolkit.preflight): the flags that give them.
_FLAG_NAMES = {"out": "--out", "ray": "--ray", "controllers": "--controllers",
               "env_config": "--config"}


def _given(value: str | None, flag: str) -> str | None:
    """A flag's text; an empty or blank one is refused (it must not mean the default)."""
    if value is not None and not value.strip():
        fail(f"{flag} = {value!r}: empty; give a value or leave {flag} out for the default")
    return value


def _check_ray() -> None:
    """``--ray`` needs Ray: say which extra installs it, before any work starts."""
    try:
        import ray  # noqa: F401
    except ImportError:
        fail("--ray needs Ray, which is not installed: pip install 'sleepcruise[ray]'")


def _names(experiment: Path | None, config: Path | None, out: Path | None,
           ray: str | None) -> dict[str, str]:
    """What the pre-flight's messages call each input: the flag, or the experiment file's key."""
    if experiment is None:
        return {**_FLAG_NAMES, "env_config": f"--config {config}" if config else "--config"}
    src = f"--experiment {experiment}:"
    return {"controllers": f"{src} controllers", "env_config": f"{src} env_config",
            "out": "--out" if out is not None else f"{src} runner.out",
            "ray": "--ray" if ray is not None else f"{src} runner.ray"}


def _experiment_sets_map(path: Path) -> bool:
    """Whether the experiment file (or manifest) at ``path`` sets its env config's map (a
    manifest always does: it holds the whole env config)."""
    from envs.config import load_config_file

    data = load_config_file(path)  # read already by load_experiment: a dict
    return sets_map(data.get("env_config"))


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
                     "runner, --map its env_config's map"),
    ] = None,
    out: Annotated[Path | None, typer.Option(
        help="results folder (re-running resumes); default results/evaluate")] = None,
    config: ConfigOpt = None,
    map_kind: MapOpt = DEFAULT_MAP,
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

    controllers, settings, seeds = (_given(v, f) for v, f in (
        (controllers, "--controllers"), (settings, "--settings"), (seeds, "--seeds")))
    if experiment is not None:
        given = [f for f, v in (("--controllers", controllers), ("--settings", settings),
                                ("--seeds", seeds), ("--split", split), ("--config", config),
                                ("--plugin", plugin)) if v]
        if given:
            fail(f"--experiment holds the experiment: leave out {', '.join(given)} (only "
                 "--out, --workers, --ray and --map may override it)")
        exp = load_experiment(experiment)
        drift = manifest_drift(experiment, exp)
        if drift:
            typer.secho(f"warning: {drift}", fg=typer.colors.YELLOW, err=True)
        exp = exp.model_copy(update={"env_config": with_map(
            exp.env_config, map_kind, _experiment_sets_map(experiment))})
    else:
        from controllers.registry import split_specs

        if split is not None:
            from toolkit.protocol import get_split

            if settings is not None or seeds is not None:
                fail("--split is an alternative to --settings/--seeds: give one or the other")
            try:
                sp = get_split(split)
            except ValueError as err:
                fail(f"--split: {err}")
            sets: list[int | None] = list(sp.settings)
            seed_list = list(sp.seeds)
        else:
            settings = settings or "0-4"
            sets = [None] if settings == "none" else int_list(settings, "--settings")
            seed_list = int_list(seeds or "0-9", "--seeds")
        env = env_config(config, map_kind)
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
    typer.echo(map_line(exp.env_config))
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
        names=_names(experiment, config, out, ray),
    )
    print_claims(df)
    typer.echo(map_line(exp.env_config))
    o = r.out
    typer.echo(f"\nresults: {o}/results.parquet, {o}/results.csv, {o}/summary.csv, "
               f"{o}/manifest.json (rerun: --experiment {o}/manifest.json)")
