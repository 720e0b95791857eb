"""``sleepcruise bench oracle``: seconds per trip of the clairvoyant bound and its convergence.

For each default trip (setting, seed) the bound is searched at the given beam width and level
grid, then with the beam doubled and with the level grid refined (twice as many steps); the
bound's relative change under each refinement shows whether the defaults are converged
(the target: < 1 %). Each trip's row also counts the sections the search simulated (env
steps, its work) and the wall seconds per simulated section.

``objective`` is one of :data:`controllers.oracle.OBJECTIVES` (``paper`` an alias of
``reward``); the bound's value compared is its return under the objective
(``Bound.objective_return``), or its late rate for ``late``. The trips are driven on after a
wake-up (``sleep.on_wake = "continue"``), as in the evaluation.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from typing import Any

from controllers.oracle import OracleOptions, clairvoyant_bound
from envs.gym.env import SleepCruiseEnv
from envs.gym.reward import DEFAULT_WAKE_PENALTY


def _bound(setting: int, seed: int, opts: OracleOptions, env_config: dict[str, Any]):
    env = SleepCruiseEnv(config={**env_config, "traffic": {"setting_index": setting}})
    env.reset(seed=seed)
    return clairvoyant_bound(env, opts)


def _objective(bound: Any, opts: OracleOptions) -> float:
    return bound.late_rate if opts.objective == "late" else bound.objective_return


def _rel_change(a: float, b: float) -> float:
    return abs(b - a) / max(abs(a), 1e-12)


def bench_oracle(
    seeds: Sequence[int] = (0, 1),
    setting: int = 0,
    beam: int = 8,
    levels: int = 11,
    objective: str = "reward",
    refine: int = 3,
    convergence: bool = True,
    wake_penalty: float = DEFAULT_WAKE_PENALTY,
) -> dict[str, Any]:
    """Per-trip wall seconds of the bound, and its change when the beam or the grid doubles
    (``wake_penalty``: λ of the ``whole_route`` objective, reward units)."""
    env_config: dict[str, Any] = {"sleep": {"on_wake": "continue"}}
    base = OracleOptions(beam=beam, levels=levels, objective=objective, refine=refine,
                         wake_penalty=float(wake_penalty))
    refined = {
        "beam_x2": base.model_copy(update={"beam": 2 * beam}),
        "levels_x2": base.model_copy(update={"levels": 2 * levels - 1}),
    }
    trips = []
    for seed in seeds:
        b = _bound(setting, seed, base, env_config)
        row: dict[str, Any] = {
            "setting": setting, "seed": seed, "wall_s": b.wall_s,
            "sections": len(b.levels), "sections_simulated": b.sections_simulated,
            "seconds_per_section_simulated": b.wall_s / max(b.sections_simulated, 1),
            "episode_return": b.episode_return, "objective_return": b.objective_return,
            "late_rate": b.late_rate,
            "wake_sections": b.wake_sections, "levels": list(b.levels),
        }
        if convergence:
            for name, opts in refined.items():
                r = _bound(setting, seed, opts, env_config)
                row[f"{name}_rel_change"] = _rel_change(_objective(b, base), _objective(r, opts))
                row[f"{name}_wall_s"] = r.wall_s
        trips.append(row)
    out: dict[str, Any] = {
        "options": base.model_dump(),
        "seconds_per_trip_median": statistics.median(t["wall_s"] for t in trips),
        "seconds_per_trip_max": max(t["wall_s"] for t in trips),
        "sections_simulated_median": statistics.median(t["sections_simulated"] for t in trips),
        "target_seconds_per_trip": 30.0,
        "trips": trips,
    }
    if convergence:
        for name in refined:
            out[f"{name}_max_rel_change"] = max(t[f"{name}_rel_change"] for t in trips)
        out["convergence_target_rel_change"] = 0.01
    return out
