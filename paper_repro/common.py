"""Shared by the paper_repro scripts: which controllers, what scale, where results live.

Every script runs the comparison it needs through the runner (``toolkit.runner``) or reuses
results already on disk (the runner resumes), then draws its figure from the saved results.
Controllers join by registry name: every registered family with a default spec is included.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

PAPER_BASELINES = ["actn:2", "actn:8", "rand"]
#: extra controllers joined when their family is registered: family → (spec, in --quick?).
#: The nonlinear MPC costs ~3 ms a control step (≈ 30 s a trip), so quick runs leave it out.
OPTIONAL = {"mpc-osqp": ("mpc-osqp:level=5", True), "mpc-casadi": ("mpc-casadi:level=5", False)}


#: the trained agents that join the comparison (Fig. 3's seed-0 runs), when on disk
AGENT_POLICIES = ("lstm", "transformer")


def agent_dir(results: Path, policy: str) -> Path:
    return results / "fig3_runs" / policy / "seed0"


def controllers(
    extra: list[str] | None = None, results: Path | None = None, quick: bool = False
) -> list[str]:
    """The paper's baselines, every registered optional family, and the agents trained by
    ``fig3_convergence.py`` in ``results`` (if any)."""
    from controllers.registry import available

    names = available()
    specs = list(PAPER_BASELINES)
    for family, (spec, in_quick) in OPTIONAL.items():
        if family in names and (in_quick or not quick):
            specs.append(spec)
    if results is not None:
        for policy in AGENT_POLICIES:
            if (agent_dir(results, policy) / "model" / "model.json").is_file():
                label = {"lstm": "LSTM", "transformer": "TF"}[policy]
                specs.append(f"{label}=ppo-{policy}:{agent_dir(results, policy)}")
    for spec in extra or []:
        if spec not in specs:
            specs.append(spec)
    return specs


def scale(quick: bool) -> dict:
    """Quick: a small run for CI. Default: the paper's scale (≥ 100 trips per controller)."""
    if quick:
        return {
            "settings": [0, 1],
            "seeds": list(range(3)),
            "env": {"route": {"length_m": 1500.0}},
            "cloud_trips": 6,
        }
    return {"settings": list(range(10)), "seeds": list(range(10)), "env": None, "cloud_trips": 10}


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="small run for CI (seconds, not hours)")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("results/paper"),
        help="results and figures folder (default results/paper)",
    )
    p.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    p.add_argument(
        "--controllers",
        default="",
        help="extra controller specs, comma-separated (e.g. ppo-lstm:models/lstm)",
    )
    return p


def results_dir(args) -> Path:
    return args.out / ("quick" if args.quick else "full")


def ensure_results(args) -> pd.DataFrame:
    from toolkit.runner import run_comparison

    sc = scale(args.quick)
    from controllers.registry import split_specs

    extra = split_specs(args.controllers)
    return run_comparison(
        controllers(extra, results_dir(args), args.quick),
        sc["settings"],
        sc["seeds"],
        results_dir(args),
        env_config=sc["env"],
        workers=args.workers,
        progress=True,
    )


def figure_stem(args, name: str) -> Path:
    d = results_dir(args) / "figures"
    d.mkdir(parents=True, exist_ok=True)
    return d / name


def sampled_trips(df: pd.DataFrame, n: int) -> pd.DataFrame:
    """The paper's Fig. 4 sample: the same n trips (setting, seed) for every controller."""
    trips = df[["setting", "seed"]].drop_duplicates().sort_values(["setting", "seed"])
    chosen = trips.sample(n=min(n, len(trips)), random_state=0)
    return df.merge(chosen, on=["setting", "seed"])
