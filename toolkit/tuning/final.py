"""``--final``: the winner once more, after the study: a PPO family retrains the best
parameters from scratch (same schedule, the study's seed) in ``<out>/final/``; every family
then scores the winner on the **whole** validation split (the study may have used a subset).
The result, ``final.json``, names the controller spec to compare; driving the ``test``
split is left to the comparison (``sleepcruise evaluate`` / ``compare``), never done here.

:func:`retrain_seeds` is the multi-seed final of a PPO family: the best parameters retrained
from scratch once per training seed, as one population (the equal-budget stage,
``sleepcruise repro budget``, gives every learned row three seeds); it trains, never scores.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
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
                       report=lambda step, value, last=False: None, progress=progress)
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


def retrain_seeds(best: Mapping[str, Any], env_config: Any, seeds: Sequence[int],
                  out_dir: str | Path, progress: bool = True) -> list[str]:
    """Retrain a PPO family's best trial (``best``: its ``best.json`` record,
    :func:`~toolkit.tuning.outputs.best_record`) from scratch once per training seed, as one
    population in ``out_dir`` (members ``seed<k>``, :func:`controllers.ppo.population.
    train_population`; the same call again resumes it, or returns at once when done).

    Every member has the trial's parameters, the study's options (schedule) and trips (the
    ``train`` split's pool) and ``env_config`` — which must be the study's (its config id is
    checked) —; only its ``seed`` differs. Returns the members' controller specs
    (``ppo-<policy>:<out_dir>/seed<k>``). ValueError for a non-PPO family, no seeds, repeated
    seeds or another env config."""
    from controllers.ppo.config import make_train_config
    from controllers.ppo.population import MemberSpec, train_population
    from envs.config import make_env_config
    from toolkit.runner import config_id
    from toolkit.tuning import ppo
    from toolkit.tuning.registry import get_family

    fam = get_family(str(best["family"]))
    policy = ppo.policy_of(fam.name)
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"seeds = {seeds}: allowed distinct integers >= 0, at least one")
    env = make_env_config(env_config)
    stored = best["settings"].get("env_config_id")
    if stored is not None and stored != config_id(env):
        raise ValueError(f"env config: the study of {fam.name} ran on config id {stored}, "
                         f"the retraining would run on {config_id(env)}; give the study's")
    options = fam.make_options(dict(best["settings"]["options"]))
    members = [MemberSpec(f"seed{s}", make_train_config(
        ppo.train_config(policy, dict(best["params"]), options, s, env))) for s in seeds]
    out = Path(out_dir)
    train_population(members, out, resume=True, progress=progress)
    return [f"{fam.name}:{(out / m.name).resolve()}" for m in members]
