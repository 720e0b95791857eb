"""Benchmarks: performance claims live here, not in unit tests
(docs/architecture.md#performance-intent).

Every benchmark drives its trips with :func:`controllers.episode.run_episode`, the one trip
loop, with float64 actions (the levels pass to the env unrounded).
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from controllers.base import Controller


def _machine() -> dict[str, Any]:
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }


class _UniformLevels(Controller):
    """Levels drawn uniformly from [0, 10] by one generator across all trips (not reseeded)."""

    def __init__(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        return float(self._rng.uniform(0, 10))


def bench_sim(
    n_trips: int = 6, seed: int = 0, progress: bool = False, backend: str = "numba",
    setting: int | None = None,
) -> dict[str, Any]:
    """Simulation speed on the default config: one env, one core, 100 Hz physics.

    ``backend``: ``sim.backend`` ("numba" or "sumo"); with "sumo" the built-in backend runs
    the same trips in the same call as the reference (``reference``). ``setting``: the trips'
    traffic setting (None: the default config's).

    Drives ``n_trips`` full default routes at random levels (the infant's wake-up is disabled
    so every trip runs all its sections; wake-ups do not change the cost of a section).
    Returns ``sim_seconds_per_wall_second`` (inside the simulator), ``env_step_ms_median`` and
    ``env_step_ms_p95`` (whole ``env.step``: simulation + features + reward), the mean reset
    of a new trip and of the same trip again (``reset_again_wall_s_mean``, a training pool's
    case: route and road cached), plus context.
    """
    from tqdm import tqdm

    from controllers.baselines import FixedLevel
    from controllers.episode import run_episode
    from envs.gym.env import SleepCruiseEnv

    env = SleepCruiseEnv(sleep={"threshold_mps2": 50.0}, sim={"backend": backend},
                         traffic={"setting_index": setting})
    levels = _UniformLevels(seed)
    reset = env.backend.reset
    reset_wall_s: list[float] = []
    vehicles: list[int] = []

    def timed_reset(trip_seed):
        t0 = time.perf_counter()
        out = reset(trip_seed)
        reset_wall_s.append(time.perf_counter() - t0)
        return out

    env.backend.reset = timed_reset
    # compile / load the compiled kernel
    run_episode(FixedLevel(5.0), env, seed=10_000, max_sections=1, action_dtype=np.float64)
    steps_ms: list[float] = []
    sim_s = 0.0
    sim_wall_s = 0.0
    backend = env.backend
    drive = backend.drive_section

    def timed_drive(level, low_level=None):
        nonlocal sim_s, sim_wall_s
        t0 = time.perf_counter()
        res = drive(level, low_level)
        sim_wall_s += time.perf_counter() - t0
        sim_s += res.ticks.n_ticks * env.config.sim.dt_s
        vehicles.append(int((backend.state.veh[1:, 0] > 0.5).sum()))  # column "active"
        return res

    backend.drive_section = timed_drive
    try:
        for trip in tqdm(range(n_trips), desc="bench sim", disable=not progress):
            ep = run_episode(levels, env, seed=int(seed) * 1000 + trip, action_dtype=np.float64)
            steps_ms += [t * 1e3 for t in ep.step_times_s]
        again_wall_s = []  # the same trips reset again (a training pool's): cached road, route
        for trip in range(n_trips):
            t0 = time.perf_counter()
            reset(int(seed) * 1000 + trip)
            again_wall_s.append(time.perf_counter() - t0)
    finally:
        backend.drive_section = drive
        backend.reset = reset
    backend_name = env.config.sim.backend
    extra: dict[str, Any] = {"backend": backend_name}
    if backend_name == "sumo":
        extra["reference"] = {
            k: v
            for k, v in bench_sim(n_trips, seed, progress, "numba", setting).items()
            if k in ("backend", "sim_seconds_per_wall_second", "vehicles_mean", "simulated_s")
        }
    return {
        "benchmark": "sim",
        "setting": setting,
        **extra,
        "vehicles_mean": float(np.mean(vehicles)) if vehicles else 0.0,
        "reset_wall_s_mean": float(np.mean(reset_wall_s)) if reset_wall_s else 0.0,
        "reset_again_wall_s_mean": float(np.mean(again_wall_s)),
        "sim_seconds_per_wall_second": sim_s / sim_wall_s,
        "env_step_ms_median": float(np.median(steps_ms)),
        "env_step_ms_p95": float(np.percentile(steps_ms, 95)),
        "env_steps": len(steps_ms),
        "simulated_s": sim_s,
        "mean_section_sim_s": sim_s / len(steps_ms),
        "traffic_density_veh_per_km": env.config.traffic.density_veh_per_km,
        "dt_s": env.config.sim.dt_s,
        **_machine(),
    }


def _closed_loop(factory: Callable[[], Controller], seeds: tuple[int, ...], n_sections: int,
                 progress: bool, desc: str) -> dict[str, Any]:
    """Drive the first ``n_sections`` of each seed's default trip with a fresh
    ``factory()`` controller; returns the simulated and wall seconds inside the simulator, the
    end-to-end decision times and, per trip, the seated low-level controller (or None)."""
    from tqdm import tqdm

    from controllers.episode import run_episode
    from envs.gym.env import SleepCruiseEnv

    sim_s = wall_s = 0.0
    decisions: list[float] = []
    low_levels: list[Any] = []
    for seed in tqdm(seeds, desc=desc, disable=not progress):
        env = SleepCruiseEnv(sleep={"threshold_mps2": 50.0})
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
) -> dict[str, Any]:
    """Closed-loop MPCs on default trips of the env (5 s horizon, 0.1 s steps).

    Each solver (a fresh controller per trip) drives the first ``n_sections`` sections of
    each seed's default trip at ``level``; the built-in autopilot drives the same sections
    as the reference (``autopilot``). Per solver:

    * ``sim_seconds_per_wall_second``: inside the simulator, decisions included;
    * ``decision_ms``: end to end per control period (context + command + apply): median,
      p95, max; ``command_ms``: the MPC's ``command`` alone;
    * ``solve_ms``: the solver call alone, warm-started, each trip's first solve excluded;
    * ``decisions``, ``solves``, ``holds``, ``fallbacks`` and
      ``fallbacks_per_1000_decisions`` by category.

    A solver that raises is reported with ``error`` instead.
    """
    from controllers.baselines import FixedLevel
    from controllers.registry import make

    out: dict[str, Any] = {"benchmark": "mpc", "horizon_s": horizon_s, "period_s": 0.1,
                           "level": level, "sections_per_trip": n_sections,
                           "seeds": list(seeds), **_machine()}
    # compile / load the kernel and the solvers' code once, outside the timings
    autopilot = partial(FixedLevel, level)
    _closed_loop(autopilot, (10_000,), 1, False, "warm-up")
    ref = _closed_loop(autopilot, seeds, n_sections, progress, "autopilot")
    out["autopilot"] = {
        "sim_seconds_per_wall_second": ref["sim_s"] / max(ref["wall_s"], 1e-12),
        "simulated_s": ref["sim_s"],
    }
    for name in solvers:
        try:
            spec = f"{name}:level={level},horizon={horizon_s}"
            run = _closed_loop(partial(make, spec), seeds, n_sections, progress, name)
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
