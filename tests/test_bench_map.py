"""``--map`` of ``bench sim``, ``bench mpc``, ``bench train --population`` and ``soak``: the map
reaches the env their engines drive (toolkit.bench.sim / mpc / mpc_replay / train,
toolkit.soak), is printed and named in their JSON (``map``), default CARLA Town07; the engines'
own default (``env_config=None``) stays EnvConfig's, the generated map."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

import toolkit.cli as cli
from toolkit.cli.options import map_record

TOWN07 = {"map": {"kind": "town07"}}


class _Stop(Exception):
    """Raised by a stand-in once it has seen the env config (no trip is driven)."""


def invoke(*args: Any):
    return CliRunner().invoke(cli.app, [str(a) for a in args], prog_name="sleepcruise")


def _map_file(tmp_path: Path) -> Path:
    from envs.maps.mapfile import save_map
    from envs.maps.town07 import generate_town07_map

    path = tmp_path / "my_map.json"
    save_map(generate_town07_map(3), path)
    return path


def _recording_env(monkeypatch: pytest.MonkeyPatch, module: Any, seen: list[Any],
                   stop: bool = True) -> None:
    """Replace ``module.SleepCruiseEnv`` by one that records each env's config (and raises
    :class:`_Stop` with ``stop``, else builds the real env)."""
    real = module.SleepCruiseEnv

    def env(*args: Any, **kwargs: Any) -> Any:
        built = real(*args, **kwargs)
        seen.append(built.config)
        if stop:
            raise _Stop
        return built

    monkeypatch.setattr(module, "SleepCruiseEnv", env)


def test_map_of_is_the_clis_map_record(tmp_path: Path) -> None:
    from envs.config import make_env_config
    from toolkit.bench.machine import map_of

    for cfg in (make_env_config(None), make_env_config(map__kind="carla-town07"),
                make_env_config(map__kind="town07", map__map_seed=4),
                make_env_config(map__kind="file", map__path=str(_map_file(tmp_path)))):
        assert map_of(cfg) == map_record(cfg)
    assert map_of(make_env_config(map__kind="town07", map__map_seed=4))["map_seed"] == 4


# ------------------------------------------------------------------------- bench sim
@pytest.mark.parametrize(("flag", "kind"), [(None, "carla-town07"), ("town07", "town07")])
def test_bench_sim_drives_prints_and_records_the_map(flag: str | None, kind: str) -> None:
    args = ["bench", "sim", "--trips", "1", "--json"] + (["--map", flag] if flag else [])
    r = invoke(*args)
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["map"]["kind"] == kind and res["env_steps"] > 0


def test_bench_sim_takes_a_map_file(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import envs.gym.env

    seen: list[Any] = []
    _recording_env(monkeypatch, envs.gym.env, seen)
    path = _map_file(tmp_path)
    r = invoke("bench", "sim", "--map", path, "--setting", "3")
    assert seen and "_Stop" in r.output, r.output  # stopped at the first env
    cfg = seen[0]
    assert (cfg.map.kind, cfg.map.path) == ("file", str(path))
    # the bench's own settings stay on top of the map
    assert cfg.traffic.setting_index == 3 and cfg.sleep.threshold_mps2 == 50.0


def test_bench_sim_text_names_the_map(monkeypatch: pytest.MonkeyPatch) -> None:
    import toolkit.bench.sim as sim

    def fake(**k: Any) -> dict[str, Any]:
        return {"sim_seconds_per_wall_second": 1.0, "backend": "numba", "vehicles_mean": 1.0,
                "env_step_ms_median": 1.0, "env_step_ms_p95": 1.0, "env_steps": 1,
                "map": map_record(k["env_config"])}

    monkeypatch.setattr(sim, "bench_sim", fake)
    r = invoke("bench", "sim", "--map", "town07")
    assert r.exit_code == 0, r.output
    first = r.stdout.splitlines()[0]
    assert first.startswith("map: ") and "map.kind = 'town07', map.map_seed = 7" in first


def test_bench_sim_engine_default_is_the_generated_map(monkeypatch: pytest.MonkeyPatch) -> None:
    import envs.gym.env
    from toolkit.bench.sim import bench_sim

    seen: list[Any] = []
    _recording_env(monkeypatch, envs.gym.env, seen)
    for env_config in (None, {"map": {"kind": "carla-town07"}}):
        with pytest.raises(_Stop):
            bench_sim(1, env_config=env_config)
    assert [c.map.kind for c in seen] == ["town07", "carla-town07"]


# ------------------------------------------------------------------------- bench mpc
def test_bench_mpc_drives_every_closed_loop_on_the_map(monkeypatch: pytest.MonkeyPatch) -> None:
    import toolkit.bench.mpc as mpc
    import toolkit.bench.shield as shield
    from toolkit.bench.mpc import bench_mpc_env

    seen: list[Any] = []

    def loop(factory: Any, seeds: Any, n: int, progress: bool, desc: str,
             env_config: Any = None) -> dict[str, Any]:
        seen.append((desc, env_config.map.kind))
        return {"sim_s": 1.0, "wall_s": 1.0, "decisions": [], "low_levels": []}

    def fake_shield(level: float, seeds: Any, n: int, autopilot: Any, closed_loop: Any,
                    progress: bool) -> dict[str, Any]:
        closed_loop(None, seeds, n, progress, "shield")
        return {}

    monkeypatch.setattr(mpc, "_closed_loop", loop)
    monkeypatch.setattr(shield, "bench_shield", fake_shield)
    out = bench_mpc_env(solvers=(), env_config=TOWN07)
    assert (out["map"]["kind"], out["map"]["map_seed"]) == ("town07", 7)
    assert seen == [("warm-up", "town07"), ("autopilot", "town07"), ("shield", "town07")]
    seen.clear()
    assert bench_mpc_env(solvers=())["map"]["kind"] == "town07"  # the engine's default


@pytest.mark.parametrize(("flag", "kind"), [(None, "carla-town07"), ("town07", "town07")])
def test_bench_mpc_cli_threads_the_map(monkeypatch: pytest.MonkeyPatch, flag: str | None,
                                       kind: str) -> None:
    import envs.gym.env

    seen: list[Any] = []
    _recording_env(monkeypatch, envs.gym.env, seen)
    r = invoke("bench", "mpc", "--no-replay", *(["--map", flag] if flag else []))
    assert seen and "_Stop" in r.output, r.output  # stopped at the first env
    assert seen[0].map.kind == kind


def test_bench_mpc_replay_records_on_the_map(monkeypatch: pytest.MonkeyPatch) -> None:
    import toolkit.bench.mpc as mpc
    import toolkit.bench.mpc_replay as mpc_replay

    seen: list[Any] = []
    _recording_env(monkeypatch, mpc_replay, seen)
    monkeypatch.setattr(mpc, "bench_mpc_env", lambda **k: {"map": map_record(k["env_config"])})
    r = invoke("bench", "mpc", "--replay", "--json")
    assert seen and "_Stop" in r.output, r.output  # stopped at the first env
    assert seen[0].map.kind == "carla-town07" and seen[0].sleep.threshold_mps2 == 50.0
    with pytest.raises(_Stop):
        mpc_replay.bench_mpc_replay(env_config=TOWN07)
    assert seen[1].map.kind == "town07"


def test_bench_mpc_text_names_the_map(monkeypatch: pytest.MonkeyPatch) -> None:
    import toolkit.bench.mpc as mpc

    def fake(**k: Any) -> dict[str, Any]:
        return {"map": map_record(k["env_config"]),
                "autopilot": {"sim_seconds_per_wall_second": 1.0},
                "mpc-osqp": {"error": "stand-in"}}

    monkeypatch.setattr(mpc, "bench_mpc_env", fake)
    r = invoke("bench", "mpc", "--no-replay", "--solvers", "mpc-osqp", "--map", "town07")
    assert r.exit_code == 0, r.output
    first = r.stdout.splitlines()[0]
    assert first.startswith("map: ") and "map.kind = 'town07', map.map_seed = 7" in first
    assert "mpc-osqp" in r.stdout and "failed: stand-in" in r.stdout


# ------------------------------------------------------------------------- bench train --population
def test_population_members_train_on_the_map(monkeypatch: pytest.MonkeyPatch) -> None:
    import toolkit.bench.train as train

    seen: list[str] = []

    def warm(configs: Any) -> int:
        seen.extend(c.env_config.map.kind for c in configs)
        raise _Stop

    monkeypatch.setattr(train, "_warm_route_cache", warm)
    for env_config in (TOWN07, {"map": {"kind": "carla-town07"}}, None):
        with pytest.raises(_Stop):
            train.bench_population(("mlp",), (2,), iterations=2, warmup=1,
                                   env_config=env_config)
    assert seen == ["town07", "town07", "carla-town07", "carla-town07", "town07", "town07"]


@pytest.mark.parametrize(("flag", "kind"), [(None, "carla-town07"), ("town07", "town07")])
def test_population_cli_takes_prints_and_records_the_map(
        monkeypatch: pytest.MonkeyPatch, flag: str | None, kind: str) -> None:
    import toolkit.bench.train as train

    seen: list[str] = []

    def run(policy: str, k: int, *args: Any) -> dict[str, Any]:
        seen.append(args[-1].map.kind)  # the env config, last
        return {"members": k, "seconds_per_member_for_paper_schedule": 1.0,
                "env_floor_s_for_paper_schedule": 1.0, "ratio_to_env_floor": 1.0,
                "target_ratio": 1.5, "meets_target": True, "ratio_to_env_floor_cpu": 1.0,
                "rollout_s_per_iteration": 0.1, "update_s_per_iteration": 0.1,
                "env_s_per_iteration": 0.1}

    monkeypatch.setattr(train, "_population_run", run)
    extra = ["--map", flag] if flag else []
    r = invoke("bench", "train", "--population", "1", "--policies", "mlp", "--json", *extra)
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["map"]["kind"] == kind
    r = invoke("bench", "train", "--population", "1", "--policies", "mlp", *extra)
    assert r.exit_code == 0, r.output
    assert "paper schedule" in r.stdout.splitlines()[-1]  # the table ends with it
    assert f"map.kind = {kind!r}" in r.stderr and r.stdout.split()[0] == "policy"
    assert seen == [kind, kind]


def test_population_refuses_a_bad_map() -> None:
    r = invoke("bench", "train", "--population", "1", "--map", "town7")
    assert r.exit_code == 2, r.output
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and "--map = 'town7'" in err and "carla-town07" in err


# ------------------------------------------------------------------------- soak
def test_soak_drives_the_map_and_records_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import toolkit.soak as soak_module
    from toolkit.soak import soak

    seen: list[Any] = []
    _recording_env(monkeypatch, soak_module, seen, stop=False)
    counts = soak(2, seed=5, env_config={"map": {"kind": "carla-town07"}})
    assert counts.map["kind"] == "carla-town07" and counts.crashes == 0
    driven = counts.trips - counts.refused
    assert driven >= 1 and [c.map.kind for c in seen] == ["carla-town07"] * driven
    assert soak(0, seed=5).map["kind"] == "town07"  # the library call's default


def test_soak_keeps_the_drawn_fields_over_the_config() -> None:
    import numpy as np

    from envs.config import EnvConfig, make_env_config
    from toolkit.soak import draw_overrides, trip_overrides

    drawn = draw_overrides(np.random.default_rng([1, 2]))
    base = make_env_config(map__kind="carla-town07", sim__dt_s=0.04)
    merged = make_env_config(trip_overrides(drawn, base))
    assert merged.map.kind == "carla-town07"
    assert merged.sim.dt_s == drawn["sim"]["dt_s"]
    assert merged.route.length_m == drawn["route"]["length_m"]
    assert trip_overrides(drawn, None) is drawn
    assert make_env_config(trip_overrides(drawn, EnvConfig())) == make_env_config(drawn)


@pytest.mark.parametrize(("flag", "kind"), [(None, "carla-town07"), ("town07", "town07")])
def test_soak_cli_prints_and_records_the_map(flag: str | None, kind: str) -> None:
    extra = ["--map", flag] if flag else []
    r = invoke("soak", "--trips", "1", "--seed", "3", "--json", *extra)
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["map"]["kind"] == kind
    r = invoke("soak", "--trips", "1", "--seed", "3", *extra)
    assert r.exit_code == 0, r.output
    assert r.stdout.splitlines()[0].startswith("map: ") and f"map.kind = {kind!r}" in r.stdout


def test_bench_sim_bad_backend_is_one_line() -> None:
    r = invoke("bench", "sim", "--backend", "carla")
    assert r.exit_code == 2, r.output
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ")
    assert "--backend = 'carla'" in err and "numba, sumo" in err
