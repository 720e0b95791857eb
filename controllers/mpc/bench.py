"""Benchmark of the two MPCs in closed loop on the synthetic plant (:mod:`.synthetic`).

``bench_mpc`` runs each solver on the same randomised urban scenario (a 40 mph straight, a
60 m-radius curve, a red signal that turns green, a 25 mph section, a slower lead vehicle;
red duration, lead speed and start drawn from ``seed``) and reports per-solve wall times
(the solver call alone, the first — cold — solve reported separately) and whole-``command``
times. It then replays the linear MPC's problems from a straight-road trip with a slower lead
(where the linear model is exact) through both solvers and reports how far their first moves
differ.

Run ``python -m controllers.mpc.bench`` (``--help`` for options); it prints JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from typing import Any

import numpy as np

from controllers.mpc.casadi_mpc import CasadiMPC
from controllers.mpc.common import MpcBase
from controllers.mpc.osqp_mpc import OsqpMPC
from controllers.mpc.problem import StepProblem
from controllers.mpc.synthetic import Lead, run_trip, straight_scenario, urban_scenario


def _stats_ms(times_s: list[float]) -> dict[str, float]:
    arr = np.asarray(times_s) * 1e3
    if arr.size == 0:
        return {"median_ms": float("nan"), "p95_ms": float("nan"), "max_ms": float("nan")}
    return {
        "median_ms": float(np.median(arr)),
        "p95_ms": float(np.percentile(arr, 95)),
        "max_ms": float(np.max(arr)),
    }


def _closed_loop(ctrl: MpcBase, scn: Any, level: float, n_steps: int) -> dict[str, Any]:
    t0 = time.perf_counter()
    log = run_trip(ctrl, scn, level, max_time_s=n_steps * ctrl.period_s)
    wall = time.perf_counter() - t0
    solves = ctrl.solve_times_s
    out: dict[str, Any] = {"n_solves": len(solves), "cold_solve_ms": 1e3 * solves[0]}
    out.update(_stats_ms(solves[1:]))
    cmd = _stats_ms(ctrl.command_times_s[1:])
    out["command_median_ms"] = cmd["median_ms"]
    out["command_p95_ms"] = cmd["p95_ms"]
    out["iterations_median"] = float(np.median(ctrl.iterations)) if ctrl.iterations else 0.0
    out["iterations_max"] = int(max(ctrl.iterations)) if ctrl.iterations else 0
    out["fallbacks"] = ctrl.fallbacks
    out["fallback_reasons"] = dict(ctrl.fallback_reasons)
    out["trip_wall_s"] = wall
    out["max_over_limit_mps"] = float(np.nanmax(log.speed_mps - log.limit_mps))
    out["red_crossings"] = log.stop_lines_passed_red
    return out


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


def record_problems(ctrl: MpcBase, scn: Any, level: float, n_steps: int) -> list[StepProblem]:
    """The step problems ``ctrl`` solved on ``scn`` in closed loop."""
    problems: list[StepProblem] = []
    solve = ctrl._solve

    def recording(problem: StepProblem) -> Any:
        problems.append(problem)
        return solve(problem)

    ctrl._solve = recording  # type: ignore[method-assign]
    try:
        run_trip(ctrl, scn, level, max_time_s=n_steps * ctrl.period_s)
    finally:
        del ctrl._solve
    return problems


def straight_comparison_scenario() -> Any:
    """Straight 15 m/s road, a 9 m/s lead 60 m ahead, ETA 10 % tighter than the limit allows."""
    return straight_scenario(
        length_m=800.0,
        limit_mps=15.0,
        start_speed_mps=10.0,
        lead=Lead(rear0_m=60.0, speed_mps=9.0, exit_m=450.0),
        eta_factor=0.9,
    )


def bench_mpc(
    horizon_s: float = 5.0,
    period_s: float = 0.1,
    n_steps: int = 600,
    seed: int = 0,
    level: float = 5.0,
    n_compare: int = 300,
) -> dict[str, Any]:
    """Closed-loop timings of ``mpc-osqp`` and ``mpc-casadi`` and their first-move agreement.

    Returns a dict with ``osqp`` and ``casadi`` (median/p95/max solve ms, cold solve, command
    times, iterations, fallbacks, build seconds, limit and signal checks), ``first_move``
    (median/p95/max |Δu₀| in m/s² over ``n_compare`` straight-road problems) and ``config``.
    """
    rng = np.random.default_rng(seed)
    scn = urban_scenario(
        red_until_s=float(rng.uniform(30.0, 45.0)),
        lead_speed_mps=float(rng.uniform(4.5, 6.5)),
        lead_rear0_m=float(rng.uniform(640.0, 700.0)),
    )
    opts = {"horizon_s": horizon_s, "period_s": period_s}
    result: dict[str, Any] = {}
    for name, cls in (("osqp", OsqpMPC), ("casadi", CasadiMPC)):
        ctrl = cls(**opts)
        # build outside the timings (what a trip's first step pays once)
        t0 = time.perf_counter()
        run_trip(ctrl, scn, level, max_time_s=period_s)
        build_s = time.perf_counter() - t0
        res = _closed_loop(ctrl, scn, level, n_steps)
        res["build_s"] = build_s
        result[name] = res
    problems = record_problems(OsqpMPC(**opts), straight_comparison_scenario(), level, n_compare)
    diff = first_move_differences(problems, OsqpMPC(**opts), CasadiMPC(**opts))
    ok = diff[np.isfinite(diff)]
    result["first_move"] = {
        "n_problems": len(problems),
        "n_compared": int(ok.size),
        "median_abs_mps2": float(np.median(ok)) if ok.size else float("nan"),
        "p95_abs_mps2": float(np.percentile(ok, 95)) if ok.size else float("nan"),
        "max_abs_mps2": float(np.max(ok)) if ok.size else float("nan"),
    }
    result["config"] = {
        "horizon_s": horizon_s,
        "period_s": period_s,
        "n_steps": n_steps,
        "seed": seed,
        "level": level,
        "red_until_s": scn.signals[0].red_until_s,
        "lead_speed_mps": scn.lead.speed_mps if scn.lead else None,
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
    }
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--horizon-s", type=float, default=5.0)
    parser.add_argument("--period-s", type=float, default=0.1)
    parser.add_argument("--n-steps", type=int, default=600)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--level", type=float, default=5.0)
    parser.add_argument("--n-compare", type=int, default=300)
    args = parser.parse_args(argv)
    res = bench_mpc(
        horizon_s=args.horizon_s,
        period_s=args.period_s,
        n_steps=args.n_steps,
        seed=args.seed,
        level=args.level,
        n_compare=args.n_compare,
    )
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
