"""The studies that rerun grids of runs: ``sleepcruise sensitivity`` (the baseline claims
under varied invented parts) and ``sleepcruise diagnose`` (why an agent collapses)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.errors import fail
from toolkit.cli.options import (
    DEFAULT_MAP,
    MapOnlyOpt,
    MapOpt,
    ReproMapOpt,
    env_config,
    int_list,
    map_line,
    map_overrides,
)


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
    map_kind: MapOpt = DEFAULT_MAP,
    workers: Annotated[int, typer.Option(help="parallel processes", min=1)] = 2,
    n_boot: Annotated[int, typer.Option(help="bootstrap resamples per claim test",
                                        min=100)] = 2000,
) -> None:
    """Rerun the baseline claims (Actn8 wakes most, Actn2 latest, Rand between) with each
    invented part varied in turn; print claim × variant verdicts, write CSV, Markdown, figure."""
    from envs.config import make_env_config
    from toolkit.sensitivity import SensitivityOptions, default_trips, run_sensitivity

    sets, seed_list, env = default_trips(quick)
    if settings is not None:
        sets = tuple(int_list(settings, "--settings"))
    if seeds is not None:
        seed_list = tuple(int_list(seeds, "--seeds"))
    if config is not None:
        env = env_config(config, map_kind).model_dump(mode="json")
    else:
        env = {**(env or {}), **map_overrides(map_kind)}
    names = None if variants is None else tuple(v.strip() for v in variants.split(",")
                                                if v.strip())
    try:
        run_sensitivity(SensitivityOptions(
            out=out, settings=tuple(sets), seeds=tuple(seed_list), env=env, variants=names,
            workers=workers, n_boot=n_boot))
    except ValueError as err:
        fail(str(err))
    typer.echo("\n" + (out / "sensitivity.md").read_text())
    typer.echo(map_line(make_env_config(env)))
    typer.echo(f"table: {out}/sensitivity.csv, {out}/sensitivity.md; "
               f"figure: {out}/fig_sensitivity.png/.pdf")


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
    map_kind: ReproMapOpt = DEFAULT_MAP,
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
    from envs.config import make_env_config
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
                                map_kind=map_kind or DEFAULT_MAP,
                                workers=workers, trip_settings=trip_settings,
                                trip_seeds=trip_seeds)
        paths = run_diagnosis(opts, tuple(s.strip() for s in stages.split(",") if s.strip()))
    except ValueError as err:
        fail(str(err))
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
    typer.echo(map_line(make_env_config(opts.env)))
    typer.echo("\n".join(map(str, paths)))


def shield(
    out: Annotated[Path, typer.Option(help="results folder: main/ (with and without the "
                                      "shield), mismatch/, robust/, the tables and the "
                                      "figure (re-running resumes)")] = Path("results/shield"),
    quick: Annotated[bool, typer.Option(
        "--quick", help="small run: 2 held-out settings × 2 seeds on 1.5 km routes, the fixed "
        "levels 3 and 8 and mpc-osqp only")] = False,
    settings: Annotated[str | None, typer.Option(
        help="traffic settings, e.g. 0-9 (default: the held-out test split's)")] = None,
    seeds: Annotated[str | None, typer.Option(
        help="trip seeds, e.g. 1000-1009 (default: the test split's)")] = None,
    extra: Annotated[str | None, typer.Option(
        help="more labelled controllers to drive beside them, e.g. agents trained behind the "
             "shield: 'LSTM-sh0=shield(ppo-lstm:DIR/seed0),…' (label=spec, comma-separated)")
    ] = None,
    pool: Annotated[list[str] | None, typer.Option(
        help="NAME=LABEL1,LABEL2,…: pool these rows (an agent's training seeds) into one row "
             "compared paired with both MPCs with and without the shield (repeatable)")] = None,
    spread: Annotated[float, typer.Option(
        help="the mismatched infant: its wrist m, k, c = nominal × exp(N(0, spread²)) per "
             "trip (faults.wrist_param_spread; 0.2 as the wearable-faults study)",
        min=0.01, max=0.5)] = 0.2,
    map_kind: MapOnlyOpt = DEFAULT_MAP,
    workers: Annotated[int, typer.Option(help="parallel processes", min=1)] = 2,
    n_boot: Annotated[int, typer.Option(help="bootstrap resamples per paired comparison",
                                        min=100)] = 10_000,
) -> None:
    """Every controller with and without the comfort shield on the same held-out trips
    (paired differences of wake-ups, lateness, return and jerk; the shield's intervention
    rate), the fixed levels' trade-off with and without it, and the model-using controllers
    against an infant whose wrist they did not model (with the robust shield)."""
    from controllers.registry import split_specs
    from envs.config import make_env_config
    from toolkit.shield_study import ShieldStudyOptions, run_shield_study

    kw: dict = {}
    if quick:
        kw = {"settings": (1, 2), "seeds": (1000, 1001), "env": {"route": {"length_m": 1500.0}},
              "base": (("Actn3", "actn:3"), ("Actn8", "actn:8"),
                       ("mpc-osqp", "mpc-osqp:level=5")),
              "model_users": (("mpc-osqp", "mpc-osqp:level=5"),
                              ("Actn8+shield", "shield(actn:8)"),
                              ("Actn8+robust", "shield(actn:8):robust=true"))}
    if settings is not None:
        kw["settings"] = tuple(int_list(settings, "--settings"))
    if seeds is not None:
        kw["seeds"] = tuple(int_list(seeds, "--seeds"))
    if extra:
        pairs = []
        for spec in split_specs(extra):
            label, eq, body = spec.partition("=")
            if not eq or not body:
                fail(f"--extra {spec!r}: give label=spec, e.g. LSTM-sh0=shield(ppo-lstm:DIR)")
            pairs.append((label.strip(), body.strip()))
        kw["extra"] = tuple(pairs)
    pools = []
    for text in pool or []:
        name, eq, body = text.partition("=")
        labels = tuple(x.strip() for x in body.split(",") if x.strip())
        if not eq or not name.strip() or len(labels) < 2:
            fail(f"--pool {text!r}: give NAME=LABEL1,LABEL2,… (at least two labels)")
        pools.append((name.strip(), labels))
    kw["pools"] = tuple(pools)
    kw["env"] = {**kw.get("env", {}), **map_overrides(map_kind)}  # the study's env: {}
    try:
        written = run_shield_study(ShieldStudyOptions(
            out=out, mismatch_spread=spread, workers=workers, n_boot=n_boot, **kw))
    except ValueError as err:
        fail(str(err))
    typer.echo("\n" + map_line(make_env_config(kw["env"])))
    typer.echo(written["effects_md"].read_text())
    typer.echo(written["mismatch_md"].read_text())
    if "pooled_md" in written:
        typer.echo(written["pooled_md"].read_text())
    typer.echo("\n".join(str(p) for p in written.values()))
