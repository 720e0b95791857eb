"""Commands that read a results folder of ``sleepcruise evaluate``: ``compare`` (two runs,
paired), ``figures`` (figures 4–6 and the trade-off) and ``show`` (a trip's video)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.errors import fail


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
        fail(str(err))
    names = [m for m in metrics.split(",") if m]
    missing = [m for m in names if m not in a.columns or m not in b.columns]
    if missing:
        fail(f"--metrics = {metrics!r}: {missing} not in both results; allowed columns: "
             f"{', '.join(sorted(set(a.columns) & set(b.columns)))}")
    try:
        table = between_runs(a, b, names)
    except ValueError as err:
        fail(str(err))
    typer.echo(table.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    if out is not None:
        atomic_write_text(out, table.to_csv(index=False))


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
    from toolkit.early_end import echo_warning, results_warning
    from toolkit.runner import load_results

    try:
        df = load_results(results_dir)
    except FileNotFoundError as err:
        fail(str(err))
    echo_warning(results_warning(df))
    summary = controller_summary(df)
    fig_dir = results_dir / "figures"
    fig_dir.mkdir(exist_ok=True)
    paths = fig_cloud(df, fig_dir / "fig4_cloud")
    paths += fig_late_rate(summary, fig_dir / "fig5_late_rate")
    paths += fig_wakeup_rate(summary, fig_dir / "fig6_wakeup_rate")
    curves = tradeoff_curves(df.controller.unique())
    paths += fig_tradeoff(summary, fig_dir / "fig_tradeoff", curves or None)
    typer.echo("\n".join(map(str, paths)))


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
        fail(str(err))
    typer.echo(f"{out}: {n} frames of trip {saved.name} ({n / fps:.1f} s at {fps:g} fps)")
