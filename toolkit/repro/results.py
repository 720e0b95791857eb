"""The main results table: the comparison of the line-up on the scale's held-out trips,
built (or resumed) once per :func:`toolkit.repro.stages.run`."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pandas as pd

from envs.io import atomic_write_text
from toolkit.repro import lineup, options, protocols
from toolkit.repro.options import ReproOptions

#: The main comparison's aliases (label → the label of the entry driven for it,
#: :func:`toolkit.repro.lineup.drive_once`), beside its results, for the bundle.
ALIASES_FILE = "aliases.json"

#: Results tables already built during one :func:`~toolkit.repro.stages.run` (None outside
#: it): each stage that needs the table gets it once, not one resumed comparison per figure.
_RUN_RESULTS: dict[ReproOptions, pd.DataFrame] | None = None


#: Wall seconds per part of the current :func:`~toolkit.repro.stages.run` (``training``,
#: ``evaluation``, each stage without the evaluation it triggered), for ``timing.json``
#: (:func:`~toolkit.repro.tables.write_timing`).
RUN_CLOCK: dict[str, float] = {}


@contextmanager
def one_run() -> Iterator[tuple[dict[ReproOptions, pd.DataFrame], dict[str, float]]]:
    """Within it, each results table is built once (:func:`ensure_results`) and the run's
    parts are timed: yields the tables built so far and the clock (:data:`RUN_CLOCK`)."""
    global _RUN_RESULTS
    built: dict[ReproOptions, pd.DataFrame] = {}
    _RUN_RESULTS = built
    RUN_CLOCK.clear()
    try:
        yield built, RUN_CLOCK
    finally:
        _RUN_RESULTS = None


def ensure_results(opts: ReproOptions) -> pd.DataFrame:
    """Run (or resume) the comparison of :func:`~toolkit.repro.lineup.controllers` (with the
    tuned constant baseline, :func:`~toolkit.repro.lineup.best_fixed_spec`, and the
    ``generalisation`` protocol's agents when ``opts.protocols`` holds it, trained or reused)
    on the scale's trips; the results table, one row per trip
    (:func:`toolkit.runner.run_comparison`)."""
    if _RUN_RESULTS is not None and opts in _RUN_RESULTS:
        return _RUN_RESULTS[opts]
    t0 = time.perf_counter()
    df = _build_results(opts)
    if _RUN_RESULTS is not None:
        _RUN_RESULTS[opts] = df
        RUN_CLOCK["evaluation"] = RUN_CLOCK.get("evaluation", 0.0) + time.perf_counter() - t0
    return df


def _build_results(opts: ReproOptions) -> pd.DataFrame:
    from toolkit.runner import run_comparison

    scaled = options.scale(opts.quick, opts.map_kind)
    agents = ([a.spec for a in protocols.ensure_protocol_agents(opts, "generalisation")]
              if "generalisation" in opts.protocols else [])
    oracle = lineup.bound_specs(opts.quick) if opts.oracle else []
    specs = lineup.controllers(list(opts.extra_controllers) + agents + oracle, opts.results_dir,
                               opts.quick, best_fixed=lineup.best_fixed_spec(opts),
                               seeds=opts.n_agent_seeds)
    driven, aliases = lineup.drive_once(specs)  # BestFixed2 = actn:2: driven once
    opts.results_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(opts.results_dir / ALIASES_FILE, json.dumps(aliases, indent=1) + "\n")
    df = run_comparison(
        driven,
        scaled["settings"],
        scaled["seeds"],
        opts.results_dir,
        env_config=scaled["env"],
        workers=opts.workers,
        progress=True,
    )
    return lineup.with_aliases(df, specs, aliases)


def sampled_trips(df: pd.DataFrame, n: int) -> pd.DataFrame:
    """The paper's Fig. 4 sample: the same n trips (setting, seed) for every controller."""
    trips = df[["setting", "seed"]].drop_duplicates().sort_values(["setting", "seed"])
    chosen = trips.sample(n=min(n, len(trips)), random_state=0)
    return df.merge(chosen, on=["setting", "seed"])
