"""The comfort shield in ``sleepcruise bench mpc``: closed-loop throughput of the shielded
autopilot beside the unshielded one in the same run, and the time of one shield decision.

The shield runs inside the compiled loop (:mod:`envs.kernel.shield`), so its decisions cannot
be timed one by one from Python. Two measurements instead:

* ``in_loop_ms_per_decision``: (wall time shielded − unshielded, the same trips) / decisions:
  the mean cost a decision adds to the loop, everything included;
* ``decision_ms``: median / p95 over states sampled along the shielded trips of one decision
  timed in a compiled batch (:data:`BATCH` calls on the state, the call overhead amortised);
  every fourth state gets a required stop line 25 m ahead, which exercises the bisections.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numba import njit

from envs import kernel as K
from envs.kernel.shield import shield_command

#: decisions per timed batch
BATCH = 2000
#: states sampled along the shielded trips
N_STATES = 200
#: the stop line given to every fourth sampled state (m ahead)
STOP_AHEAD_M = 25.0


@njit(cache=True)
def _decide_batch(n, ego, kf_x, shield_x, rows, g, params, route, u, s, v, seg, gap, lead_v,
                  stop_line):  # pragma: no cover - compiled
    acc = 0.0
    for _ in range(n):
        acc += shield_command(ego, kf_x, shield_x, rows, g, params, route, u, s, v, seg, gap,
                              lead_v, 0.0, stop_line)
    return acc


def _states(ticks: dict[str, np.ndarray]) -> np.ndarray:
    """(N_STATES, 5) sampled (s, v, a, u, gap) of a trip's ticks."""
    n = len(ticks["time_s"])
    idx = np.linspace(0, n - 1, min(N_STATES, n)).astype(int)
    gap = np.where(np.isfinite(ticks["lead_gap_m"]), ticks["lead_gap_m"], K.INF)
    return np.column_stack([ticks["position_m"][idx], ticks["speed_mps"][idx],
                            ticks["accel_long_mps2"][idx], ticks["command_mps2"][idx], gap[idx]])


def time_decisions(env: Any, ticks: dict[str, np.ndarray], level: float) -> np.ndarray:
    """Seconds per shield decision on each sampled state of ``ticks`` (a trip of ``env``,
    whose backend still holds that trip)."""
    b = env.unwrapped.backend
    route = b.scenario.arrays
    params = b.params_at(level).as_array()
    st = b.state
    ego = st.ego.copy()
    rows = b.shield_prediction.rows
    g = b.kernel_globals
    out = []
    for i, (s, v, a, u, gap) in enumerate(_states(ticks)):
        ego[K.E_A] = a
        seg = int(K.seg_at(s, route.seg_start_m, route.seg_end_m, 0))
        stop = s + STOP_AHEAD_M if i % 4 == 3 else K.INF
        args = (ego, st.kf_x, st.shield_x, rows, g, params, route, u, s, v, seg, gap, v, stop)
        _decide_batch(1, *args)
        t0 = time.perf_counter()
        _decide_batch(BATCH, *args)
        out.append((time.perf_counter() - t0) / BATCH)
    return np.asarray(out)


def bench_shield(level: float, seeds: tuple[int, ...], n_sections: int,
                 autopilot: dict[str, Any], closed_loop: Any, progress: bool) -> dict[str, Any]:
    """The shield's entry of ``bench mpc --json``: ``closed_loop`` is the bench's own closed-
    loop driver, ``autopilot`` its result for the unshielded autopilot on the same trips."""
    from controllers.episode import run_episode
    from controllers.registry import make
    from envs.gym.env import SleepCruiseEnv

    spec = f"shield(actn:{level:g})"
    closed_loop(lambda: make(spec), (10_000,), 1, False, "warm-up")
    run = closed_loop(lambda: make(spec), seeds, n_sections, progress, "shield")
    env = SleepCruiseEnv(sleep={"threshold_mps2": 50.0}, record_ticks=True)
    ep = run_episode(make(spec), env, seed=seeds[0], max_sections=n_sections,
                     action_dtype=np.float64)
    sections = ep.record.sections
    decisions = int(sections["shield_decisions"].sum())
    per = time_decisions(env, ep.record.ticks, level)
    shielded = run["sim_s"] / max(run["wall_s"], 1e-12)
    unshielded = autopilot["sim_seconds_per_wall_second"]
    # the wall time the shielded run's simulated time would have cost unshielded, and its
    # decisions at the first trip's rate per simulated second
    extra_s = run["wall_s"] - run["sim_s"] / max(unshielded, 1e-12)
    ep_sim_s = float(ep.record.ticks["time_s"][-1])
    total_decisions = decisions / max(ep_sim_s, 1e-12) * run["sim_s"]
    return {
        "spec": spec,
        "sim_seconds_per_wall_second": shielded,
        "vs_autopilot": shielded / max(unshielded, 1e-12),
        "target_vs_autopilot": 0.5,
        "decisions_first_trip": decisions,
        "interventions_first_trip": int(sections["shield_interventions"].sum()),
        "in_loop_ms_per_decision": 1e3 * max(extra_s, 0.0) / max(total_decisions, 1),
        "decision_ms": {"median": float(np.median(per) * 1e3),
                        "p95": float(np.percentile(per, 95) * 1e3),
                        "max": float(per.max() * 1e3)},
        "states_timed": int(per.size),
    }
