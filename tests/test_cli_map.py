"""One map for every command: ``--map`` (toolkit.cli.options), its default (the reproduction's
map, CARLA Town07) on every command that drives trips, its precedence over a file's map; a
route file planned on another map refused; ``train --objective / --wake-penalty``."""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.main import get_command
from typer.testing import CliRunner

import toolkit.cli as cli
from envs.config import ConfigError, make_env_config
from toolkit.cli.options import BUILT_IN_MAPS, DEFAULT_MAP
from toolkit.repro.options import REPRO_MAP

#: Commands that drive no trip (they read results, print definitions, convert files or time
#: networks alone). A new command must either take --map or be listed here.
DRIVES_NO_TRIPS = {"compare", "figures", "show", "controllers", "splits", "maps import",
                   "bench stacking", "report"}


def _engines_without_a_map() -> dict[str, Any]:
    """Commands that drive trips through an engine (outside toolkit/cli) that takes no map
    or env config yet, so they cannot offer --map: each engine is checked below, so that the
    command must gain the flag once its engine gains the parameter."""
    from toolkit.bench.oracle import bench_oracle

    return {"bench oracle": bench_oracle}


def _commands(cmd: Any = None, path: tuple[str, ...] = ()) -> dict[str, Any]:
    """Every leaf command of the app, by its path (``bench sim``)."""
    cmd = get_command(cli.app) if cmd is None else cmd
    subs = getattr(cmd, "commands", None)
    if subs is None:
        return {" ".join(path): cmd}
    out: dict[str, Any] = {}
    for name, sub in subs.items():
        out.update(_commands(sub, (*path, name)))
    return out


def _map_param(cmd: Any) -> Any:
    return next((p for p in cmd.params if "--map" in getattr(p, "opts", ())), None)


def invoke(*args: Any):
    return CliRunner().invoke(cli.app, [str(a) for a in args], prog_name="sleepcruise")


def one_line_error(result: Any, *needles: str) -> str:
    assert result.exit_code == 2, result.output
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in err, err
    return err


def test_every_trip_driving_command_takes_map_with_one_default() -> None:
    commands = _commands()
    engines = _engines_without_a_map()
    for name, engine in engines.items():
        params = set(inspect.signature(engine).parameters)
        assert not params & {"env_config", "map_kind", "map", "config"}, (
            f"{name}'s engine now takes {params & {'env_config', 'map_kind', 'map'}}: give "
            f"`sleepcruise {name}` the --map of toolkit.cli.options")
    driving = {n: c for n, c in commands.items() if n not in DRIVES_NO_TRIPS | set(engines)}
    assert {"drive", "evaluate", "train", "repro", "sensitivity", "diagnose", "shield",
            "bench train", "bench sim", "bench mpc", "soak"} <= set(driving)
    defaults = {}
    for name, cmd in driving.items():
        param = _map_param(cmd)
        assert param is not None, (
            f"`sleepcruise {name}` drives trips but has no --map: add toolkit.cli.options."
            "MapOpt (or list it in DRIVES_NO_TRIPS if it drives none)")
        defaults[name] = param.default
        assert "carla-town07" in (param.help or "") and "town07" in (param.help or "")
    assert set(defaults.values()) == {DEFAULT_MAP} == {REPRO_MAP}, defaults
    for name in DRIVES_NO_TRIPS & set(commands):
        assert _map_param(commands[name]) is None, f"{name} has --map: it drives trips"


# ------------------------------------------------------------------------- precedence
class _Stop(Exception):
    """Raised by a stand-in once it has seen the env config (no trip is driven)."""


@pytest.fixture
def seen(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The env configs that `drive` and `evaluate` would drive (stand-ins record them)."""
    import envs.gym.env
    import toolkit.runner

    got: list[Any] = []

    def fake_env(cfg: Any, *a: Any, **k: Any) -> Any:
        got.append(cfg)
        raise _Stop

    def fake_run(*a: Any, env_config: Any = None, **k: Any) -> Any:
        got.append(env_config)
        raise _Stop

    monkeypatch.setattr(envs.gym.env, "SleepCruiseEnv", fake_env)
    monkeypatch.setattr(toolkit.runner, "run_comparison", fake_run)
    return got


def _write(path: Path, data: dict[str, Any]) -> Path:
    path.write_text(json.dumps(data))
    return path


def _map_file(tmp_path: Path) -> Path:
    from envs.maps.mapfile import save_map
    from envs.maps.town07 import generate_town07_map

    path = tmp_path / "my_map.json"
    save_map(generate_town07_map(3), path)
    return path


CASES = [  # (config file's env data or None, --map or None, expected map.kind)
    (None, None, "carla-town07"),
    ({"route": {"length_m": 1000.0}}, None, "carla-town07"),
    ({"map": {"kind": "town07", "map_seed": 4}}, None, "town07"),
    ({"map": {"kind": "town07", "map_seed": 4}}, "carla-town07", "carla-town07"),
    ({"map": {"kind": "carla-town07"}}, "town07", "town07"),
    (None, "town07", "town07"),
]


@pytest.mark.parametrize("command", ["drive", "evaluate"])
@pytest.mark.parametrize(("data", "flag", "kind"), CASES)
def test_map_flag_overrides_or_keeps_a_config_files_map(
        command: str, data: Any, flag: str | None, kind: str, seen: list[Any],
        tmp_path: Path) -> None:
    args: list[Any] = [command]
    if command == "evaluate":
        args += ["--controllers", "actn:2", "--settings", "0", "--seeds", "0",
                 "--out", tmp_path / "o"]
    if data is not None:
        args += ["--config", _write(tmp_path / "c.json", data)]
    if flag is not None:
        args += ["--map", flag]
    invoke(*args)
    assert len(seen) == 1, "the command did not reach its trips"
    assert seen[0].map.kind == kind
    if data and "map_seed" in data.get("map", {}) and kind == "town07":
        assert seen[0].map.map_seed == 4  # the file's seed stays with its map


def test_map_flag_takes_a_map_file(seen: list[Any], tmp_path: Path) -> None:
    path = _map_file(tmp_path)
    invoke("drive", "--map", path, "--config",
           _write(tmp_path / "c.json", {"map": {"kind": "town07"}}))
    assert (seen[0].map.kind, seen[0].map.path) == ("file", str(path))


def test_experiment_file_keeps_its_map_unless_the_flag_is_given(
        seen: list[Any], tmp_path: Path) -> None:
    base = {"controllers": ["actn:2"], "settings": [0], "seeds": [0],
            "runner": {"out": str(tmp_path / "o")}}
    with_map = _write(tmp_path / "e1.json", {**base, "env_config": {"map": {"kind": "town07"}}})
    without = _write(tmp_path / "e2.json", base)
    invoke("evaluate", "--experiment", with_map)
    invoke("evaluate", "--experiment", with_map, "--map", "carla-town07")
    invoke("evaluate", "--experiment", without)
    assert [c.map.kind for c in seen] == ["town07", "carla-town07", "carla-town07"]


@pytest.mark.parametrize("command", ["drive", "evaluate", "train", "repro", "bench train",
                                     "bench sim", "bench mpc", "soak"])
def test_bad_map_is_one_line_naming_the_allowed_maps(command: str) -> None:
    extra = ["--out", "x"] if command in ("train", "repro") else []
    err = one_line_error(invoke(*command.split(), "--map", "town7", *extra),
                         "--map = 'town7'", "carla-town07", "town07")
    assert "file" in err or command == "repro"


def test_map_file_given_as_kind_file_is_refused() -> None:
    one_line_error(invoke("drive", "--map", "file"), "--map = 'file'", "path")


def test_repro_refuses_a_map_file(tmp_path: Path) -> None:
    path = _map_file(tmp_path)
    one_line_error(invoke("repro", "--map", path), "--map", "carla-town07, town07")


def test_drive_prints_and_records_the_map(tmp_path: Path) -> None:
    cfg = _write(tmp_path / "c.json", {"route": {"length_m": 300.0,
                                                 "checkpoint_spacing_m": 300.0}})
    r = invoke("drive", "--config", cfg)
    assert r.exit_code == 0, r.output
    assert "map: CARLA Town07 (map.kind = 'carla-town07')" in r.stdout
    r = invoke("drive", "--config", cfg, "--map", "town07", "--json")
    assert json.loads(r.stdout)["map"]["kind"] == "town07"


# ------------------------------------------------------------------------- route files
def _saved_route(tmp_path: Path, kind: str, seed: int = 7) -> Path:
    from envs.maps.mapfile import save_route
    from envs.maps.planner import build_route

    _, route = build_route(make_env_config(map__kind=kind, map__map_seed=seed,
                                           route__length_m=600.0), 0)
    path = tmp_path / f"route-{kind}-{seed}.json"
    save_route(route, path)
    return path


def test_route_file_records_its_map_and_is_refused_on_another(tmp_path: Path) -> None:
    from envs.maps.mapfile import load_route
    from envs.maps.planner import build_route

    path = _saved_route(tmp_path, "town07", 7)
    assert load_route(path).map_name == "town07-seed7"
    _, same = build_route(make_env_config(map__kind="town07", route__path=str(path)), 0)
    assert same.map_name == "town07-seed7"
    for other in ({"map__kind": "carla-town07"}, {"map__kind": "town07", "map__map_seed": 8}):
        with pytest.raises(ConfigError) as err:
            build_route(make_env_config(route__path=str(path), **other), 0)
        text = str(err.value)
        assert "'town07-seed7'" in text and ("'carla-town07'" in text or "'town07-seed8'" in text)
        assert str(path) in text


def test_route_file_of_another_map_is_one_line_in_the_cli(tmp_path: Path) -> None:
    path = _saved_route(tmp_path, "town07", 7)
    cfg = _write(tmp_path / "c.json", {"route": {"path": str(path)}})
    one_line_error(invoke("drive", "--config", cfg), "town07-seed7", "carla-town07")


def test_route_file_without_a_map_name_is_taken(tmp_path: Path) -> None:
    from envs.maps.planner import build_route

    path = _saved_route(tmp_path, "town07", 7)
    data = json.loads(path.read_text())
    data["map_name"] = ""
    path.write_text(json.dumps(data))
    _, route = build_route(make_env_config(map__kind="carla-town07", route__path=str(path)), 0)
    assert np.isclose(route.length_m, json.loads(path.read_text())["length_m"])


# ------------------------------------------------------------------------- train
@pytest.fixture
def trained(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The TrainConfigs `train` would train (a stand-in records them)."""
    import importlib

    # the module itself: `controllers.ppo.train` as an attribute can be the package's lazily
    # exported function of that name once another test has asked the package for it
    train_module = importlib.import_module("controllers.ppo.train")

    got: list[Any] = []

    def fake_train(cfg: Any, out: Path, **k: Any) -> Path:
        got.append(cfg)
        return Path(out) / "model"

    monkeypatch.setattr(train_module, "train", fake_train)
    return got


def test_train_objective_and_wake_penalty_reach_the_train_config(
        trained: list[Any], tmp_path: Path) -> None:
    r = invoke("train", "--out", tmp_path / "a", "--policy", "mlp")
    assert r.exit_code == 0, r.output
    r = invoke("train", "--out", tmp_path / "b", "--policy", "mlp", "--objective", "whole_route",
               "--wake-penalty", "2.5")
    assert r.exit_code == 0, r.output
    r = invoke("train", "--out", tmp_path / "c", "--policy", "mlp", "--objective", "paper")
    assert r.exit_code == 0, r.output
    default, whole, paper = (c.env_config for c in trained)
    assert (default.reward.objective, default.sleep.on_wake) == ("paper", "terminate")
    assert default.map.kind == DEFAULT_MAP
    assert (whole.reward.objective, whole.sleep.on_wake, whole.reward.wake_penalty) == (
        "whole_route", "continue", 2.5)
    assert (paper.reward.objective, paper.sleep.on_wake) == ("paper", "terminate")
    assert "map: CARLA Town07 (map.kind = 'carla-town07')" in r.stdout


def test_train_objective_bad_values_are_one_line(tmp_path: Path) -> None:
    one_line_error(invoke("train", "--out", tmp_path, "--policy", "mlp", "--objective", "x"),
                   "--objective = 'x'", "paper", "whole_route")
    one_line_error(invoke("train", "--out", tmp_path, "--policy", "mlp", "--wake-penalty", "2"),
                   "--wake-penalty", "whole_route")
    one_line_error(invoke("train", "--out", tmp_path, "--policy", "mlp", "--objective",
                          "whole_route", "--wake-penalty", "500"), "--wake-penalty = 500")


def test_train_keeps_a_files_map_unless_the_flag_is_given(
        trained: list[Any], tmp_path: Path) -> None:
    env = _write(tmp_path / "env.json", {"map": {"kind": "town07"},
                                         "reward": {"objective": "whole_route"}})
    tc = _write(tmp_path / "tc.json", {"policy": "mlp", "env_config": {"map": {"kind": "town07"}}})
    for i, args in enumerate((["--config", env], ["--config", env, "--map", "carla-town07"],
                              ["--train-config", tc], ["--train-config", tc, "--map",
                                                       "carla-town07"],
                              ["--config", env, "--wake-penalty", "3"])):
        r = invoke("train", "--out", tmp_path / f"run{i}", "--policy", "mlp", *args)
        assert r.exit_code == 0, r.output
    assert [c.env_config.map.kind for c in trained] == [
        "town07", "carla-town07", "town07", "carla-town07", "town07"]
    assert trained[-1].env_config.reward.wake_penalty == 3.0  # the file's objective prices it


def test_built_in_maps_are_the_tables() -> None:
    from envs.map_kinds import MAP_KIND_NAMES

    assert set(BUILT_IN_MAPS) == set(MAP_KIND_NAMES) - {"file"}
