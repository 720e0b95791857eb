"""A trip's road profile is cached per trip (envs.sim.scenario): the cache gives back exactly
the draw it replaces, a caller cannot change it, and a trip reset again is the same trip."""

from __future__ import annotations

import numpy as np

from envs.config import make_env_config
from envs.settings import apply_setting
from envs.sim.scenario import ROAD_DX_M, _road_cached, build_scenario, trip_road_profile
from envs.vehicle.roughness import road_profile


def test_cached_road_is_the_uncached_draw_bit_for_bit() -> None:
    for trip_seed, setting in ((7, 0), (1003, 170), (5, -1)):
        stream = np.random.SeedSequence([trip_seed, setting + 1, 0x51EE9]).spawn(8)[4]
        fresh = road_profile("C", 812.5, ROAD_DX_M, np.random.default_rng(stream))
        cached = trip_road_profile("C", 812.5, trip_seed, setting)
        np.testing.assert_array_equal(cached, fresh)
        cached[:] = 0.0  # the caller's copy: the cache is untouched
        np.testing.assert_array_equal(trip_road_profile("C", 812.5, trip_seed, setting),
                                      fresh)


def test_a_trip_reset_again_is_the_same_scenario() -> None:
    cfg = apply_setting(make_env_config({"route": {"length_m": 1200.0},
                                         "vehicle": {"roughness": "D"}}))
    _road_cached.cache_clear()
    first = build_scenario(cfg, 11)
    assert _road_cached.cache_info().misses == 1
    again = build_scenario(cfg, 11)
    assert _road_cached.cache_info().hits >= 1
    np.testing.assert_array_equal(first.road_z_m, again.road_z_m)
    other = build_scenario(cfg, 12)
    assert not np.array_equal(first.road_z_m[:100], other.road_z_m[:100])
