"""OSQP vs CasADi on the same step contexts, recorded on real default trips of the env.

:func:`bench_mpc_replay` drives the first sections of default trips with ``mpc-osqp`` seated
(:func:`controllers.episode.run_episode`), records every
:class:`envs.vehicle.longitudinal.LongitudinalContext` the simulation hands the MPC, and then

* replays those contexts through a fresh ``mpc-osqp`` and a fresh ``mpc-casadi`` (each
  warm-starting from its own previous plan): build time, the first (cold) solve, per-solve
  wall times (the solver call alone), whole-``command`` times, iterations and fallbacks;
* solves the linear MPC's step problems of that replay with both solvers and reports how far
  their first moves u₀ differ (all problems, and those on straight road within the
  horizon's reach, :func:`is_straight`, where both models agree up to the lateral axis).

The closed-loop solve times on default trips are :func:`toolkit.bench.mpc.bench_mpc_env`; both run
from ``sleepcruise bench mpc``. Measured figures belong in docs/performance.md.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from controllers.episode import run_episode
from controllers.mpc.base import MpcBase
from controllers.mpc.casadi_mpc import CasadiMPC
from controllers.mpc.osqp_mpc import OsqpMPC
from controllers.mpc.problem import StepProblem
from controllers.registry import make
from envs.gym.env import SleepCruiseEnv
from envs.vehicle.longitudinal import LongitudinalContext

#: a step whose road within the horizon's reach bends less than this (1/m; radius ≥ 1 km)
#: counts as straight: the nonlinear MPC's lateral axis is then (nearly) idle and both MPCs
#: solve about the same QP
STRAIGHT_KAPPA_1PM = 1e-3


def is_straight(problem: StepProblem) -> bool:
    """No curve (|κ| > :data:`STRAIGHT_KAPPA_1PM`) on the road the plan can reach: from a
    curvature ramp behind the car to one ramp past the last linearisation position."""
    nl = problem.nonlinear
    reach = float(problem.linear.s_lin[-1]) + nl.curve_transition_m
    near = (nl.kappa_start < reach) & (nl.kappa_end > -nl.curve_transition_m)
    return bool(np.all(np.abs(nl.seg_kappa[near]) <= STRAIGHT_KAPPA_1PM))


def _stats_ms(times_s: list[float]) -> dict[str, float]:
    arr = np.asarray(times_s) * 1e3
    if arr.size == 0:
        return {"median_ms": float("nan"), "p95_ms": float("nan"), "max_ms": float("nan")}
    return {
        "median_ms": float(np.median(arr)),
        "p95_ms": float(np.percentile(arr, 95)),
        "max_ms": float(np.max(arr)),
    }


def _abs_stats(diff: np.ndarray) -> dict[str, float | int]:
    ok = diff[np.isfinite(diff)]
    nan = float("nan")
    return {
        "n_compared": int(ok.size),
        "median_abs_mps2": float(np.median(ok)) if ok.size else nan,
        "p95_abs_mps2": float(np.percentile(ok, 95)) if ok.size else nan,
        "max_abs_mps2": float(np.max(ok)) if ok.size else nan,
    }


def record_contexts(
    seeds: tuple[int, ...] = (0,),
    n_sections: int = 2,
    level: float = 5.0,
    horizon_s: float = 5.0,
    env_config: Any = None,
) -> list[LongitudinalContext]:
    """The contexts ``mpc-osqp`` saw driving the first ``n_sections`` of each seed's trip
    (of ``env_config``, an EnvConfig or a dict of overrides, None: the default config; the
    infant's wake-up disabled on top of it, so every trip runs its sections)."""
    contexts: list[LongitudinalContext] = []
    for seed in seeds:
        ctrl = make(f"mpc-osqp:level={level},horizon={horizon_s}")
        mpc = ctrl.low_level()
        assert isinstance(mpc, MpcBase)
        command = mpc.command

        def recording(ctx: LongitudinalContext, command=command) -> float:
            contexts.append(ctx)
            return command(ctx)

        mpc.command = recording  # type: ignore[method-assign]
        env = SleepCruiseEnv(env_config, sleep__threshold_mps2=50.0)
        run_episode(ctrl, env, seed=seed, max_sections=n_sections)
    return contexts


def replay(mpc: MpcBase, contexts: list[LongitudinalContext]) -> dict[str, Any]:
    """Feed ``contexts`` to ``mpc`` in order (its solver built first, outside the timings)."""
    t0 = time.perf_counter()
    mpc.command(contexts[0])  # builds the solver (what a trip's first step pays once)
    build_s = time.perf_counter() - t0
    mpc.reset()
    t0 = time.perf_counter()
    for ctx in contexts:
        mpc.command(ctx)
    wall = time.perf_counter() - t0
    solves = mpc.solve_times_s
    out: dict[str, Any] = {
        "n_contexts": len(contexts),
        "n_solves": len(solves),
        "build_s": build_s,
        "cold_solve_ms": 1e3 * solves[0] if solves else float("nan"),
    }
    out.update(_stats_ms(solves[1:]))
    cmd = _stats_ms(mpc.command_times_s[1:])
    out["command_median_ms"] = cmd["median_ms"]
    out["command_p95_ms"] = cmd["p95_ms"]
    out["iterations_median"] = float(np.median(mpc.iterations)) if mpc.iterations else 0.0
    out["iterations_max"] = int(max(mpc.iterations)) if mpc.iterations else 0
    out["fallbacks"] = mpc.fallbacks
    out["fallback_reasons"] = dict(mpc.fallback_reasons)
    out["fallbacks_by_category"] = dict(getattr(mpc, "fallbacks_by_category", {}))
    out["holds"] = mpc.holds
    out["replay_wall_s"] = wall
    return out


@contextlib.contextmanager
def recorded_problems(mpc: MpcBase) -> Iterator[list[StepProblem]]:
    """Collect, while the block runs, every step problem ``mpc`` hands to its solver."""
    problems: list[StepProblem] = []
    solve = mpc._solve

    def recording(problem: StepProblem) -> Any:
        problems.append(problem)
        return solve(problem)

    mpc._solve = recording  # type: ignore[method-assign]
    try:
        yield problems
    finally:
        del mpc._solve


def problems_of(mpc: MpcBase, contexts: list[LongitudinalContext]) -> list[StepProblem]:
    """The step problems ``mpc`` solves when fed ``contexts`` in order (holds and infeasible
    steps have none)."""
    with recorded_problems(mpc) as problems:
        mpc.reset()
        for ctx in contexts:
            mpc.command(ctx)
    return problems


def first_move_differences(
    problems: list[StepProblem], first: MpcBase, second: MpcBase
) -> np.ndarray:
    """|u₀(first) − u₀(second)| (m/s²) over the same problems, solved in sequence (each
    solver warm-starts from its own previous solution). NaN where either solve failed."""
    out = np.full(len(problems), np.nan)
    for i, prob in enumerate(problems):
        first._prepare(prob)
        second._prepare(prob)
        a = first._solve(prob)
        b = second._solve(prob)
        if a is not None and b is not None:
            out[i] = abs(float(a.u_mps2[0]) - float(b.u_mps2[0]))
    return out


def bench_mpc_replay(
    seeds: tuple[int, ...] = (0,),
    n_sections: int = 2,
    level: float = 5.0,
    horizon_s: float = 5.0,
    n_compare: int | None = None,
    env_config: Any = None,
) -> dict[str, Any]:
    """Replay timings of ``mpc-osqp`` and ``mpc-casadi`` and their first-move agreement.

    ``env_config``: the env config of the recorded trips (an :class:`envs.config.EnvConfig` or
    a dict of overrides such as ``{"map": {"kind": "carla-town07"}}``; None: EnvConfig's
    defaults, the generated map). Returns ``osqp`` and ``casadi`` (build s, cold solve,
    median/p95/max solve ms, command times, iterations, fallbacks), ``first_move``
    (median/p95/max |Δu₀| in m/s² over the first ``n_compare`` problems, all by default, and
    over the straight-road ones among them) and ``config`` (its ``map``: the map recorded on).
    """
    from envs.config import make_env_config
    from toolkit.bench.machine import map_of

    cfg = make_env_config(env_config)
    contexts = record_contexts(seeds, n_sections, level, horizon_s, cfg)
    opts = {"horizon_s": horizon_s, "level": level}
    result: dict[str, Any] = {}
    for name, cls in (("osqp", OsqpMPC), ("casadi", CasadiMPC)):
        result[name] = replay(cls(**opts), contexts)
    problems = problems_of(OsqpMPC(**opts), contexts)[:n_compare]
    diff = first_move_differences(problems, OsqpMPC(**opts), CasadiMPC(**opts))
    straight = np.array([is_straight(p) for p in problems], dtype=bool)
    result["first_move"] = {
        "n_problems": len(problems),
        **_abs_stats(diff),
        "straight": {"n_problems": int(straight.sum()), **_abs_stats(diff[straight])},
    }
    result["config"] = {
        "source": "contexts recorded on default env trips (mpc-osqp seated)",
        "map": map_of(cfg),
        "seeds": list(seeds),
        "sections_per_trip": n_sections,
        "horizon_s": horizon_s,
        "level": level,
        "n_contexts": len(contexts),
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
    }
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--sections", type=int, default=2)
    parser.add_argument("--level", type=float, default=5.0)
    parser.add_argument("--horizon-s", type=float, default=5.0)
    parser.add_argument("--n-compare", type=int, default=None)
    args = parser.parse_args(argv)
    res = bench_mpc_replay(
        seeds=tuple(args.seeds),
        n_sections=args.sections,
        level=args.level,
        horizon_s=args.horizon_s,
        n_compare=args.n_compare,
    )
    print(json.dumps(res, indent=2, default=float))


if __name__ == "__main__":
    main()
