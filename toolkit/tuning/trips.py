"""The trips a trial is scored on: the ``validation`` split only (toolkit/protocol.py), and
the one function that drives them (:func:`score_spec`), which refuses any other trip.

``validation_trips(n, seed)`` is a seeded subset of the split's settings × seeds (all of them
by default); the PPO families train on the ``train`` split (:func:`train_trips`); no function
here ever names the ``test`` split.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from envs.gym.reward import check_objective
from toolkit.protocol import get_split

#: The runner's per-trip column of each objective (envs/gym/reward.py OBJECTIVES).
OBJECTIVE_COLUMNS = {"paper": "accumulated_reward", "whole_route": "whole_route_return"}
#: Tag mixed into the subset's seed, so it is not the same stream as the sampler's.
SUBSET_TAG = 0x7E57_5EED


class ProtocolError(RuntimeError):
    """A trial asked to drive a trip outside the validation split (a bug, not a user error)."""


def all_validation_trips() -> list[tuple[int, int]]:
    sp = get_split("validation")
    return [(int(k), int(s)) for k in sp.settings for s in sp.seeds]


def validation_trips(n: int | None = None, seed: int = 0) -> tuple[tuple[int, int], ...]:
    """``n`` trips of the validation split drawn without replacement by a generator seeded
    with ``seed`` (in split order), or all of them (``n`` None)."""
    trips = all_validation_trips()
    if n is None:
        return tuple(trips)
    if isinstance(n, bool) or not 1 <= int(n) <= len(trips):
        raise ValueError(f"--validation-trips = {n!r}: allowed 1 to {len(trips)} (the "
                         f"validation split's trips)")
    rng = np.random.default_rng([SUBSET_TAG, int(seed)])
    pick = sorted(rng.choice(len(trips), size=int(n), replace=False).tolist())
    return tuple(trips[i] for i in pick)


def train_trips() -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(settings, seeds) of the ``train`` split, where PPO trials learn."""
    sp = get_split("train")
    return tuple(int(k) for k in sp.settings), tuple(int(s) for s in sp.seeds)


def check_validation(trips: Sequence[tuple[int, int]]) -> None:
    allowed = set(all_validation_trips())
    for trip in trips:
        if (int(trip[0]), int(trip[1])) not in allowed:
            raise ProtocolError(f"trip (setting {trip[0]}, seed {trip[1]}) is not a validation "
                                "trip: tuning scores on the validation split only")


def score_spec(spec: str, trips: Sequence[tuple[int, int]], objective: str, env_config: Any,
               on_trip: Callable[..., None] | None = None) -> list[float]:
    """Drive ``spec`` on every trip (validation only) and return each trip's return under
    ``objective``; ``on_trip(i, running_mean, last=…)`` after each trip (the pruner's hook;
    ``last`` for the last trip, whose mean is the result)."""
    from envs.config import make_env_config
    from toolkit.runner import TripKey, run_trip

    column = OBJECTIVE_COLUMNS[check_objective(objective)]
    check_validation(trips)
    config_json = make_env_config(env_config).model_dump_json()
    values: list[float] = []
    for i, (setting, seed) in enumerate(trips):
        row = run_trip(TripKey(spec, int(setting), int(seed)), config_json)
        values.append(float(row[column]))
        if on_trip is not None:
            on_trip(i, float(np.mean(values)), last=i == len(trips) - 1)
    return values
