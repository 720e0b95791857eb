"""Paper Fig. 3: convergence of PPO training — accumulated reward vs iteration, LSTM and
Transformer (paper §V-B: "Both models converge within 500 iterations").

Trains each network over several seeds (paper set-up, §V-A: 2000 iterations × 20 steps, Adam
1e-4, γ = 0.99, one model per traffic setting, a pool of 100 trips), reads each run's
``rewards.csv`` (one row per iteration), and plots the running mean of the accumulated
episode reward, mean over seeds with a 95 % band (Student-t over seeds, clipped at 0 as
rewards are non-negative; with 2 seeds it is wide: t₀.₉₇₅,₁ = 12.7), to
``<out>/fig3_convergence.png`` and ``.pdf`` (one 3.5 in column). Results go to
``<out>/fig3_convergence.json``; the runs live in ``<out>/fig3_runs/<policy>/seed<k>/``.
Convergence is defined in :mod:`analysis.convergence`; the training and the figure are
:func:`toolkit.repro.fig3.fig3`.

Usage::

    python paper_repro/fig3_convergence.py --quick --out /tmp/fig3     # ~1 min smoke run
    python paper_repro/fig3_convergence.py --seeds 3            # the paper's schedule
    python paper_repro/fig3_convergence.py --reuse              # re-plot / continue
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from analysis.convergence import (  # noqa: F401  (re-exported: the definition used here)
    TAIL,
    TOLERANCE,
    convergence_iteration,
    reach_iteration,
    running_mean,
)
from toolkit.repro.fig3 import fig3
from toolkit.repro.options import (
    FIG3_POLICIES,
    REPRO_MAP,
    REPRO_MAP_KINDS,
    Fig3Options,
    maps_help,
)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description="Paper Fig. 3: PPO convergence (LSTM, Transformer)")
    ap.add_argument(
        "--quick", action="store_true", help="smoke run: 30 iterations, 2 seeds, 1.5 km routes"
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("results/paper"),
        help="output directory (default results/paper, as the other figures)",
    )
    ap.add_argument("--seeds", type=int, default=None, help="seeds per network (default 3)")
    ap.add_argument("--iterations", type=int, default=None, help="iterations (default 2000)")
    ap.add_argument(
        "--reuse", action="store_true", help="reuse finished runs on disk; continue unfinished ones"
    )
    ap.add_argument("--setting", type=int, default=0, help="traffic setting index (default 0)")
    ap.add_argument("--map", dest="map_kind", choices=REPRO_MAP_KINDS, default=REPRO_MAP,
                    help=f"{maps_help()} (default {REPRO_MAP})")
    ap.add_argument("--data-regime", choices=("pool", "fresh"), default="pool")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--n-steps", type=int, default=20)
    ap.add_argument(
        "--window",
        type=int,
        default=None,
        help="running-mean window in iterations (default max(5, iterations/20))",
    )
    ap.add_argument("--policies", default=",".join(FIG3_POLICIES))
    args = ap.parse_args(argv)
    opts = Fig3Options(
        out=args.out,
        quick=args.quick,
        seeds=args.seeds,
        iterations=args.iterations,
        reuse=args.reuse,
        setting=args.setting,
        data_regime=args.data_regime,
        lr=args.lr,
        n_steps=args.n_steps,
        window=args.window,
        policies=tuple(args.policies.split(",")),
        map_kind=args.map_kind,
    )
    try:
        opts.resolved()
    except ValueError as err:
        ap.error(str(err))
    return fig3(opts)


if __name__ == "__main__":
    main(sys.argv[1:])
