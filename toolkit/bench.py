"""Benchmarks: performance claims live here, not in unit tests
(docs/architecture.md#performance-intent).

Every benchmark drives its trips with :func:`controllers.episode.run_episode`, the one trip
loop, with float64 actions (the levels pass to the env unrounded).
"""

from __future__ import annotations

import os
import platform
import time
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


def bench_sim(n_trips: int = 6, seed: int = 0, progress: bool = False) -> dict[str, Any]:
    """Simulation speed on the default config: one env, one core, 100 Hz physics.

    Drives ``n_trips`` full default routes at random levels (the infant's wake-up is disabled
    so every trip runs all its sections; wake-ups do not change the cost of a section).
    Returns ``sim_seconds_per_wall_second`` (inside the simulator), ``env_step_ms_median`` and
    ``env_step_ms_p95`` (whole ``env.step``: simulation + features + reward), plus context.
    """
    from tqdm import tqdm

    from controllers.baselines import FixedLevel
    from controllers.episode import run_episode
    from envs.env import SleepCruiseEnv

    env = SleepCruiseEnv(sleep={"threshold_mps2": 50.0})
    levels = _UniformLevels(seed)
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
        return res

    backend.drive_section = timed_drive
    try:
        for trip in tqdm(range(n_trips), desc="bench sim", disable=not progress):
            ep = run_episode(levels, env, seed=int(seed) * 1000 + trip, action_dtype=np.float64)
            steps_ms += [t * 1e3 for t in ep.step_times_s]
    finally:
        backend.drive_section = drive
    return {
        "benchmark": "sim",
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


def bench_mpc_env(
    solvers: tuple[str, ...] = ("mpc-osqp", "mpc-casadi"),
    n_sections: int = 3,
    seeds: tuple[int, ...] = (0, 1),
    level: float = 5.0,
    horizon_s: float = 5.0,
    progress: bool = False,
) -> dict[str, Any]:
    """Closed-loop MPC solve times on default trips of the env (5 s horizon, 0.1 s steps).

    Each solver drives the first ``n_sections`` sections of each seed's default trip at
    ``level``; its per-step solve times (the solver call alone, warm-started) are pooled.
    Returns per solver ``solve_ms_median``, ``solve_ms_p95``, ``solve_ms_max``, ``solves``,
    ``fallbacks`` and ``command_ms_median`` (all of ``command``: problem update + solve).
    """
    from tqdm import tqdm

    from controllers.episode import run_episode
    from controllers.registry import make
    from envs.env import SleepCruiseEnv

    out: dict[str, Any] = {"benchmark": "mpc", "horizon_s": horizon_s, "period_s": 0.1,
                           "level": level, "sections_per_trip": n_sections,
                           "seeds": list(seeds), **_machine()}
    for name in solvers:
        times: list[float] = []
        cmd: list[float] = []
        fallbacks = 0
        for seed in tqdm(seeds, desc=name, disable=not progress):
            ctrl = make(f"{name}:level={level},horizon={horizon_s}")
            env = SleepCruiseEnv(sleep={"threshold_mps2": 50.0})
            run_episode(ctrl, env, seed=seed, max_sections=n_sections, action_dtype=np.float64)
            mpc = env.low_level
            times += list(mpc.solve_times_s[1:])  # the first solve includes the build
            cmd += list(getattr(mpc, "command_times_s", [])[1:])
            fallbacks += int(mpc.fallbacks)
        t = np.asarray(times) * 1e3
        out[name] = {
            "solve_ms_median": float(np.median(t)),
            "solve_ms_p95": float(np.percentile(t, 95)),
            "solve_ms_max": float(t.max()),
            "solves": int(t.size),
            "fallbacks": fallbacks,
            "command_ms_median": float(np.median(cmd) * 1e3) if cmd else float("nan"),
        }
    return out
