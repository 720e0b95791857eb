"""The world on random valid configurations: no collision, no deadlock, no silent cut-off, no
reversal, no NaN.

A small seeded soak (toolkit.soak, ``sleepcruise soak``) must count zeros; the fixes it
guards are tested one by one below (docs/robustness.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from envs import kernel as K
from envs.config import ConfigError, make_env_config
from envs.gym.env import SleepCruiseEnv
from toolkit.soak import draw_overrides, reproduce, soak


def test_small_soak_counts_zeros():
    counts = soak(150, seed=2024)
    assert counts.trips == 150
    assert counts.trips - counts.refused >= 120  # most draws are valid and driven
    assert counts.sections > 300
    assert counts.ok(), counts.failures
    assert counts.max_reversal_m == 0.0
    # long routes and sections of several km are drawn and driven to their checkpoints
    assert counts.long_trips >= 5 and counts.max_section_m > 5000.0
    assert counts.section_timeouts == counts.deadlocks + counts.time_walls == 0
    assert counts.silent_cutoffs == 0


def test_long_draws_change_no_other_trip():
    """The long-route draw has its own stream: the other trips draw what they drew before."""
    n_long = 0
    for i in range(400):
        overrides, _ = reproduce(5, i)
        plain = draw_overrides(np.random.default_rng([5, i]))
        if overrides["route"] != plain["route"]:
            n_long += 1
            route = overrides["route"]
            assert 1200.0 <= route["length_m"] <= 10_000.0
            assert 400.0 <= route["checkpoint_spacing_m"] <= route["length_m"]
            plain["route"] = route
        assert overrides == plain
    assert 5 <= n_long <= 40  # one trip in twenty


def test_draws_are_seeded_and_valid_or_refused():
    a, b = reproduce(7, 3), reproduce(7, 3)
    assert a == b
    assert reproduce(7, 4) != a
    driven = 0
    for i in range(200):
        o = draw_overrides(np.random.default_rng([11, i]))
        try:
            make_env_config(o)
            driven += 1
        except ConfigError as err:
            assert "vehicle.max_brake_mps2" in str(err) or "density_veh_per_km" in str(err)
    assert driven >= 170


def test_weak_brakes_are_refused_with_reason():
    with pytest.raises(ConfigError, match=r"max_brake_mps2 = 3.0: below 5 m/s²"):
        make_env_config(vehicle__max_brake_mps2=3.0)
    make_env_config(vehicle__max_brake_mps2=5.0)  # 2 × the default traffic's 2.5 m/s²


def test_jammed_density_is_refused():
    with pytest.raises(ConfigError, match=r"density_veh_per_km = 60.0.*fill 75%"):
        make_env_config(traffic__density_veh_per_km=60.0, vehicle__length_m=9.5)
    make_env_config(traffic__density_veh_per_km=60.0)  # 60 × 7.5 m = 45 %


def test_traffic_collisions_are_reported_per_section():
    env = SleepCruiseEnv(traffic__density_veh_per_km=20.0)
    env.reset(options={"trip_seed": 3})
    _, _, _, _, _ = env.step(np.array([5.0]))
    res = env.backend.last_result
    assert res.traffic_collisions == 0
    assert res.traffic_collisions == int(env.backend.state.ego[K.E_TR_COLL])


def test_ego_never_moves_backwards_at_coarse_ticks():
    """dt = 0.1 s with a slow actuator: the lagged brake releasing at standstill used to move
    the car back by up to 0.1 mm in a tick."""
    for seed in range(4):
        env = SleepCruiseEnv(
            sim__dt_s=0.1, vehicle__actuator_lag_s=1.5, route__length_m=600.0,
            traffic__density_veh_per_km=30.0, sleep__on_wake="continue",
        )
        env.reset(options={"trip_seed": seed})
        last = 0.0
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(np.array([8.0]))
            done = term or trunc
            pos = env.backend.last_result.ticks["position_m"]
            assert np.all(np.diff(np.concatenate([[last], pos])) >= 0.0)
            last = float(pos[-1]) if len(pos) else last


def test_first_vehicles_are_placed_where_they_can_stop():
    """Trip start: each vehicle can stop at its comfortable deceleration behind its lead and
    before the next junction's line, and none sits in a left lane about to end."""
    from envs.sim.scenario import build_scenario

    cfg = make_env_config(
        traffic__density_veh_per_km=17.0, vehicle__length_m=19.0, route__length_m=2000.0
    )
    checked = 0
    for seed in range(30):
        scenario = build_scenario(cfg, seed)
        veh, a = scenario.initial_vehicles, scenario.arrays
        rows = sorted((k for k in range(1, len(veh)) if veh[k, K.V_ACTIVE] > 0.5),
                      key=lambda k: veh[k, K.V_S])
        for q, k in enumerate(rows):
            v, b, s = veh[k, K.V_V], veh[k, K.V_B], veh[k, K.V_S]
            j = np.searchsorted(a.jct_s_m, s)
            if j < len(a.jct_s_m):
                assert v**2 <= 2 * b * max(a.jct_s_m[j] - s - K.STOP_ZONE_M, 0.0) + 1e-9
            ahead = [m for m in rows[q + 1:] if veh[m, K.V_LANE] == veh[k, K.V_LANE]]
            if ahead:
                m = ahead[0]
                gap = veh[m, K.V_S] - s - 19.0 - veh[k, K.V_S0]
                assert v**2 <= veh[m, K.V_V] ** 2 + 2 * b * max(gap, 0.0) + 1e-9
            if veh[k, K.V_LANE] > 0.5:
                seg = np.searchsorted(a.seg_end_m, s, side="right")
                later = np.nonzero(a.seg_lanes[seg:] < 2)[0]
                if len(later):
                    assert a.seg_start_m[seg + later[0]] - s >= K.LANE_END_PERCEPTION_M
            checked += 1
    assert checked > 100
