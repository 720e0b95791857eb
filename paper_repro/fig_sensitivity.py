"""Sensitivity of the baseline claims to the invented parts: claim × variant verdict grid."""

from __future__ import annotations

import argparse
from pathlib import Path

from toolkit.sensitivity import SensitivityOptions, default_trips, run_sensitivity


def main(argv: list[str] | None = None) -> list[Path]:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true", help="small run: 2 × 2 held-out trips")
    p.add_argument("--out", type=Path, default=Path("results/sensitivity"),
                   help="results folder, one subfolder per variant (default results/sensitivity)")
    p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    args = p.parse_args(argv)
    settings, seeds, env = default_trips(args.quick)
    run_sensitivity(SensitivityOptions(out=args.out, settings=settings, seeds=seeds, env=env,
                                       workers=args.workers))
    paths = [args.out / "sensitivity.csv", args.out / "sensitivity.md",
             args.out / "fig_sensitivity.png", args.out / "fig_sensitivity.pdf"]
    print("\n".join(map(str, paths)))
    return paths


if __name__ == "__main__":
    main()
