"""Training-speed benchmark of the PPO agents (performance claims live in a benchmark with
recorded figures, not in unit tests; see docs/architecture.md#performance-intent).

:func:`bench_train` trains each policy for a few iterations on the default env (6 km route,
300 m sections) and extrapolates the paper's schedule (§V-A: 2000 iterations × 20 steps). It
splits each iteration into rollout time (env steps + policy forward passes) and update time
(PPO epochs), and times the env alone at a fixed level, so that a miss of the target (≤ 3 min
per model) can be attributed. Wall times depend on the machine's load; the result records the
load average and the CPU count next to the figures.

``low_level`` (e.g. ``"mpc-osqp"``) times training over an MPC in the longitudinal seat
("RL over MPC"; :mod:`controllers.ppo.low_level`), the env-alone figure then with that MPC::

    python -m toolkit.bench.train --policies lstm --iterations 5 --low-level mpc-osqp
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from controllers.baselines import FixedLevel
from controllers.episode import run_episode
from controllers.ppo.callbacks import TrainingLog
from controllers.ppo.config import POLICIES
from controllers.ppo.config import resolve_env_config as _resolve
from controllers.ppo.low_level import check_low_level, make_low_level
from controllers.ppo.model import make_model
from controllers.ppo.training_env import make_vec_env
from envs.config import EnvConfig
from envs.gym.env import SleepCruiseEnv

PAPER_ITERATIONS = 2000
PAPER_N_STEPS = 20
TARGET_SECONDS = 180.0


class _Timer(TrainingLog):
    """Records when each rollout starts and ends (wall clock)."""

    def __init__(self, out_dir: Path) -> None:
        super().__init__(out_dir, 0, 10**9, 10**9, 1, progress=False)
        self.starts: list[float] = []
        self.ends: list[float] = []

    def _on_rollout_start(self) -> None:
        self.starts.append(time.perf_counter())

    def _on_rollout_end(self) -> None:
        self.ends.append(time.perf_counter())
        super()._on_rollout_end()


class _FixedOver(FixedLevel):
    """A fixed level over a low-level controller (the env-alone time of an MPC seat)."""

    def __init__(self, level: float, low_level: Any) -> None:
        super().__init__(level)
        self._low = low_level

    def low_level(self) -> Any:
        return self._low


def env_step_seconds(env_config: EnvConfig | dict | None = None, steps: int = 200,
                     level: float = 3.0, seed: int = 0, low_level: str | None = None) -> float:
    """Mean wall seconds per env step (one section) at a fixed level, resets included.

    Drives trips ``seed + 1``, ``seed + 2``, … with :func:`controllers.episode.run_episode`
    until ``steps`` sections are done (after one warm-up section on trip ``seed``);
    ``low_level``: the spec of the controller in the longitudinal seat (None: autopilot).
    """
    env = SleepCruiseEnv(config=_resolve(env_config))
    fixed = _FixedOver(level, make_low_level(check_low_level(low_level)))
    run_episode(fixed, env, options={"trip_seed": seed}, max_sections=1)  # compile / warm caches
    n, trip = 0, seed
    t0 = time.perf_counter()
    while n < steps:
        trip += 1
        n += run_episode(fixed, env, options={"trip_seed": trip}, max_sections=steps - n).sections
    return (time.perf_counter() - t0) / n


def bench_train(policies: Sequence[str] = POLICIES, iterations: int = 50, n_steps: int = 20,
                env_config: EnvConfig | dict | None = None, n_envs: int = 1,
                vec_env: str = "dummy", seed: int = 0, num_threads: int = 1,
                low_level: str | None = None, env_steps: int = 200,
                lean: bool = True) -> dict[str, Any]:
    """Measure PPO training speed per policy.

    Args:
        policies: which extractors to time.
        iterations: iterations timed per policy (the first one, with its warm-up, excluded
            from the rate when there are at least 3).
        n_steps: env steps per env per iteration (paper: 20).
        env_config: env config (default: the toolkit's defaults).
        n_envs, vec_env: parallel envs ("dummy" or "subproc").
        seed: training seed.
        num_threads: torch threads.
        low_level: spec of the longitudinal seat's controller in training and in the env-alone
            figure (None: the autopilot).
        env_steps: sections driven for the env-alone figure.
        lean: time :class:`controllers.ppo.fast_ppo.FastPPO` (what training uses); False:
            sb3's ``PPO`` (the same training, for an old-vs-new comparison in one tree).

    Returns:
        ``{policy: {"iterations_per_second", "seconds_for_paper_schedule",
        "cpu_seconds_for_paper_schedule" (the same in this process's CPU time: about the wall
        time on an idle core; with n_envs > 1 in subprocesses it leaves out their CPU),
        "rollout_s_per_iteration", "update_s_per_iteration", "setup_s", "iterations",
        "n_steps", "n_envs", "vec_env"}, ..., "_machine": {...}}``; the paper schedule is
        2000 iterations × 20 steps, extrapolated from the measured seconds per env step
        (rollout) and per update, so it stays right when ``n_steps`` differs from 20.
    """
    bad = [p for p in policies if p not in POLICIES]
    if bad:
        raise ValueError(f"policies {bad}: allowed {POLICIES}")
    if iterations < 1 or n_steps < 1:
        raise ValueError(f"iterations = {iterations}, n_steps = {n_steps}: must be >= 1")
    torch.set_num_threads(num_threads)
    cfg = _resolve(env_config)
    low_level = check_low_level(low_level)
    result: dict[str, Any] = {}
    for policy in policies:
        with tempfile.TemporaryDirectory(prefix="sleepcruise-bench-") as tmp:
            t_setup = time.perf_counter()
            env = make_vec_env(cfg, n_envs, "fresh", None, seed, vec_env,  # type: ignore[arg-type]
                               low_level=low_level)
            try:
                model = make_model(policy, env, seed=seed, n_steps=n_steps, lean=lean)
                timer = _Timer(Path(tmp))
                setup_s = time.perf_counter() - t_setup
                t0, c0 = time.perf_counter(), time.process_time()
                model.learn(total_timesteps=iterations * n_steps * n_envs, callback=timer,
                            progress_bar=False)
                t_end, c_end = time.perf_counter(), time.process_time()
            finally:
                env.close()
        starts, ends = np.array(timer.starts), np.array(timer.ends)
        skip = 1 if iterations >= 3 else 0  # first rollout includes env reset and warm-up
        rollout = float(np.mean(ends[skip:] - starts[skip:]))
        nxt = np.append(starts[1:], t_end)
        update = float(np.mean(nxt[skip:] - ends[skip:]))
        per_iteration = rollout + update
        per_step = rollout / (n_steps * n_envs)
        paper_s = PAPER_ITERATIONS * (PAPER_N_STEPS * per_step + update)
        cpu_share = (c_end - c0) / (t_end - t0)  # this process's CPU time per wall second
        result[policy] = {
            "iterations_per_second": 1.0 / per_iteration,
            "seconds_for_paper_schedule": paper_s,
            "meets_target": paper_s <= TARGET_SECONDS,
            "cpu_share": cpu_share,
            "cpu_seconds_for_paper_schedule": paper_s * cpu_share,
            "rollout_s_per_iteration": rollout,
            "update_s_per_iteration": update,
            "total_s": t_end - t0,
            "setup_s": setup_s,
            "iterations": iterations,
            "n_steps": n_steps,
            "n_envs": n_envs,
            "vec_env": vec_env,
            "low_level": low_level,
            "algorithm": type(model).__name__,
        }
    env_step = env_step_seconds(cfg, steps=env_steps, low_level=low_level)
    result["_machine"] = {
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "env_step_s": env_step,
        # the env alone at a fixed level (no policy, no PPO): the floor of any policy's figure
        "env_s_for_paper_schedule": env_step * PAPER_ITERATIONS * PAPER_N_STEPS,
        "target_s": TARGET_SECONDS,
        "paper_schedule": f"{PAPER_ITERATIONS} iterations x {PAPER_N_STEPS} steps",
    }
    return result


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m toolkit.bench.train [--iterations N] [--policies lstm,mlp] [--n-envs N]``."""
    import argparse
    import json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--n-steps", type=int, default=20)
    ap.add_argument("--policies", default=",".join(POLICIES))
    ap.add_argument("--n-envs", type=int, default=1)
    ap.add_argument("--vec-env", choices=("dummy", "subproc"), default="dummy")
    ap.add_argument("--low-level", default=None,
                    help="controller spec in the longitudinal seat, e.g. mpc-osqp")
    ap.add_argument("--env-steps", type=int, default=200)
    ap.add_argument("--sb3-ppo", action="store_true",
                    help="time sb3's PPO instead of FastPPO (same training; for comparison)")
    args = ap.parse_args(argv)
    res = bench_train(tuple(args.policies.split(",")), args.iterations, args.n_steps,
                      n_envs=args.n_envs, vec_env=args.vec_env, low_level=args.low_level,
                      env_steps=args.env_steps, lean=not args.sb3_ppo)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
