"""Shared by the paper_repro scripts: the common command-line options.

The scripts are thin: they parse arguments and call :mod:`toolkit.repro`, which runs the
comparison (resuming results already on disk) and draws each figure from saved results.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from toolkit.repro.options import REPRO_MAP, REPRO_MAP_KINDS, ReproOptions, maps_help


def parser(description: str | None) -> argparse.ArgumentParser:
    """``--quick``, ``--out``, ``--map``, ``--workers``, ``--controllers``."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="small run for CI (seconds, not hours)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results/paper"),
        help="results and figures folder (default results/paper)",
    )
    p.add_argument("--map", dest="map_kind", choices=REPRO_MAP_KINDS, default=REPRO_MAP,
                   help=f"{maps_help()} (default {REPRO_MAP})")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    p.add_argument(
        "--controllers",
        default="",
        help="extra controller specs, comma-separated (e.g. ppo-lstm:models/lstm)",
    )
    return p


def options(args: argparse.Namespace) -> ReproOptions:
    """The parsed common options as :class:`toolkit.repro.options.ReproOptions`."""
    from controllers.registry import split_specs

    return ReproOptions(
        out=args.out,
        quick=args.quick,
        map_kind=args.map_kind,
        workers=args.workers,
        extra_controllers=tuple(split_specs(args.controllers)),
    )


def print_paths(paths: list[Path]) -> list[Path]:
    """Print one path a line and return them."""
    print("\n".join(map(str, paths)))
    return paths
