"""``sleepcruise report``: a results bundle's tables, figures and HTML page
(:mod:`toolkit.report`), and the README's results blocks."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.errors import fail


def report(
    bundles: Annotated[list[Path], typer.Argument(
        help="bundle folders (results/bundles/<name>: trips.csv.gz and manifest.json; "
        "`sleepcruise repro` writes one per run in <results>/bundle)", show_default=False)],
    out: Annotated[Path, typer.Option(
        help="where the tables (<bundle>/<table>.md), report.md, the figures and the "
        "self-contained report.html go")] = Path("results/report"),
    figures: Annotated[bool, typer.Option(
        "--figures/--no-figures", help="also draw the figures (and put them in the HTML)")
    ] = True,
    readme: Annotated[list[Path] | None, typer.Option(
        help="also rewrite this file's <!-- report:KEY --> … <!-- /report --> blocks with "
        "the tables KEY (e.g. README.md; repeat the flag for more files)")] = None,
    n_boot: Annotated[int, typer.Option(
        "--n-boot", min=100, help="bootstrap resamples of the intervals (the README's "
        "tables: the default; fewer for a quick look; the claims and verdicts raise it to "
        "what their Holm correction needs)")] = 10_000,
    check: Annotated[bool, typer.Option(
        "--check", help="with --readme: rewrite nothing; exit 1 naming every block that "
        "differs from its table")] = False,
) -> None:
    """Every results table of BUNDLES as Markdown, every figure, and one HTML page."""
    from analysis.stats import DEFAULT_N_BOOT
    from toolkit.report.bundle import load_bundle
    from toolkit.report.document import readme_blocks, readme_drift, update_readme, write_report

    if check and not readme:
        fail("--check needs --readme FILE")
    loaded = [load_bundle(b) for b in bundles]
    names = [b.name for b in loaded]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        fail(f"bundle name(s) {dup} given more than once")
    docs = list(readme or [])
    if docs and n_boot != DEFAULT_N_BOOT:
        fail(f"--n-boot = {n_boot}: the README's tables use {DEFAULT_N_BOOT}; leave it out "
             "with --readme")
    blocks = readme_blocks(loaded) if docs else {}
    if check:
        drifted = False
        for doc in docs:
            drift = readme_drift(doc, loaded, blocks)
            for key in drift:
                typer.echo(f"{doc}: block {key} differs from its table")
            drifted |= bool(drift)
        if drifted:
            raise typer.Exit(1)
        typer.echo(f"{', '.join(map(str, docs))}: every report block matches its table")
        return
    paths = write_report(loaded, out, with_figures=figures, n_boot=n_boot)
    typer.echo(f"wrote {len(paths)} file(s) in {out}; open {out / 'report.html'}")
    for doc in docs:
        keys = update_readme(doc, loaded, blocks)
        typer.echo(f"{doc}: rewrote {len(keys)} block(s)")
