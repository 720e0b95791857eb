"""The CLI speaks to people: each user error is one ``error:`` line on stderr and a non-zero
exit, no traceback (``--debug`` shows it); ``--version``; integer-list flags; train flags
and ``--train-config`` reach the saved ``train.json``."""

from __future__ import annotations

import json
import sys
from importlib.metadata import version
from pathlib import Path

import pytest
from typer.testing import CliRunner

from envs.config import ConfigError
from toolkit import cli
from toolkit.cli import repro as repro_cmd
from toolkit.cli.options import int_list
from toolkit.repro import stages as repro_stages

SHORT_ENV = {"route": {"length_m": 1500.0}}


def invoke(*args: str):
    return CliRunner().invoke(cli.app, [str(a) for a in args], prog_name="sleepcruise")


def assert_one_line_error(result, *needles: str) -> str:
    """Non-zero exit, exactly one stderr line starting ``error:``, no traceback."""
    assert result.exit_code != 0, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("error: ") and "Traceback" not in result.output
    for needle in needles:
        assert needle in err, err
    return err


def test_version() -> None:
    r = invoke("--version")
    assert r.exit_code == 0 and r.stdout.strip() == f"sleepcruise {version('sleepcruise')}"


def test_missing_ppo_model_is_one_line(tmp_path: Path) -> None:
    r = invoke("evaluate", "--controllers", f"ppo-lstm:{tmp_path / 'none'}", "--settings", "0",
               "--seeds", "0", "--out", tmp_path / "out")
    assert_one_line_error(r, "--controllers", "no PPO model")
    assert not (tmp_path / "out").exists()  # refused before any work


def test_debug_shows_the_exception(tmp_path: Path) -> None:
    r = invoke("--debug", "evaluate", "--controllers", f"ppo-lstm:{tmp_path / 'none'}",
               "--settings", "0", "--seeds", "0", "--out", tmp_path / "out")
    assert r.exit_code != 0 and r.exception is not None  # propagated, typer prints it


def test_ray_missing_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray → ImportError
    r = invoke("evaluate", "--controllers", "actn:2", "--settings", "0", "--seeds", "0",
               "--ray", "local", "--out", tmp_path / "out")
    assert_one_line_error(r, "--ray", "pip install 'sleepcruise[ray]'")


@pytest.mark.parametrize(("flag", "value", "needles"), [
    ("--settings", "0,5-2", ("--settings = '0,5-2'", "descending", "2-5")),
    ("--settings", "3-1", ("descending",)),
    ("--seeds", "0-99999999", ("--seeds", "100000000 entries", "at most 10000")),
    ("--seeds", "1,2,1", ("--seeds = '1,2,1'", "1 repeated")),
    ("--seeds", "0-3,2-3", ("2, 3 repeated",)),
    ("--seeds", "a", ("--seeds = 'a'", "not an integer")),
    ("--seeds", ",", ("--seeds", "empty")),
    ("--settings", "10000", ("--settings", "10000", "allowed 0..9999")),
])
def test_int_list_flags(flag: str, value: str, needles: tuple[str, ...], tmp_path: Path) -> None:
    r = invoke("evaluate", "--controllers", "actn:2", flag, value, "--out", tmp_path / "o")
    assert_one_line_error(r, *needles)


def test_int_list_parser_accepts_ranges() -> None:
    assert int_list("0-4,7", "--seeds") == [0, 1, 2, 3, 4, 7]
    assert int_list(" 3 ", "--seeds") == [3]


@pytest.mark.parametrize(("args", "needles"), [
    (("evaluate", "--controllers", "bogus:3"), ("--controllers = 'bogus:3'", "unknown",
                                                "available: actn")),
    (("evaluate", "--controllers", "actn:11"), ("actn level = 11.0", "[0.0, 10.0]")),
    (("evaluate", "--split", "nope"), ("--split", "nope")),
    (("evaluate", "--plugin", "no_such_module_xyz"), ("no_such_module_xyz",)),
    (("evaluate", "--experiment", "/no/such/file.toml"), ("does not exist",)),
    (("drive", "--level", "12"), ("--level = 12.0", "0..10")),
    (("figures", "/no/such/results"), ("no results in",)),
    (("repro", "fig7"), ("unknown figure", "fig3")),
    (("repro", "--protocol", "x"), ("--protocol = 'x'", "generalisation")),
    (("bench", "mpc", "--solvers", "foo"), ("--solvers",)),
    (("train", "--out", "/tmp/never-made-by-test"), ("--policy is required",)),
    (("train", "--policy", "cnn", "--out", "/tmp/never"), ("policy = 'cnn'", "'lstm'")),
    (("train", "--policy", "mlp", "--ent-coef", "3", "--out", "/tmp/never"),
     ("ent_coef = 3.0", "0.0 <= ent_coef <= 1.0")),
    (("train", "--policy", "mlp", "--device", "tpu", "--out", "/tmp/never"),
     ("--device = 'tpu'", "cpu, cuda")),
    (("train", "--policy", "mlp", "--settings", "0,0", "--out", "/tmp/never"),
     ("--settings = '0,0'", "repeated")),
    (("drive", "--setting", "10000"), ("--setting = 10000", "9999")),
    (("bench", "train", "--policies", "cnn"), ("cnn", "lstm")),
    # flag parsing (typer/click usage errors) is one line too
    (("evaluate", "--workers", "0"), ("'--workers'", "greater than or equal to 1",
                                      "sleepcruise evaluate --help")),
    (("train", "--policy", "mlp"), ("Missing option '--out'",)),
    (("evaluate", "--bogus"), ("No such option: --bogus",)),
    (("--bogus",), ("No such option: --bogus", "sleepcruise --help")),
    (("nocmd",), ("No such command 'nocmd'",)),
])
def test_user_errors_are_one_line(args: tuple[str, ...], needles: tuple[str, ...]) -> None:
    assert_one_line_error(invoke(*args), *needles)


def test_bad_config_files_are_one_line(tmp_path: Path) -> None:
    bad_key = tmp_path / "env.json"
    bad_key.write_text(json.dumps({"route": {"lenght_m": 900}}))
    assert_one_line_error(invoke("evaluate", "--config", bad_key),
                          str(bad_key), "route.lenght_m", "unknown key", "allowed keys: length_m")
    bad_value = tmp_path / "env.toml"
    bad_value.write_text("[route]\nlength_m = 5\n")
    assert_one_line_error(invoke("drive", "--config", bad_value), "route.length_m = 5", "200")
    broken = tmp_path / "broken.toml"
    broken.write_text("route = [\n")
    assert_one_line_error(invoke("drive", "--config", broken), "not valid TOML")


def test_repro_help_names_every_stage_and_the_quick_scale() -> None:
    assert list(repro_cmd.REPRO_STAGES) == repro_stages.stage_names()
    assert repro_cmd.REPRO_QUICK_HELP.endswith(repro_stages.quick_description())
    r = invoke("repro", "--help")
    text = " ".join(r.stdout.replace("│", " ").split())  # help panels wrap in boxes
    assert r.exit_code == 0 and "fig3" in text and "1.5 km" in text and "seconds" not in text


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-iteration mlp run trained through the CLI: hyper-parameters from a TOML file,
    some overridden by flags."""
    root = tmp_path_factory.mktemp("train")
    tc = root / "ppo.toml"
    tc.write_text("policy = 'mlp'\nn_epochs = 3\nent_coef = 0.01\nclip_range = 0.25\n"
                  "iterations = 5\nn_steps = 4\n")
    env = root / "env.json"
    env.write_text(json.dumps(SHORT_ENV))
    run = root / "run"
    r = invoke("train", "--train-config", tc, "--out", run, "--config", env, "--iterations", "2",
               "--clip-range", "0.3", "--batch-size", "2", "--log-std-init", "-1.0",
               "--device", "cpu", "--checkpoint-every", "1")
    assert r.exit_code == 0, r.output
    return run


def test_train_config_file_and_flags(trained: Path) -> None:
    cfg = json.loads((trained / "train.json").read_text())
    assert cfg["policy"] == "mlp" and cfg["n_epochs"] == 3 and cfg["ent_coef"] == 0.01  # file
    assert cfg["iterations"] == 2 and cfg["clip_range"] == 0.3  # flags override the file
    assert cfg["batch_size"] == 2 and cfg["log_std_init"] == -1.0 and cfg["n_steps"] == 4
    assert cfg["env_config"]["route"]["length_m"] == 1500.0
    assert (trained / "model" / "model.json").is_file()
    assert any((trained / "logs").rglob("events.out.tfevents.*"))  # TensorBoard


def test_train_into_existing_run_says_the_flag(trained: Path) -> None:
    r = invoke("train", "--policy", "mlp", "--out", trained, "--iterations", "2")
    err = assert_one_line_error(r, "--resume", "--out")
    assert "resume=True" not in err


def test_train_config_file_errors(tmp_path: Path) -> None:
    typo = tmp_path / "t.toml"
    typo.write_text("n_epoch = 3\n")
    assert_one_line_error(invoke("train", "--policy", "mlp", "--train-config", typo,
                                 "--out", tmp_path / "r"), str(typo), "n_epoch", "unknown")
    no_policy = tmp_path / "p.json"
    no_policy.write_text("{}")
    assert_one_line_error(invoke("train", "--train-config", no_policy, "--out", tmp_path / "r"),
                          "policy")
    assert_one_line_error(invoke("train", "--train-config", tmp_path / "missing.toml",
                                 "--out", tmp_path / "r"), "does not exist")


def _help_text(*args: str) -> str:
    r = CliRunner().invoke(cli.app, [*args, "--help"], prog_name="sleepcruise",
                           env={"COLUMNS": "250"})  # wide: no long word cut short
    assert r.exit_code == 0, r.output
    return " ".join(r.stdout.replace("│", " ").split())  # help panels wrap in boxes


def test_train_flags_come_from_train_config(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each train flag's help is its TrainConfig field's description and default, read from
    the field (a changed description or default shows at once: no second copy)."""
    from controllers.ppo.config import TrainConfig
    from toolkit.cli.train_flags import FILE_ONLY_FIELDS, flag_help

    text = _help_text("train")
    for name, info in TrainConfig.model_fields.items():
        flag = "--" + name.replace("_", "-")
        assert (flag in text.split()) == (name not in FILE_ONLY_FIELDS), flag
        if name not in FILE_ONLY_FIELDS:
            assert " ".join(flag_help(name).split()) in text and info.description in flag_help(name)
    assert "GAE λ of the advantage estimate (sb3: 0.95) (default 0.95)" in text
    field = TrainConfig.model_fields["gae_lambda"]
    monkeypatch.setattr(field, "description", "the λ of a test")
    monkeypatch.setattr(field, "default", 0.5)
    assert "--gae-lambda <float> the λ of a test (default 0.5)" in _help_text("train")


def test_help_needs_no_torch() -> None:
    """`sleepcruise --help` and the other commands' help do not import torch (train's flags
    are built only when train is parsed)."""
    import subprocess

    code = ("import sys; from toolkit.cli import app; from typer.testing import CliRunner; "
            "r = CliRunner().invoke(app, ['--help']); assert r.exit_code == 0, r.output; "
            "r = CliRunner().invoke(app, ['drive', '--help']); assert r.exit_code == 0; "
            "assert 'torch' not in sys.modules and 'controllers.ppo' not in sys.modules")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


# --- output to a closed pipe; which exceptions are the user's; physically wrong route files ----

REPO = Path(__file__).resolve().parents[1]


def _run_into_closed_pipe(argv: list[str]) -> tuple[int, str]:
    """Run ``argv`` (a python command line) with stdout a pipe whose reader has already
    closed (``... | head -0``), in this checkout; its exit status and stderr."""
    import os
    import subprocess

    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before the first byte is written
    paths = [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}
    try:
        proc = subprocess.run([sys.executable, *argv], stdout=write_end, stderr=subprocess.PIPE,
                              text=True, env=env, cwd=REPO, timeout=300)
    finally:
        os.close(write_end)
    return proc.returncode, proc.stderr


@pytest.mark.parametrize("args", [["--help"], ["drive", "--help"], ["maps", "--help"],
                                  ["controllers"], []])
def test_output_into_a_closed_pipe_ends_quietly_with_141(args: list[str]) -> None:
    """`sleepcruise --help | head -1`, `sleepcruise controllers | head -1`: no error line,
    exit 128 + SIGPIPE (the help is printed by typer/rich while parsing, inside main)."""
    code, err = _run_into_closed_pipe(["-m", "toolkit.cli", *args])
    assert (code, err) == (141, ""), err


def test_a_broken_pipe_at_the_last_flush_ends_quietly_too() -> None:
    """Output still buffered when the command returns fails only at the final flush."""
    script = ("import sys\nimport toolkit.cli.app\na = sys.modules['toolkit.cli.app']\n"
              "def app():\n"
              "    sys.stdout.write('buffered, not flushed\\n')\n"
              "    raise SystemExit(0)\n"
              "a.app = app\na.main()\n")
    code, err = _run_into_closed_pipe(["-c", script])
    assert (code, err) == (141, ""), err


class _ClusterDown(RuntimeError):
    """A RuntimeError a lower module marks as the user's to fix."""

    user_error = True


def _raise(exc: BaseException) -> None:
    raise exc


def _broken_pipe_seen_by_rich() -> None:
    try:
        raise BrokenPipeError(32, "Broken pipe")
    except BrokenPipeError:
        raise SystemExit(1) from None  # rich.console.Console.on_broken_pipe does this


@pytest.mark.parametrize(("make", "code", "needle"), [
    (lambda: _raise(ConfigError("route.length_m = 5: allowed [200, 100000]")), 2, "length_m = 5"),
    (lambda: _raise(ValueError("--ray = 'x': not an address")), 2, "--ray = 'x'"),
    (lambda: _raise(ConnectionError("ray at 10.0.0.1:6379 does not answer")), 2, "10.0.0.1"),
    (lambda: _raise(_ClusterDown("--ray local: the Ray head did not start")), 2, "did not start"),
    (lambda: _raise(RuntimeError("a bug")), 1, "internal error (RuntimeError: a bug)"),
    (lambda: _raise(BrokenPipeError(32, "Broken pipe")), 141, None),
    (_broken_pipe_seen_by_rich, 141, None),
])
def test_error_boundary_maps_exception_types_to_exit_codes(
    make, code: int, needle: str | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    import typer

    from toolkit.cli.errors import STATE, ErrorBoundary

    monkeypatch.setitem(STATE, "debug", False)
    app = typer.Typer(cls=ErrorBoundary)

    @app.callback()
    def _root() -> None:
        """Root."""

    @app.command("go")
    def _go() -> None:
        make()

    r = CliRunner().invoke(app, ["go"], prog_name="sleepcruise")
    assert r.exit_code == code, (r.output, r.exception)
    if needle is None:
        assert r.stdout == "" and r.stderr == ""
    else:
        assert_one_line_error(r, needle)


def test_a_route_file_with_a_creeping_speed_limit_is_refused(tmp_path: Path) -> None:
    """A route whose segments are posted at 1e-300 m/s was driven (ETA 3e302 s, reward 1.00):
    now one line naming the file, the field, the value and the range; exit 2."""
    route = {"format": "sleepcruise-route", "version": 1, "junctions": [],
             "segments": [{"s_start_m": 0.0, "length_m": 600.0, "curvature_1pm": 0.0,
                           "speed_limit_mps": 1e-300, "lanes": 1}],
             "checkpoints_m": [0.0, 300.0, 600.0]}
    path = tmp_path / "route.json"
    path.write_text(json.dumps(route))
    env = tmp_path / "env.json"
    env.write_text(json.dumps({"route": {"path": str(path)}}))
    r = invoke("drive", "--config", env)
    assert r.exit_code == 2
    assert_one_line_error(r, f"route file {str(path)!r}", "segments[0].speed_limit_mps = 1e-300",
                          "[1, 70] m/s")
