"""``sleepcruise bench mpc``, closed loop: the MPCs drive default trips of the env; decision
and solve times, fallbacks, sim-s per wall-s beside the autopilot's.

The replay of recorded step contexts through both MPCs is :mod:`toolkit.bench.mpc_replay`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from controllers.base import Controller
from toolkit.bench.machine import machine, map_of


def _closed_loop(factory: Callable[[], Controller], seeds: tuple[int, ...], n_sections: int,
                 progress: bool, desc: str, env_config: Any = None) -> dict[str, Any]:
    """Drive the first ``n_sections`` of each seed's default trip (of ``env_config``: an
    EnvConfig or a dict of overrides, None: EnvConfig's defaults) with a fresh ``factory()``
    controller; returns the simulated and wall seconds inside the simulator, the end-to-end
    decision times and, per trip, the seated low-level controller (or None)."""
    from tqdm import tqdm

    from controllers.episode import run_episode
    from envs.gym.env import SleepCruiseEnv

    sim_s = wall_s = 0.0
    decisions: list[float] = []
    low_levels: list[Any] = []
    for seed in tqdm(seeds, desc=desc, disable=not progress):
        env = SleepCruiseEnv(env_config, sleep__threshold_mps2=50.0)
        backend = env.backend
        drive = backend.drive_section

        def timed_drive(level, low_level=None, drive=drive, env=env):
            nonlocal sim_s, wall_s
            t0 = time.perf_counter()
            res = drive(level, low_level)
            wall_s += time.perf_counter() - t0
            sim_s += res.ticks.n_ticks * env.config.sim.dt_s
            decisions.extend(res.decision_times_s)
            return res

        backend.drive_section = timed_drive
        run_episode(factory(), env, seed=seed, max_sections=n_sections, action_dtype=np.float64)
        low_levels.append(env.low_level)
    return {"sim_s": sim_s, "wall_s": wall_s, "decisions": decisions, "low_levels": low_levels}


def _ms(times_s: list[float] | np.ndarray) -> dict[str, float]:
    t = np.asarray(times_s, dtype=float) * 1e3
    if t.size == 0:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"median": float(np.median(t)), "p95": float(np.percentile(t, 95)),
            "max": float(t.max())}


def bench_mpc_env(
    solvers: tuple[str, ...] = ("mpc-osqp", "mpc-casadi"),
    n_sections: int = 3,
    seeds: tuple[int, ...] = (0, 1),
    level: float = 5.0,
    horizon_s: float = 5.0,
    progress: bool = False,
    env_config: Any = None,
) -> dict[str, Any]:
    """Closed-loop MPCs on default trips of the env (5 s horizon, 0.1 s steps).

    ``env_config``: the env config of the trips (an :class:`envs.config.EnvConfig` or a dict
    of overrides, e.g. ``{"map": {"kind": "carla-town07"}}``; None: EnvConfig's defaults, the
    generated map), the infant's wake-up disabled on top of it; ``map`` names the map driven.

    Each solver (a fresh controller per trip) drives the first ``n_sections`` sections of
    each seed's default trip at ``level``; the built-in autopilot drives the same sections
    as the reference (``autopilot``). Per solver:

    * ``sim_seconds_per_wall_second``: inside the simulator, decisions included;
    * ``decision_ms``: end to end per control period (context + command + apply): median,
      p95, max; ``command_ms``: the MPC's ``command`` alone;
    * ``solve_ms``: the solver call alone, warm-started, each trip's first solve excluded;
    * ``decisions``, ``solves``, ``holds``, ``fallbacks`` and
      ``fallbacks_per_1000_decisions`` by category.

    ``shield``: the comfort shield behind the autopilot at ``level`` on the same trips, its
    throughput beside the autopilot's and its decision time (:mod:`toolkit.bench.shield`;
    the trip whose states it samples for the decision time is one of EnvConfig's defaults,
    the generated map, whatever ``env_config`` says: that module builds its env itself).

    A solver that raises is reported with ``error`` instead.
    """
    from controllers.baselines import FixedLevel
    from controllers.registry import make
    from envs.config import make_env_config

    cfg = make_env_config(env_config)
    closed_loop = partial(_closed_loop, env_config=cfg)
    out: dict[str, Any] = {"benchmark": "mpc", "map": map_of(cfg), "horizon_s": horizon_s,
                           "period_s": 0.1,
                           "level": level, "sections_per_trip": n_sections,
                           "seeds": list(seeds), **machine()}
    # compile / load the kernel and the solvers' code once, outside the timings
    autopilot = partial(FixedLevel, level)
    closed_loop(autopilot, (10_000,), 1, False, "warm-up")
    ref = closed_loop(autopilot, seeds, n_sections, progress, "autopilot")
    out["autopilot"] = {
        "sim_seconds_per_wall_second": ref["sim_s"] / max(ref["wall_s"], 1e-12),
        "simulated_s": ref["sim_s"],
    }
    from toolkit.bench.shield import bench_shield

    out["shield"] = bench_shield(level, seeds, n_sections, out["autopilot"], closed_loop,
                                 progress)
    for name in solvers:
        try:
            spec = f"{name}:level={level},horizon={horizon_s}"
            run = closed_loop(partial(make, spec), seeds, n_sections, progress, name)
        except Exception as err:  # a broken solver must not hide the others' figures
            out[name] = {"error": f"{type(err).__name__}: {err}"[:300]}
            continue
        solves: list[float] = []
        cmd: list[float] = []
        holds = fallbacks = 0
        by_cat: dict[str, int] = {}
        for low in run["low_levels"]:
            solves += list(low.solve_times_s[1:])
            cmd += list(low.command_times_s[1:])
            holds += int(low.holds)
            fallbacks += int(low.fallbacks)
            for cat, k in getattr(low, "fallbacks_by_category", {}).items():
                by_cat[cat] = by_cat.get(cat, 0) + int(k)
        n_dec = len(run["decisions"])
        out[name] = {
            "sim_seconds_per_wall_second": run["sim_s"] / max(run["wall_s"], 1e-12),
            "simulated_s": run["sim_s"],
            "decision_ms": _ms(run["decisions"]),
            "solve_ms": _ms(solves),
            "command_ms": _ms(cmd),
            "decisions": n_dec,
            "solves": len(solves),
            "holds": holds,
            "fallbacks": fallbacks,
            "fallbacks_per_1000_decisions": {
                cat: 1000.0 * k / max(n_dec, 1) for cat, k in by_cat.items()
            },
        }
    return out
