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

:func:`bench_population` times the population trainer (:mod:`controllers.ppo.population`: K
members of one network in one process) and reports, per policy and population size K, the
paper schedule's CPU seconds per member next to the env floor measured in the same process
(40,000 × the median env step of the same run; issue 21)::

    python -m toolkit.bench.train --population 1,4 --iterations 15
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from controllers.baselines import FixedLevel
from controllers.episode import run_episode
from controllers.ppo.callbacks import TrainingLog
from controllers.ppo.config import POLICIES, TrainConfig, make_train_config
from controllers.ppo.config import resolve_env_config as _resolve
from controllers.ppo.low_level import check_low_level, make_low_level
from controllers.ppo.model import make_model
from controllers.ppo.training_env import make_vec_env
from envs.config import EnvConfig
from envs.gym.env import SleepCruiseEnv
from toolkit.bench.machine import map_of

PAPER_ITERATIONS = 2000
PAPER_N_STEPS = 20
TARGET_SECONDS = 180.0
#: env steps of one member's paper schedule (2000 iterations × 20 sections)
PAPER_ENV_STEPS = PAPER_ITERATIONS * PAPER_N_STEPS
#: issue 21's target at K = 4 on one core: CPU seconds per member ≤ this × the env floor
POPULATION_TARGET_RATIO = {"lstm": 1.5, "mlp": 1.5, "transformer": 2.0}
#: the largest population :func:`bench_population` (and ``--population``) accepts
POPULATION_MAX = 64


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


def parse_populations(text: str, flag: str = "--population") -> tuple[int, ...]:
    """``"1,2,4"`` → ``(1, 2, 4)``; raises ValueError naming ``flag``, the value and what is
    allowed (integers 1..POPULATION_MAX, comma-separated, none repeated)."""
    allowed = (f"allowed comma-separated population sizes, each an integer in "
               f"1..{POPULATION_MAX} (e.g. 4 or 1,2,4,8,16)")
    parts = [p.strip() for p in str(text).split(",")]
    if not parts or any(not p for p in parts):
        raise ValueError(f"{flag} = {text!r}: an empty entry; {allowed}")
    sizes = []
    for p in parts:
        try:
            k = int(p)
        except ValueError:
            raise ValueError(f"{flag} = {text!r}: {p!r} is not an integer; {allowed}") from None
        if not 1 <= k <= POPULATION_MAX:
            raise ValueError(f"{flag} = {text!r}: {k} is out of range; {allowed}")
        sizes.append(k)
    dup = sorted({k for k in sizes if sizes.count(k) > 1})
    if dup:
        raise ValueError(f"{flag} = {text!r}: {', '.join(map(str, dup))} repeated; {allowed}")
    return tuple(sizes)


def _warm_route_cache(configs: Sequence[TrainConfig]) -> int:
    """Reset one env to every trip of the members' pools, so that the timed iterations meet
    planned routes; returns the trips reset.

    The route planner caches by trip (:func:`envs.sim.scenario._route_cached`): in a
    2000-iteration run each pool trip is planned once, an amortised 0.7 s, so planning on the
    first visit of each trip inside 20 timed iterations would charge a short benchmark with a
    cost that the paper's schedule hardly sees.
    """
    done: set[tuple[str, int]] = set()
    for cfg in configs:
        seeds = cfg.pool_seeds()
        if seeds is None:  # the fresh regime: every trip is new, nothing to warm
            continue
        key = cfg.env_config.model_dump_json()
        todo = [int(s) for s in seeds if (key, int(s)) not in done]
        if not todo:
            continue
        env = SleepCruiseEnv(config=cfg.env_config)
        try:
            for s in todo:
                env.reset(options={"trip_seed": s})
                done.add((key, s))
        finally:
            env.close()
    return len(done)


def _timed(record: list[float], fn: Callable[..., Any],
           marks: list[int] | None = None, times: list[float] | None = None
           ) -> Callable[..., Any]:
    """``fn`` wrapped to append its process CPU seconds to ``record`` (and, with ``marks``,
    how many env steps ``times`` held when it started and ended)."""

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        if marks is not None and times is not None:
            marks.append(len(times))
        c0 = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            record.append(time.process_time() - c0)
            if marks is not None and times is not None:
                marks.append(len(times))

    return wrapper


def _population_run(policy: str, k: int, iterations: int, warmup: int, seed: int,
                    num_threads: int, data_regime: str, pool_size: int,
                    env_config: EnvConfig | None = None) -> dict[str, Any]:
    """One population of ``k`` members of ``policy`` trained for ``iterations`` on
    ``env_config`` (None: the members' default env); its figures."""
    from controllers.ppo.population import MemberSpec, PopulationTrainer

    configs = [make_train_config(policy, iterations=iterations, seed=s, checkpoint_every=10**6,
                                 data_regime=data_regime, pool_size=pool_size,
                                 num_threads=num_threads, env_config=env_config)
               for s in range(seed, seed + k)]
    warmed = _warm_route_cache(configs)
    members = [MemberSpec(f"seed{c.seed}", c) for c in configs]
    times: list[float] = []
    rollout_s: list[float] = []
    update_s: list[float] = []
    log_s: list[float] = []
    cpu_times: list[float] = []
    marks: list[int] = []  # len(times) at each rollout's start and end
    with tempfile.TemporaryDirectory(prefix="sleepcruise-bench-pop-") as tmp:
        trainer = PopulationTrainer(members, Path(tmp) / "population", progress=False,
                                    env_step_times=times)
        # wrapped on the instance: set-up, the first resets, the final checkpoint and the
        # saving of the members are outside the timed calls
        trainer._rollout = _timed(rollout_s, trainer._rollout, marks, times)  # type: ignore[method-assign]
        trainer._update = _timed(update_s, trainer._update)  # type: ignore[method-assign]
        trainer._log_iteration = _timed(log_s, trainer._log_iteration)  # type: ignore[method-assign]
        # each env step's CPU seconds too: the floor in the iterations' clock (the wall
        # seconds of env_step_times grow with the machine's load, CPU seconds hardly)
        trainer._step_env = _timed(cpu_times, trainer._step_env)  # type: ignore[method-assign]
        c0 = time.process_time()
        trainer.train()
        total_cpu = time.process_time() - c0
    n = len(rollout_s)
    if n != iterations or len(update_s) != n or len(log_s) != n:
        raise RuntimeError(f"{policy} x{k}: timed {n} rollouts, {len(update_s)} updates, "
                           f"{len(log_s)} log writes for {iterations} iterations")
    roll, upd, log = (np.array(x[warmup:]) for x in (rollout_s, update_s, log_s))
    per_iteration = float(np.mean(roll + upd + log))
    spans = [(marks[2 * i], marks[2 * i + 1]) for i in range(warmup, n)]
    env_per_iteration = [float(np.sum(times[a:b])) for a, b in spans]
    steps = np.array([t for a, b in spans for t in times[a:b]])
    median_step = float(np.median(steps))
    if len(cpu_times) != len(times):
        raise RuntimeError(f"{policy} x{k}: {len(cpu_times)} env steps timed in CPU seconds, "
                           f"{len(times)} in wall seconds")
    median_cpu_step = float(np.median([t for a, b in spans for t in cpu_times[a:b]]))
    per_member = PAPER_ITERATIONS * per_iteration / k
    floor = PAPER_ENV_STEPS * median_step
    ratio = per_member / floor
    target = POPULATION_TARGET_RATIO[policy]
    n_steps = configs[0].n_steps
    return {
        "members": k,
        "seconds_per_member_for_paper_schedule": per_member,
        "env_floor_s_for_paper_schedule": floor,
        "ratio_to_env_floor": ratio,
        "target_ratio": target,
        "meets_target": bool(math.isfinite(ratio) and ratio <= target),
        "cpu_s_per_iteration": per_iteration,
        "rollout_s_per_iteration": float(np.mean(roll)),
        "update_s_per_iteration": float(np.mean(upd)),
        "log_s_per_iteration": float(np.mean(log)),
        "env_s_per_iteration": float(np.mean(env_per_iteration)),
        "env_step_s_median": median_step,
        # the same floor in CPU seconds (the iterations' clock), robust to the machine's load
        "env_floor_cpu_s_for_paper_schedule": PAPER_ENV_STEPS * median_cpu_step,
        "ratio_to_env_floor_cpu": per_member / (PAPER_ENV_STEPS * median_cpu_step),
        "env_steps_timed": int(steps.size),
        "iterations": iterations,
        "iterations_timed": n - warmup,
        "warmup": warmup,
        "n_steps": n_steps,
        "total_cpu_s": total_cpu,
        "pool_trips_warmed": warmed,
    }


def bench_population(policies: Sequence[str] = POLICIES, populations: Sequence[int] = (4,),
                     iterations: int = 20, warmup: int = 3, seed: int = 0,
                     num_threads: int = 1, data_regime: str = "pool",
                     pool_size: int = 100,
                     env_config: EnvConfig | dict | None = None) -> dict[str, Any]:
    """Time the population trainer: K members of one network trained in one process.

    For each policy and each K, K members (seeds ``seed`` … ``seed + K - 1``, the paper's
    defaults otherwise) train for ``iterations`` in a temporary folder after the route cache
    is warmed (:func:`_warm_route_cache`); each iteration's process CPU time is taken around
    the trainer's rollout, update and log writing (set-up, the first resets, the final
    checkpoint and the saving are outside), the first ``warmup`` iterations left out.

    Args:
        policies: which networks to time.
        populations: population sizes K (1..POPULATION_MAX each).
        iterations: iterations per population (more than ``warmup``).
        warmup: first iterations left out of the figures.
        seed: the first member's seed.
        num_threads: torch threads (issue 21's target is for one core: 1).
        data_regime, pool_size: the members' training data (the paper: a pool of 100 trips).
        env_config: the members' env (an EnvConfig or a dict of overrides, e.g. ``{"map":
            {"kind": "carla-town07"}}``; None: the default env, the generated map).

    Returns:
        ``{policy: {str(K): {"seconds_per_member_for_paper_schedule" (2000 × mean CPU
        seconds per iteration / K), "env_floor_s_for_paper_schedule" (40,000 × the median
        wall seconds of the member env steps of the timed iterations), "ratio_to_env_floor",
        "target_ratio" (1.5 lstm and mlp, 2.0 transformer; issue 21's target at K = 4),
        "meets_target", "rollout_s_per_iteration", "update_s_per_iteration",
        "log_s_per_iteration", "env_s_per_iteration" (the env steps' sum, wall seconds),
        "env_floor_cpu_s_for_paper_schedule" and "ratio_to_env_floor_cpu" (the floor in the
        iterations' clock, CPU seconds: less sensitive to a loaded machine), "members",
        "iterations", …}}, …, "map": {...}, "_machine": {...}}``; ``map`` names the map the
        members drove (:func:`toolkit.bench.machine.map_of`); the per-iteration figures are
        for the whole population (all K members).
    """
    bad = [p for p in policies if p not in POLICIES]
    if bad or not policies:
        raise ValueError(f"policies {list(policies)}: allowed a non-empty list of {POLICIES}")
    sizes = [int(k) for k in populations]
    if not sizes or any(isinstance(k, bool) or not 1 <= k <= POPULATION_MAX for k in sizes):
        raise ValueError(f"populations = {list(populations)}: allowed population sizes, each an "
                         f"integer in 1..{POPULATION_MAX}")
    if warmup < 0 or iterations <= warmup:
        raise ValueError(f"iterations = {iterations}, warmup = {warmup}: allowed warmup >= 0 "
                         "and iterations > warmup (at least one timed iteration)")
    cfg = _resolve(env_config)
    torch.set_num_threads(num_threads)
    result: dict[str, Any] = {}
    for policy in policies:
        result[policy] = {str(k): _population_run(policy, k, iterations, warmup, seed,
                                                  num_threads, data_regime, pool_size, cfg)
                          for k in sizes}
    result["map"] = map_of(cfg)
    result["_machine"] = {
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "paper_schedule": f"{PAPER_ITERATIONS} iterations x {PAPER_N_STEPS} steps",
        "clock": "process CPU seconds (time.process_time) for the iterations; wall seconds "
                 "for the env steps of the floor",
        "data_regime": data_regime,
        "pool_size": pool_size if data_regime == "pool" else None,
        "populations": sizes,
    }
    return result


def population_table(res: dict[str, Any]) -> list[str]:
    """Readable lines of a :func:`bench_population` result (one per policy and K)."""
    lines = [f"{'policy':<12} {'K':>3} {'s/member':>9} {'env floor':>9} {'ratio':>6} "
             f"{'target':>7}  {'ratio(cpu floor)':>16}  {'rollout':>8} {'update':>8} "
             f"{'env':>8}  (s per iteration)"]
    for policy, by_k in res.items():
        if policy.startswith("_") or policy == "map":
            continue
        for k, r in by_k.items():
            mark = "yes" if r["meets_target"] else "no"
            lines.append(
                f"{policy:<12} {k:>3} {r['seconds_per_member_for_paper_schedule']:9.1f} "
                f"{r['env_floor_s_for_paper_schedule']:9.1f} {r['ratio_to_env_floor']:6.2f} "
                f"<={r['target_ratio']:<4.1f}{mark:>3}  {r['ratio_to_env_floor_cpu']:16.2f}  "
                f"{r['rollout_s_per_iteration']:8.4f} "
                f"{r['update_s_per_iteration']:8.4f} {r['env_s_per_iteration']:8.4f}")
    m = res.get("_machine", {})
    lines.append(f"paper schedule {m.get('paper_schedule', '')}, CPU seconds per member; "
                 f"{m.get('cpu_count')} CPUs, load {m.get('load_average')}, "
                 f"{m.get('torch_threads')} torch thread(s)")
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m toolkit.bench.train [--iterations N] [--policies lstm,mlp] [--n-envs N]``;
    ``--population 1,4`` times the population trainer instead (:func:`bench_population`)."""
    import argparse
    import json

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=None,
                    help="iterations per policy (default 50; with --population 20)")
    ap.add_argument("--n-steps", type=int, default=20)
    ap.add_argument("--policies", default=",".join(POLICIES))
    ap.add_argument("--n-envs", type=int, default=1)
    ap.add_argument("--vec-env", choices=("dummy", "subproc"), default="dummy")
    ap.add_argument("--low-level", default=None,
                    help="controller spec in the longitudinal seat, e.g. mpc-osqp")
    ap.add_argument("--env-steps", type=int, default=200)
    ap.add_argument("--sb3-ppo", action="store_true",
                    help="time sb3's PPO instead of FastPPO (same training; for comparison)")
    ap.add_argument("--population", default=None,
                    help="population sizes K, comma-separated (e.g. 1,4): time the population "
                    "trainer instead (CPU seconds per member vs the env floor)")
    ap.add_argument("--warmup", type=int, default=3,
                    help="with --population: first iterations left out of the figures")
    ap.add_argument("--pool-size", type=int, default=100,
                    help="with --population: trips in the members' pool")
    args = ap.parse_args(argv)
    policies = tuple(p for p in args.policies.split(",") if p)
    if args.population is not None:
        try:
            sizes = parse_populations(args.population)
        except ValueError as err:
            ap.error(str(err))
        res = bench_population(policies, sizes,
                               iterations=20 if args.iterations is None else args.iterations,
                               warmup=args.warmup, pool_size=args.pool_size)
        print(json.dumps(res, indent=2))
        return
    res = bench_train(policies, 50 if args.iterations is None else args.iterations, args.n_steps,
                      n_envs=args.n_envs, vec_env=args.vec_env, low_level=args.low_level,
                      env_steps=args.env_steps, lean=not args.sb3_ppo)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
