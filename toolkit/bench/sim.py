"""``sleepcruise bench sim``: simulated seconds per wall second, env step and reset times.

Every benchmark drives its trips with :func:`controllers.episode.run_episode`, the one trip
loop, with float64 actions (the levels pass to the env unrounded).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from controllers.base import Controller
from toolkit.bench.machine import machine, map_of


class _UniformLevels(Controller):
    """Levels drawn uniformly from [0, 10] by one generator across all trips (not reseeded)."""

    def __init__(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        return float(self._rng.uniform(0, 10))


def bench_sim(
    n_trips: int = 6, seed: int = 0, progress: bool = False, backend: str = "numba",
    setting: int | None = None, env_config: Any = None,
) -> dict[str, Any]:
    """Simulation speed on the default config: one env, one core, 100 Hz physics.

    ``backend``: ``sim.backend`` ("numba" or "sumo"); with "sumo" the built-in backend runs
    the same trips in the same call as the reference (``reference``). ``setting``: the trips'
    traffic setting (None: the default config's). ``env_config``: the env config the trips
    drive (an :class:`envs.config.EnvConfig` or a dict of overrides, e.g. ``{"map": {"kind":
    "carla-town07"}}``; None: EnvConfig's defaults, the generated map); ``backend``,
    ``setting`` and the disabled wake-up are set on top of it. The result's ``map`` names the
    map driven (:func:`toolkit.bench.machine.map_of`).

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

    env = SleepCruiseEnv(env_config, sleep__threshold_mps2=50.0, sim__backend=backend,
                         traffic__setting_index=setting)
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
            for k, v in bench_sim(n_trips, seed, progress, "numba", setting, env_config).items()
            if k in ("backend", "sim_seconds_per_wall_second", "vehicles_mean", "simulated_s")
        }
    return {
        "benchmark": "sim",
        "map": map_of(env.config),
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
        **machine(),
    }
