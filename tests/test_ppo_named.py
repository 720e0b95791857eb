"""Agents loadable by name from package data (issue 12): ``ppo-lstm:paper`` resolves to
``controllers/ppo/agents/lstm-paper/``. Tested with a tiny agent trained into a temporary
agents root (never a fake agent in the package)."""

from __future__ import annotations

import fnmatch
import shutil
import tomllib
from pathlib import Path

import pytest

from controllers import registry
from controllers.mpc import OsqpMPC
from controllers.ppo import PPOController, shipped, train
from controllers.ppo.shipped import ShippedAgent, agents_root, shipped_agent, shipped_agents

ROOT = Path(__file__).resolve().parents[1]
KW = {"iterations": 1, "n_steps": 4, "env_config": {"route": {"length_m": 1200.0}},
      "progress": False}


@pytest.fixture(scope="module")
def agents(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An agents root with a tiny mlp agent ``tiny`` (over mpc-osqp) and an incomplete one."""
    root = tmp_path_factory.mktemp("agents")
    train("mlp", root / "mlp-tiny", low_level="mpc-osqp", **KW)
    broken = root / "mlp-broken" / "model"
    broken.mkdir(parents=True)
    shutil.copy(root / "mlp-tiny" / "model" / "model.json", broken / "model.json")  # no zip
    (root / "README.md").write_text("not an agent")
    return root


@pytest.fixture
def root(agents: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setattr(shipped, "AGENTS_DIR", agents)
    return agents


def test_shipped_agent_by_policy_and_name(root: Path) -> None:
    assert shipped_agent("mlp", "tiny") == root / "mlp-tiny"
    assert shipped_agent("lstm", "tiny") is None  # another policy's
    assert shipped_agent("mlp", "broken") is None  # incomplete: no model.zip
    for bad in ("../mlp-tiny", "", "a/b", "nope"):
        assert shipped_agent("mlp", bad) is None
    assert shipped_agents() == [ShippedAgent("mlp", "tiny", root / "mlp-tiny")]
    assert shipped_agents()[0].spec == "ppo-mlp:tiny"


def test_registry_loads_a_shipped_agent_by_name(root: Path) -> None:
    agent = registry.make("ppo-mlp:tiny")
    assert isinstance(agent, PPOController) and agent.policy_kind == "mlp"
    assert isinstance(agent.low_level(), OsqpMPC)  # the seat it was trained over
    assert isinstance(registry.make("ppo-mlp:path=tiny,low_level=mpc-osqp"), PPOController)


def test_an_unknown_name_lists_the_shipped_ones(root: Path) -> None:
    with pytest.raises(FileNotFoundError) as err:
        registry.make("ppo-mlp:nope")
    text = str(err.value)
    assert "no PPO model at 'nope': it is neither a model folder nor a shipped mlp agent" \
        in text
    assert "shipped mlp agents: tiny" in text and "broken" not in text
    with pytest.raises(FileNotFoundError, match="shipped transformer agents: none"):
        registry.make("ppo-transformer:tiny")


def test_an_existing_path_wins_over_a_name(root: Path, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.copytree(root / "mlp-tiny", tmp_path / "tiny")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(shipped, "AGENTS_DIR", tmp_path / "empty")
    assert isinstance(registry.make("ppo-mlp:tiny"), PPOController)


def test_the_root_from_the_environment(agents: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(shipped, "AGENTS_DIR", None)
    monkeypatch.setenv(shipped.AGENTS_ENV, str(agents))
    assert agents_root() == agents and shipped_agent("mlp", "tiny") == agents / "mlp-tiny"
    monkeypatch.delenv(shipped.AGENTS_ENV)
    assert agents_root() == shipped.PACKAGE_AGENTS_DIR == ROOT / "controllers/ppo/agents"


def test_package_data_ships_the_agent_files() -> None:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    globs = data["tool"]["setuptools"]["package-data"]["controllers.ppo"]
    for rel in ("agents/lstm-paper/model/model.json", "agents/lstm-paper/model/model.zip",
                "agents/transformer-paper/model/model.json",
                "agents/transformer-paper/model/model.zip"):
        assert any(fnmatch.fnmatch(rel, g) for g in globs), rel


def _package_agents() -> list[ShippedAgent]:
    """The agents in the package's own folder (whatever ``$SLEEPCRUISE_AGENTS_DIR`` says)."""
    saved, shipped.AGENTS_DIR = shipped.AGENTS_DIR, shipped.PACKAGE_AGENTS_DIR
    try:
        return shipped_agents()
    finally:
        shipped.AGENTS_DIR = saved


@pytest.fixture
def package_agents(monkeypatch: pytest.MonkeyPatch) -> None:
    """Load agents by name from the package's folder during the test."""
    monkeypatch.setattr(shipped, "AGENTS_DIR", shipped.PACKAGE_AGENTS_DIR)


@pytest.mark.parametrize("agent", _package_agents(), ids=lambda a: a.spec)
def test_every_agent_in_the_package_loads(agent: ShippedAgent, package_agents: None) -> None:
    """Each agent in controllers/ppo/agents/ loads by its name."""
    assert registry.make(agent.spec).policy_kind == agent.policy


def test_the_shipped_paper_agents_drive_a_held_out_trip_without_training(
        tmp_path: Path, package_agents: None) -> None:
    """A fresh install evaluates Fig. 3's seed-0 agents by name (the main table's LSTM and TF
    rows): the LSTM drives a middle-low level, the Transformer the level 0 it collapsed to
    (its policy mean lies far below the clip; docs/results.md, "Why the Transformer
    collapses")."""
    from toolkit.runner import run_comparison

    names = {a.name for a in shipped_agents()}
    assert {"paper", "gen"} <= names
    df = run_comparison(["ppo-lstm:paper", "ppo-transformer:paper"], [170], [1000],
                        tmp_path, env_config={"route": {"length_m": 1500.0}}, workers=1,
                        progress=False).set_index("controller")
    assert 2.0 < df.loc["ppo-lstm:paper", "mean_level"] < 4.0
    assert df.loc["ppo-transformer:paper", "mean_level"] == 0.0
    assert df["completed"].all()
