"""Experiments as files: the example validates, bad files are refused in one line naming the
file, key, value and what is allowed, and a run's manifest.json reruns it exactly."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from envs.config import EnvConfig
from toolkit import cli
from toolkit.cli.options import DEFAULT_MAP, with_map
from toolkit.experiment import (
    MAX_LIST_ENTRIES,
    ExperimentError,
    load_experiment,
    make_experiment,
    parse_int_list,
)
from toolkit.runner import config_id

ROOT = Path(__file__).resolve().parents[1]
#: Columns that depend on the machine (timings), not on the trip.
TIMING_COLUMNS = ("wall_s", "act_time_ms_mean")


def test_example_validates() -> None:
    exp = load_experiment(ROOT / "experiments" / "example.toml")
    assert exp.controllers == ("actn:2", "actn:8", "rand")
    assert exp.settings == (0, 1) and exp.seeds == (0, 1, 2)
    assert exp.env_config.route.length_m == 1500.0 and exp.runner.workers == 2
    assert exp.runner.out == Path("results/example")


def test_parse_int_list() -> None:
    assert parse_int_list("0-2,5,7-8", "x") == [0, 1, 2, 5, 7, 8]
    for text, needle in (("5-2", "descending"), ("1,1", "repeated"), ("", "empty"),
                         ("1,,2", "empty entry"), ("x", "not an integer"),
                         (f"0-{MAX_LIST_ENTRIES}", f"at most {MAX_LIST_ENTRIES}")):
        with pytest.raises(ExperimentError, match=needle):
            parse_int_list(text, "--seeds")


@pytest.mark.parametrize(("text", "needles"), [
    ("controllers = ['actn:2']\nseedz = [1]\n", ("seedz", "unknown key", "allowed keys:")),
    ("controllers = ['actn:2']\n[runner]\nworkers = 0\n", ("runner.workers = 0", "1")),
    ("controllers = ['actn:2']\n[runner]\nwrkers = 2\n", ("runner.wrkers", "allowed keys: out")),
    ("controllers = ['actn:2']\n[env_config.route]\nlength_m = 10\n",
     ("env_config.route.length_m = 10", "200")),
    ("controllers = ['actn:2']\nseeds = '4-1'\n", ("seeds = '4-1'", "descending")),
    ("controllers = ['actn:2']\nseeds = [1, 1]\n", ("seeds = [1, 1]", "repeated")),
    ("controllers = ['actn:2']\nsettings = [20000]\n", ("settings", "20000", "0..9999")),
    ("controllers = ['actn:12']\n", ("controllers = 'actn:12'", "[0.0, 10.0]")),
    ("controllers = ['nope']\n", ("controllers = 'nope'", "unknown", "available:")),
    ("controllers = []\n", ("controllers",)),
    ("seeds = [1]\n", ("controllers", "required")),
    ("controllers = [\n", ("not valid TOML",)),
])
def test_bad_experiment_files(text: str, needles: tuple[str, ...], tmp_path: Path) -> None:
    path = tmp_path / "exp.toml"
    path.write_text(text)
    with pytest.raises(ExperimentError) as info:
        load_experiment(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path) in msg
    for needle in needles:
        assert needle in msg, msg
    r = CliRunner().invoke(cli.app, ["evaluate", "--experiment", str(path)])
    assert r.exit_code == 2 and r.stderr.strip() == f"error: {msg}"


def test_experiment_excludes_trip_flags(tmp_path: Path) -> None:
    r = CliRunner().invoke(cli.app, ["evaluate", "--experiment",
                                     str(ROOT / "experiments" / "example.toml"), "--seeds", "1"])
    assert r.exit_code == 2 and "leave out --seeds" in r.stderr


def test_round_trip_through_the_manifest(tmp_path: Path) -> None:
    """A tiny evaluation from a file, then rerun from the manifest it wrote into a fresh
    folder: same experiment, same config id, equal results."""
    exp_file = tmp_path / "tiny.toml"
    exp_file.write_text(
        "controllers = ['actn:2', 'actn:8']\nsettings = [3]\nseeds = [11]\n"
        f"[runner]\nout = '{tmp_path / 'first'}'\nworkers = 1\nkeep_records = 0\n"
        "[env_config.route]\nlength_m = 600.0\n")
    runner = CliRunner()
    r1 = runner.invoke(cli.app, ["evaluate", "--experiment", str(exp_file)])
    assert r1.exit_code == 0, r1.output
    manifest = tmp_path / "first" / "manifest.json"
    data = json.loads(manifest.read_text())
    first, again = load_experiment(exp_file), load_experiment(manifest)
    assert again.controllers == first.controllers and again.settings == first.settings
    # the file sets no map: the CLI drives its default map (toolkit.cli.options.with_map)
    assert again.env_config.map.kind == DEFAULT_MAP != first.env_config.map.kind
    assert again.seeds == first.seeds and again.env_config == with_map(
        first.env_config, None, keeps_map=False)
    assert config_id(again.env_config.model_dump_json()) == data["config_id"]

    r2 = runner.invoke(cli.app, ["evaluate", "--experiment", str(manifest), "--out",
                                 str(tmp_path / "rerun"), "--workers", "1"])
    assert r2.exit_code == 0, r2.output
    assert "warning" not in r2.stderr  # same config id: the rerun repeats the run
    a = pd.read_parquet(tmp_path / "first" / "results.parquet")
    b = pd.read_parquet(tmp_path / "rerun" / "results.parquet")
    assert len(a) == 2 and sorted(a.controller) == ["actn:2", "actn:8"]
    pd.testing.assert_frame_equal(a.drop(columns=list(TIMING_COLUMNS)),
                                  b.drop(columns=list(TIMING_COLUMNS)))
    rerun = json.loads((tmp_path / "rerun" / "manifest.json").read_text())
    for key in ("controllers", "settings", "seeds", "env_config", "config_id"):
        assert rerun[key] == data[key]


def test_manifest_settings_none_and_flags_agree() -> None:
    exp = make_experiment({"controllers": "actn:2,rand", "settings": "none", "seeds": "0-1",
                           "env_config": EnvConfig().model_dump(mode="json")}, "f")
    assert exp.controllers == ("actn:2", "rand") and exp.settings == (None,)
    assert exp.seeds == (0, 1)


EXPERIMENTS = sorted(Path(__file__).resolve().parents[1].glob("experiments/*.toml"))


@pytest.mark.parametrize("path", EXPERIMENTS, ids=lambda p: p.name)
def test_every_shipped_experiment_file_validates(path: Path) -> None:
    exp = load_experiment(path)
    assert exp.controllers and exp.seeds
