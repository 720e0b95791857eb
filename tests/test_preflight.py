"""Checked before any work: a refused ``evaluate`` is one ``error:`` line naming the flag or
field, exit 2, no progress bar, and nothing left behind (no ``--out`` folder if there was
none, an existing one unchanged); the same checks through :func:`run_comparison`."""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from controllers.ppo.shipped import shipped_agent
from controllers.registry import make
from envs.config import SUMO_STEP_S, ConfigError, make_env_config
from toolkit import cli
from toolkit.preflight import PreflightError, check_out_dir
from toolkit.runner import run_comparison

TRIANGLE = {
    "format": "sleepcruise-map",
    "version": 1,
    "name": "triangle",
    "nodes": [
        {"id": 0, "x_m": 0.0, "y_m": 0.0, "control": "stop"},
        {"id": 1, "x_m": 200.0, "y_m": 0.0, "control": "none"},
        {"id": 2, "x_m": 100.0, "y_m": 160.0, "control": "yield"},
    ],
    "edges": [
        {"id": 0, "u": 0, "v": 1, "lanes": 1, "speed_limit_mps": 11.0},
        {"id": 1, "u": 1, "v": 2, "lanes": 2, "speed_limit_mps": 15.0},
        {"id": 2, "u": 2, "v": 0, "lanes": 1, "speed_limit_mps": 12.0},
    ],
}
SHORT = {"route": {"length_m": 600.0, "checkpoint_spacing_m": 300.0}}
RUN = ("--controllers", "rand", "--settings", "0", "--seeds", "0", "--workers", "1")


def invoke(*args: str | Path):
    return CliRunner().invoke(cli.app, [str(a) for a in args], prog_name="sleepcruise")


def refused(result, *needles: str) -> str:
    """Exit 2, one stderr line ``error: …`` holding every needle, no progress bar."""
    err = result.stderr.strip()
    assert result.exit_code == 2, (result.exit_code, result.output)
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    assert "trips:" not in result.output and "\r" not in err, err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


def _map_config(tmp_path: Path, name: str, content: bytes) -> Path:
    (tmp_path / f"{name}.json").write_bytes(content)
    cfg = tmp_path / f"cfg_{name}.json"
    cfg.write_text(json.dumps({**SHORT, "map": {"kind": "file",
                                                "path": str(tmp_path / f"{name}.json")}}))
    return cfg


def _dangling() -> bytes:
    data = json.loads(json.dumps(TRIANGLE))
    data["edges"][1]["v"] = 99
    return json.dumps(data).encode()


BAD_CONFIGS = {
    "malformed map": (lambda p: _map_config(p, "bad", b'{"nodes": [ oops'),
                      ("bad.json", "is not valid JSON")),
    "binary map": (lambda p: _map_config(p, "bin", b"\x00\x01\x02\xff\xfe binary"),
                   ("bin.json", "is not UTF-8 text")),
    "dangling edge": (lambda p: _map_config(p, "dangle", _dangling()),
                      ("dangle.json", "edges[1].v = 99", "no node with this id")),
    "unknown profile": (lambda p: _write(p / "prof.json", {"autopilot": {"profile": "nope"}}),
                        ("autopilot.profile = 'nope'", "intended")),
    "sumo tick": (lambda p: _write(p / "sumo.json", {"sim": {"backend": "sumo", "dt_s": 0.03}}),
                  ("sim.dt_s = 0.03", "divides it", "0.05")),
}


def _write(path: Path, data: dict) -> Path:
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("case", sorted(BAD_CONFIGS))
@pytest.mark.parametrize("out_exists", [False, True])
def test_bad_config_refused_before_the_bar_leaving_nothing(tmp_path, case, out_exists):
    make_cfg, needles = BAD_CONFIGS[case]
    cfg = make_cfg(tmp_path)
    out = tmp_path / "out"
    if out_exists:
        out.mkdir()
        (out / "keep.txt").write_text("mine")
    r = invoke("evaluate", "--config", cfg, "--out", out, *RUN)
    refused(r, "--config", *needles)
    if out_exists:
        assert sorted(os.listdir(out)) == ["keep.txt"]
    else:
        assert not out.exists()


def test_good_map_file_passes_the_checks(tmp_path):
    cfg = _map_config(tmp_path, "good", json.dumps(TRIANGLE).encode())
    df = run_comparison(["rand"], [0], [0], tmp_path / "out",
                        env_config=json.loads(cfg.read_text()), workers=1, progress=False)
    assert len(df) == 1


def test_runner_api_refuses_a_bad_map_before_creating_the_folder(tmp_path):
    cfg = _map_config(tmp_path, "dangle", _dangling())
    out = tmp_path / "deep" / "out"
    with pytest.raises(PreflightError, match=r"^env_config: map file .*edges\[1\]\.v = 99"):
        run_comparison(["rand"], [0], [0], out, env_config=json.loads(cfg.read_text()),
                       workers=1, progress=False)
    assert not (tmp_path / "deep").exists()


def test_sumo_tick_is_checked_by_config_validation():
    from envs.sim.sumo_backend import SUMO_STEP_S as BACKEND_STEP_S

    assert SUMO_STEP_S == BACKEND_STEP_S
    with pytest.raises(ConfigError, match=r"sim\.dt_s = 0\.03 with sim\.backend = 'sumo'"):
        make_env_config(sim__backend="sumo", sim__dt_s=0.03)
    for dt in (0.1, 0.05, 0.025, 0.02, 0.01, 0.001):
        make_env_config(sim__backend="sumo", sim__dt_s=dt)
    make_env_config(sim__dt_s=0.03)  # the built-in kernel takes any tick in range


# --- controller specs ------------------------------------------------------------------------

@pytest.fixture
def gen_folder(tmp_path, monkeypatch) -> Path:
    assert shipped_agent("lstm", "gen") is not None, "the package ships ppo-lstm:gen"
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_spec_naming_a_shipped_agent_and_a_folder_is_refused_naming_both(gen_folder):
    (gen_folder / "gen").mkdir()
    r = invoke("evaluate", "--controllers", "ppo-lstm:gen", "--settings", "0", "--seeds", "0",
               "--out", "out")
    refused(r, "--controllers = 'ppo-lstm:gen'", "ambiguous", str(shipped_agent("lstm", "gen")),
            str(gen_folder / "gen"), "ppo-lstm:./gen")
    assert not (gen_folder / "out").exists()


def test_dot_slash_means_the_path(gen_folder):
    shutil.copytree(shipped_agent("lstm", "gen"), gen_folder / "gen")
    ctrl = make("ppo-lstm:./gen")
    assert ctrl is not None
    with pytest.raises(ValueError, match="ambiguous"):
        make("ppo-lstm:gen")


def test_out_folder_that_would_shadow_a_shipped_name_is_refused(gen_folder):
    r = invoke("evaluate", "--controllers", "ppo-lstm:gen", "--settings", "0", "--seeds", "0",
               "--out", "gen")
    refused(r, "--controllers = 'ppo-lstm:gen'", "--out = 'gen'", "ambiguous",
            str(shipped_agent("lstm", "gen")))
    assert not (gen_folder / "gen").exists()


@pytest.mark.parametrize("flag", ["--controllers", "--settings", "--seeds"])
@pytest.mark.parametrize("value", ["", " "])
def test_empty_list_flags_are_refused_not_defaulted(tmp_path, flag, value):
    args = dict(zip(RUN[::2], RUN[1::2], strict=True))
    args[flag] = value
    out = tmp_path / "out"
    r = invoke("evaluate", *[x for kv in args.items() for x in kv], "--out", out)
    refused(r, f"{flag} = {value!r}", "empty")
    assert not out.exists()


# --- the output folder -----------------------------------------------------------------------

def test_out_that_is_a_file_is_refused_naming_the_flag(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    refused(invoke("evaluate", *RUN, "--out", f), f"--out = {str(f)!r}", "is a file")
    assert f.read_text() == "x"


def test_out_under_a_file_is_refused_naming_the_flag(tmp_path):
    # root writes anywhere a permission bit forbids; a parent that is a file stops anyone
    f = tmp_path / "afile"
    f.write_text("x")
    refused(invoke("evaluate", *RUN, "--out", f / "sub"), "--out", str(f), "is a file")
    assert f.read_text() == "x"


def test_read_only_out_is_refused_naming_the_flag(tmp_path, monkeypatch):
    # the access check itself (as root, chmod does not stop writing; os.access is faked)
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if (
        Path(p) == ro and mode & os.W_OK) else real(p, mode, **kw))
    refused(invoke("evaluate", *RUN, "--out", ro), f"--out = {str(ro)!r}", "not writable")
    refused(invoke("evaluate", *RUN, "--out", ro / "new"), "--out", "its parent", "not writable")
    assert os.listdir(ro) == []


def test_out_on_a_read_only_file_system_is_refused():
    # /proc/sys is read-only to every user on Linux, root included (the machines this runs on)
    assert os.path.isdir("/proc/sys") and not os.access("/proc/sys", os.W_OK)
    with pytest.raises(PreflightError, match=r"^out_dir = '/proc/sys/sc-out'.*not writable"):
        check_out_dir("/proc/sys/sc-out")


# --- Ray -------------------------------------------------------------------------------------

def test_ray_address_with_nothing_listening_is_refused_quickly(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "out"
    t0 = time.monotonic()
    r = invoke("evaluate", *RUN, "--out", out, "--ray", f"127.0.0.1:{port}")
    refused(r, f"--ray = '127.0.0.1:{port}'", "nothing answers")
    assert time.monotonic() - t0 < 30
    assert not out.exists()


def test_ray_address_that_is_not_an_address_is_refused(tmp_path):
    refused(invoke("evaluate", *RUN, "--out", tmp_path / "o", "--ray", "nonsense"),
            "--ray = 'nonsense'", "HOST:PORT")
    assert not (tmp_path / "o").exists()


def test_ray_that_does_not_start_is_one_line_and_leaves_nothing(tmp_path, monkeypatch):
    import ray  # the dev extra installs it

    def fail_init(*args, **kwargs):
        raise RuntimeError("The current node timed out during startup.\nsee the log")

    monkeypatch.setattr(ray, "init", fail_init)
    out = tmp_path / "out"
    refused(invoke("evaluate", *RUN, "--out", out, "--ray", "local"),
            "--ray = 'local'", "Ray did not start", "timed out during startup")
    assert not out.exists()


def test_experiment_file_refusals_name_its_keys(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    exp = tmp_path / "exp.json"
    exp.write_text(json.dumps({"controllers": ["rand"], "settings": [0], "seeds": [0],
                               "runner": {"out": str(f)}}))
    refused(invoke("evaluate", "--experiment", exp), f"--experiment {exp}: runner.out", "file")
    cfg = json.loads(_map_config(tmp_path, "dangle", _dangling()).read_text())
    exp.write_text(json.dumps({"controllers": ["rand"], "settings": [0], "seeds": [0],
                               "env_config": cfg}))
    out = tmp_path / "out"
    refused(invoke("evaluate", "--experiment", exp, "--out", out),
            f"--experiment {exp}: env_config: map file", "edges[1].v = 99")
    assert not out.exists()
