"""RL over MPC (issue 12): a PPO agent trained and evaluated with an MPC in the longitudinal
seat; the seat is validated at config time, saved with the model and restored on loading."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from controllers import registry
from controllers.episode import run_episode
from controllers.mpc import CasadiMPC, OsqpMPC
from controllers.ppo import load_agent, make_vec_env, train
from controllers.ppo.config import TrainConfig, load_train_config, make_train_config
from controllers.ppo.low_level import same_low_level, spec_from_options
from envs.config import ConfigError, make_env_config
from envs.gym.env import SleepCruiseEnv

EASY = {"route": {"length_m": 1200.0}}
KW = {"iterations": 2, "n_steps": 4, "env_config": EASY, "seed": 1, "progress": False}


@pytest.fixture(scope="module")
def mpc_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An lstm agent trained 2 iterations over mpc-osqp (its run folder)."""
    out = tmp_path_factory.mktemp("mpc") / "run"
    train("lstm", out, low_level="mpc-osqp", **KW)
    return out


@pytest.fixture(scope="module")
def autopilot_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("auto") / "run"
    train("lstm", out, **KW)
    return out


# ------------------------------------------------------------------------------ config
def test_default_is_the_autopilot() -> None:
    assert TrainConfig(policy="lstm").low_level is None
    for text in ("autopilot", "none", " Autopilot ", ""):
        assert make_train_config("lstm", low_level=text).low_level is None
    assert make_train_config("lstm", low_level=" mpc-osqp ").low_level == "mpc-osqp"
    assert make_train_config("lstm", low_level="mpc-casadi:horizon=4").low_level == \
        "mpc-casadi:horizon=4"


@pytest.mark.parametrize(("spec", "says"), [
    ("actn:5", "has no low-level"),
    ("mpc-nope", "'mpc-nope' is unknown; allowed: a controller with a low level, e.g. "
                 "mpc-casadi, mpc-osqp"),
    ("mpc-osqp:level=5", "the agent chooses the level"),
    ("mpc-osqp:horizon=99", "horizon_s"),
    ("MPC=mpc-osqp", "takes no label"),
])
def test_bad_low_level_is_one_clear_error(spec: str, says: str) -> None:
    with pytest.raises(ConfigError) as err:
        make_train_config("lstm", low_level=spec)
    text = str(err.value)
    assert f"low_level = {spec!r}" in text and says in text
    assert "Traceback" not in text


def test_an_older_train_json_reads_as_the_autopilot(tmp_path: Path) -> None:
    data = json.loads(TrainConfig(policy="mlp").to_json())
    del data["low_level"]
    (tmp_path / "train.json").write_text(json.dumps(data))
    cfg = load_train_config(tmp_path / "train.json")
    assert cfg.low_level is None and cfg.run_key() == TrainConfig(policy="mlp").run_key()


def test_the_seat_is_a_run_field_resume_refuses_another(mpc_run: Path) -> None:
    with pytest.raises(ValueError, match=r"low_level: stored 'mpc-osqp', given None"):
        train("lstm", mpc_run, resume=True, **KW)


# ------------------------------------------------------------------------------ training env
def _spy_levels(mpc) -> list[float]:
    """Record ``ctx.level`` of every plan the seated MPC makes."""
    seen: list[float] = []
    command = mpc.command

    def spy(ctx):
        seen.append(float(ctx.level))
        return command(ctx)

    mpc.command = spy
    return seen


@pytest.mark.parametrize(("spec", "cls"), [("mpc-osqp", OsqpMPC),
                                           ("mpc-casadi:horizon=3", CasadiMPC)])
def test_training_env_seats_the_mpc_at_the_agents_level(spec: str, cls: type) -> None:
    cfg = make_env_config(EASY)
    venv = make_vec_env(cfg, n_envs=2, low_level=spec)
    bases = [e.unwrapped for e in venv.envs]
    assert all(isinstance(b.low_level, cls) for b in bases)
    assert bases[0].low_level is not bases[1].low_level  # one MPC per env
    venv.reset()
    seen = _spy_levels(bases[0].low_level)
    action = np.array([[-0.4], [-0.2]], dtype=np.float32)  # levels 3 and 4
    _, _, done, infos = venv.step(action)
    assert len(seen) > 10 and set(seen) == {3.0}  # every plan of the section at the level
    assert infos[0]["level"] == 3.0 and infos[1]["level"] == 4.0
    if not done[0]:  # (a wake-up would have reset the env's record)
        assert np.isfinite(bases[0].trip_record({}).sections["decision_time_s"]).all()
    venv.close()


def test_multi_setting_env_seats_each_setting() -> None:
    venv = make_vec_env(make_env_config(EASY), settings=(0, 1), low_level="mpc-osqp")
    inner = venv.envs[0].unwrapped
    envs = [inner._env(k) for k in (0, 1)]
    assert all(isinstance(e.low_level, OsqpMPC) for e in envs)
    assert envs[0].low_level is not envs[1].low_level
    venv.close()


def test_default_training_env_has_the_autopilot() -> None:
    venv = make_vec_env(make_env_config(EASY))
    assert venv.envs[0].unwrapped.low_level is None
    venv.close()


# ------------------------------------------------------------------------------ save, restore
def test_the_saved_agent_records_the_seat(mpc_run: Path, autopilot_run: Path) -> None:
    meta = json.loads((mpc_run / "model" / "model.json").read_text())
    assert meta["low_level"] == "mpc-osqp" and meta["train_config"]["low_level"] == "mpc-osqp"
    assert json.loads((mpc_run / "train.json").read_text())["low_level"] == "mpc-osqp"
    meta = json.loads((autopilot_run / "model" / "model.json").read_text())
    assert meta["low_level"] is None


def test_evaluation_drives_with_the_mpc(mpc_run: Path) -> None:
    agent = registry.make(f"ppo-lstm:{mpc_run}")
    assert isinstance(agent.low_level(), OsqpMPC)
    assert agent.low_level() is not registry.make(f"ppo-lstm:{mpc_run}").low_level()
    sections = run_episode(agent, SleepCruiseEnv(config=EASY), seed=5).record.sections
    assert len(sections) > 0
    assert np.isfinite(sections["decision_time_s"]).all()  # an MPC planned every section
    assert (sections["fallbacks"] >= 0).all()


def test_the_autopilot_agent_drives_with_the_autopilot(autopilot_run: Path) -> None:
    agent = registry.make(f"ppo-lstm:{autopilot_run}")
    assert agent.low_level() is None
    sections = run_episode(agent, SleepCruiseEnv(config=EASY), seed=5).record.sections
    assert np.isnan(sections["decision_time_s"]).all()


def test_an_explicit_matching_seat_loads(mpc_run: Path) -> None:
    for spec in (f"ppo-lstm:path={mpc_run},low_level=mpc-osqp",
                 f"ppo-lstm:path={mpc_run},low_level=mpc-osqp,horizon=5",  # the default
                 f"ppo-lstm:low_level=mpc-osqp:horizon_s=5,path={mpc_run}"):
        assert isinstance(registry.make(spec).low_level(), OsqpMPC), spec
    assert isinstance(load_agent(mpc_run, low_level="mpc-osqp").low_level(), OsqpMPC)


@pytest.mark.parametrize("given", ["mpc-casadi", "autopilot", "mpc-osqp,horizon=6"])
def test_a_mismatched_seat_is_one_line_naming_both(mpc_run: Path, given: str) -> None:
    with pytest.raises(ValueError) as err:
        registry.make(f"ppo-lstm:path={mpc_run},low_level={given}")
    text = str(err.value)
    assert "\n" not in text
    assert "trained over low level 'mpc-osqp'" in text
    want = {"mpc-casadi": "'mpc-casadi'", "autopilot": "autopilot",
            "mpc-osqp,horizon=6": "'mpc-osqp:horizon=6'"}[given]
    assert f"low_level = {want} was given" in text


def test_an_autopilot_agent_refuses_an_mpc_seat(autopilot_run: Path) -> None:
    with pytest.raises(ValueError, match=r"trained over low level autopilot, but low_level = "
                                         r"'mpc-osqp' was given"):
        load_agent(autopilot_run, low_level="mpc-osqp")
    assert load_agent(autopilot_run, low_level=None).low_level() is None


def test_spec_options_after_low_level_are_the_mpcs() -> None:
    opts = {"path": "d", "low_level": "mpc-osqp", "horizon": "6", "w_jerk": "2"}
    assert spec_from_options(opts) == "mpc-osqp:horizon=6,w_jerk=2" and opts == {"path": "d"}
    assert same_low_level("mpc-osqp", "mpc-osqp:horizon=5")
    assert not same_low_level("mpc-osqp", "mpc-casadi")
    assert not same_low_level(None, "mpc-osqp") and same_low_level("autopilot", None)


# ------------------------------------------------------------------------------ CLI
def test_cli_train_low_level(tmp_path: Path) -> None:
    from toolkit import cli

    run = CliRunner().invoke(cli.app, ["train", "--policy", "mlp", "--out", str(tmp_path / "r"),
                                       "--iterations", "1", "--n-steps", "4",
                                       "--low-level", "mpc-osqp"], prog_name="sleepcruise")
    assert run.exit_code == 0, run.output
    assert json.loads((tmp_path / "r" / "train.json").read_text())["low_level"] == "mpc-osqp"
    bad = CliRunner().invoke(cli.app, ["train", "--policy", "mlp", "--out", str(tmp_path / "b"),
                                       "--low-level", "actn:5"], prog_name="sleepcruise")
    assert bad.exit_code != 0
    assert "low_level = 'actn:5'" in bad.output and "no low-level" in bad.output
