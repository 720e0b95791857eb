"""Independent randomness: routes from (setting, seed), random controllers from
(setting, seed, spec); the same three give the same route and the same draws."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from controllers.base import Controller
from controllers.baselines import RandomLevel
from controllers.episode import run_episode
from envs.config import make_env_config
from envs.gym.env import SleepCruiseEnv
from envs.maps.mapfile import routes_equal
from envs.maps.planner import ROUTE_STREAM_KEY, build_route, plan_route
from envs.maps.town07 import generate_town07_map
from envs.seeding import controller_seed, setting_word, stable_hash
from envs.sim.scenario import build_scenario
from toolkit import runner

ROUTE = {"length_m": 1500.0, "checkpoint_spacing_m": 300.0}
ENV = {"route": {"length_m": 900.0, "checkpoint_spacing_m": 300.0}}


def _draws(seed: int, n: int = 30) -> list[float]:
    c = RandomLevel()
    c.reset(seed=seed)
    return [c.act(None, {}) for _ in range(n)]


def test_stable_hash_is_stable_across_processes() -> None:
    code = "from envs.seeding import stable_hash; print(stable_hash('rand'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert int(out.stdout) == stable_hash("rand")
    assert stable_hash("rand") != stable_hash("rand:discrete=false")
    assert setting_word(None) == 0 and setting_word(0) == 1 and setting_word(9) == 10


def test_rand_sequences_differ_across_settings_seeds_and_specs() -> None:
    seqs = {
        (s, seed, spec): tuple(_draws(controller_seed(s, seed, spec)))
        for s in (None, 0, 1, 2)
        for seed in (0, 1)
        for spec in ("rand", "rand:discrete=false")
    }
    assert len(set(seqs.values())) == len(seqs), "every (setting, seed, spec) has its own stream"
    # same three → same sequence
    assert tuple(_draws(controller_seed(1, 0, "rand"))) == seqs[(1, 0, "rand")]


def test_run_trip_seeds_rand_per_setting() -> None:
    cfg_json = runner.make_env_config(ENV).model_dump_json()
    rows = {s: runner.run_trip(runner.TripKey("rand", s, 0), cfg_json) for s in (0, 1)}
    again = runner.run_trip(runner.TripKey("rand", 0, 0), cfg_json)
    assert again["mean_level"] == rows[0]["mean_level"]
    assert rows[0]["mean_level"] != rows[1]["mean_level"]


class _SeedSpy(Controller):
    def __init__(self) -> None:
        self.seeds: list[int | None] = []

    def reset(self, seed: int | None = None) -> None:
        self.seeds.append(seed)

    def act(self, observation, info) -> float:
        return 3.0


def test_run_episode_passes_controller_seed() -> None:
    env = SleepCruiseEnv(ENV)
    spy = _SeedSpy()
    run_episode(spy, env, seed=4, max_sections=1)
    run_episode(spy, env, seed=4, max_sections=1, controller_seed=123)
    assert spy.seeds == [4, 123]


def test_routes_differ_across_settings_and_repeat_for_the_same_key() -> None:
    cfgs = {s: make_env_config(route=ROUTE, traffic__setting_index=s) for s in (0, 1, 2)}
    routes = {s: build_route(c, 5)[1] for s, c in cfgs.items()}
    assert not routes_equal(routes[0], routes[1])
    assert not routes_equal(routes[1], routes[2])
    assert routes_equal(routes[1], build_route(cfgs[1], 5)[1])
    # the scenario's route cache keys on the setting too
    sc0, sc1 = build_scenario(cfgs[0], 5), build_scenario(cfgs[1], 5)
    assert routes_equal(sc0.route, routes[0]) and routes_equal(sc1.route, routes[1])
    assert routes_equal(build_scenario(cfgs[1], 5).route, routes[1])


def test_route_without_setting_keeps_its_old_stream_and_fixed_routes_stay_fixed() -> None:
    cfg = make_env_config(route=ROUTE)
    old = plan_route(
        generate_town07_map(7),
        np.random.default_rng([5, ROUTE_STREAM_KEY]),
        ROUTE["length_m"],
        ROUTE["checkpoint_spacing_m"],
    )
    assert routes_equal(build_route(cfg, 5)[1], old)
    fixed = {
        s: make_env_config(route={**ROUTE, "route_seed": 11}, traffic__setting_index=s)
        for s in (0, 3)
    }
    assert routes_equal(build_route(fixed[0], 1)[1], build_route(fixed[3], 2)[1])
