"""``--final``: the winner once more, after the study: a PPO family retrains the best
parameters from scratch (same schedule, the study's seed) in ``<out>/final/``; every family
then scores the winner on the **whole** validation split (the study may have used a subset).
The result, ``final.json``, names the controller spec to compare; driving the ``test``
split is left to the comparison (``sleepcruise evaluate`` / ``compare``), never done here.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from envs.io import atomic_write_text
from toolkit.tuning.families import TrialContext
from toolkit.tuning.outputs import best_record, versions
from toolkit.tuning.trips import all_validation_trips, check_validation, score_spec


def run_final(result: Any, progress: bool = True,
              trips: Sequence[tuple[int, int]] | None = None) -> dict[str, Any]:
    """Retrain / re-evaluate the best trial of ``result`` (a :class:`Tuned`) on ``trips``
    (default: the whole validation split; validation trips only); write and return
    ``final.json``. Raises ValueError when no trial has completed yet."""
    best = best_record(result)
    if best is None:
        raise ValueError("--final: the study has no complete trial yet; run trials first")
    fam, out = result.family, Path(result.out_dir)
    trips = tuple(tuple(t) for t in (trips if trips is not None else all_validation_trips()))
    check_validation(trips)
    env = result.env_config
    ctx = TrialContext(trial=None, params=best["params"], options=result.options,
                       trips=trips, objective=best["objective"], env_config=env,
                       work_dir=out / "final", seed=int(best["seed"]),
                       report=lambda step, value: None, progress=progress)
    if fam.final is not None:
        done = fam.final(ctx)
        spec, value = done["spec"], float(done["value"])
        returns = ctx.extra.get("returns")
    else:
        spec = fam.spec(best["params"], result.options, None)
        returns = score_spec(spec, trips, best["objective"], env)
        value = float(np.mean(returns))
    rec = {"family": fam.name, "spec": spec, "value": value, "objective": best["objective"],
           "validation_trips": [list(t) for t in trips],
           "returns": None if returns is None else [float(v) for v in returns],
           "best_trial": best["trial"], "study_value": best["value"],
           "params": best["params"], "seed": best["seed"], "versions": versions(),
           "note": "scored on the validation split only; the test split is the comparison's"}
    if "train_config" in best:
        rec["train_config"] = best["train_config"]
    atomic_write_text(out / "final.json", json.dumps(rec, indent=1, default=str))
    return rec
