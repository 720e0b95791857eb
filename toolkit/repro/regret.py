"""Every controller's regret against the clairvoyant bound: the table and its figure."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from analysis import figures
from envs.io import atomic_write_text
from toolkit.repro import lineup, options, results
from toolkit.repro.options import ReproOptions


def regret(opts: ReproOptions) -> pd.DataFrame:
    """Every controller's regret against the bound on the scale's trips
    (:func:`analysis.regret.regret_table`); written to ``<results_dir>/regret.csv``."""
    from analysis.regret import regret_table

    df = results.ensure_results(opts)
    table = regret_table(df, lineup.oracle_label())
    atomic_write_text(opts.results_dir / "regret.csv", table.to_csv(index=False))
    return table


def fig_regret(opts: ReproOptions) -> list[Path]:
    """Regret against the clairvoyant bound (reward and lateness gaps, paired intervals)."""
    if not opts.oracle:
        raise SystemExit("the regret stage needs the bound: leave --no-oracle out")
    table = regret(opts)
    print(f"regret against the bound, map: {options.map_name(opts.map_kind)}")
    print(table.to_string(float_format=lambda x: f"{x:.3f}"))
    return [opts.results_dir / "regret.csv",
            *figures.fig_regret(table, opts.figure_stem("fig_regret"))]
