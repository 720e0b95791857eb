"""The reproduction's training stage, timed: the agents ``sleepcruise repro --map MAP
--retrain`` trains (Fig. 3's seeds of each network and the generalisation agents), built by
the reproduction's own :func:`toolkit.repro.stages.pending_training` and trained by
:func:`toolkit.repro.training.train_in_parallel` — populations where the reproduction forms
them — with its wall time printed as JSON. Run it in a tree before and after a change, one
after the other, to compare (docs/performance.md, "Training a population")::

    python -m toolkit.bench.repro_training --out /tmp/stage [--iterations 200] [--workers 2]
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: stages whose agents the training stage trains: Fig. 3 and (for the main table) the
#: generalisation protocol's agents
STAGES = ("fig3", "fig4")


def training_jobs(out: Path, map_kind: str = "town07", iterations: int | None = None,
                  workers: int = 2) -> list[Any]:
    """The reproduction's pending training jobs in ``out`` (``--retrain``: nothing reused);
    ``iterations`` replaces the paper's 2000 for a shorter run."""
    from toolkit.repro import stages
    from toolkit.repro.options import ReproOptions

    opts = ReproOptions(out=out, map_kind=map_kind, retrain=True, workers=workers,
                        agent_iterations=iterations)
    jobs = stages.pending_training(opts, list(STAGES))
    if iterations is not None:
        from dataclasses import replace

        jobs = [replace(j, iterations=iterations,
                        opts=replace(j.opts, iterations=iterations)) for j in jobs]
    return jobs


def bench_repro_training(out: Path, map_kind: str = "town07", iterations: int | None = None,
                         workers: int = 2) -> dict[str, Any]:
    """Train the stage's jobs into ``out`` and return their count and the wall seconds."""
    from toolkit.repro import training

    jobs = training_jobs(out, map_kind, iterations, workers)
    t0 = time.perf_counter()
    training.train_in_parallel(jobs, workers=workers)
    return {"jobs": len(jobs), "iterations": jobs[0].iterations if jobs else None,
            "workers": workers, "map": map_kind, "wall_s": time.perf_counter() - t0}


def main(argv: Sequence[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True,
                    help="an empty folder for the runs (results folder of the reproduction)")
    ap.add_argument("--map", default="town07", help="the reproduction's map (default town07)")
    ap.add_argument("--iterations", type=int, default=None,
                    help="PPO iterations per agent (default the paper's 2000)")
    ap.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    args = ap.parse_args(argv)
    if args.iterations is not None and args.iterations < 1:
        ap.error(f"--iterations = {args.iterations}: allowed >= 1")
    if args.workers < 1:
        ap.error(f"--workers = {args.workers}: allowed >= 1")
    print(json.dumps(bench_repro_training(args.out, args.map, args.iterations, args.workers)))


if __name__ == "__main__":
    main()
