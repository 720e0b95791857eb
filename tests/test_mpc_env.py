"""The MPCs in the real env: they drive whole trips in the autopilot's seat, safely, and the
level knob trades lateness against wrist motion on the same trips."""

import numpy as np
import pytest

from controllers.episode import run_episode
from controllers.registry import make
from envs.gym.env import SleepCruiseEnv
from toolkit import runner

SHORT = {"route": {"length_m": 900.0}, "traffic": {"setting_index": 1}}


def drive(spec: str, seed: int = 3):
    ctrl = make(spec)
    env = SleepCruiseEnv(SHORT, record_ticks=True, sleep={"threshold_mps2": 50.0})
    episode = run_episode(ctrl, env, seed=seed)
    return episode.record, ctrl.low_level()


@pytest.fixture(scope="module")
def osqp_trips():
    return {lvl: drive(f"mpc-osqp:level={lvl}") for lvl in (1, 9)}


def test_osqp_mpc_drives_whole_trip_safely(osqp_trips):
    rec, mpc = osqp_trips[1]
    sec, t = rec.sections, rec.ticks
    assert len(sec) == rec.meta["n_sections_route"]
    assert sec.collisions.sum() == 0
    assert np.all(t["speed_mps"] >= 0)
    assert len(mpc.solve_times_s) > 100
    gap = t["lead_gap_m"]
    assert np.nanmin(np.where(np.isfinite(gap), gap, np.nan)) > 0.0


def test_higher_level_arrives_earlier_and_moves_the_wrist_more(osqp_trips):
    (lo, _), (hi, _) = osqp_trips[1], osqp_trips[9]
    assert hi.final_ata_s < lo.final_ata_s
    rms = {k: np.sqrt(np.mean(r.ticks["wrist_true_mps2"] ** 2)) for k, (r, _) in
           osqp_trips.items()}
    assert rms[9] > rms[1]


def test_solver_statistics_reach_the_results_table(tmp_path):
    df = runner.run_comparison(["mpc-osqp:level=5"], [1], [3], tmp_path,
                               env_config={"route": {"length_m": 600.0}}, progress=False)
    row = df.iloc[0]
    for col in ("solve_ms_median", "solve_ms_p95", "solve_ms_max", "solves", "fallbacks"):
        assert col in df and np.isfinite(row[col])
    assert row.solves > 50


def test_bad_mpc_options_are_refused():
    with pytest.raises(ValueError, match="horizon"):
        make("mpc-osqp:horizon=0.33")
    with pytest.raises(ValueError, match=r"level = 'fast': allowed a number in \[0, 10\]"):
        make("mpc-casadi:level=fast")
    with pytest.raises(ValueError, match="unknown"):
        make("mpc-osqp:colour=3")


def test_replay_bench_on_recorded_trip_contexts():
    """toolkit.bench.mpc_replay: contexts recorded on a real trip replay through both MPCs,
    and the linear MPC's problems of that replay are solved by both (first moves compared)."""
    from controllers.mpc import CasadiMPC, OsqpMPC
    from toolkit.bench.mpc_replay import (
        first_move_differences,
        problems_of,
        record_contexts,
        replay,
    )

    contexts = record_contexts((3,), n_sections=1, env_config=SHORT)[:80]
    assert len(contexts) == 80
    res = replay(OsqpMPC(), contexts)
    assert res["n_contexts"] == 80 and res["n_solves"] > 40 and res["build_s"] > 0.0
    problems = problems_of(OsqpMPC(), contexts)[:20]
    diff = first_move_differences(problems, OsqpMPC(), CasadiMPC())
    assert len(problems) == 20 and np.isfinite(diff).sum() >= 15
