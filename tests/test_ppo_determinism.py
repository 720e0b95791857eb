"""Training is deterministic for a seed with the speed settings (fused Adam), and the optimiser
keeps sb3's Adam settings."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from controllers.ppo import load_agent, make_model, make_vec_env, train
from controllers.ppo.config import resolve_env_config

EASY = {"route": {"length_m": 1200.0}}


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "rewards.csv").open() as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]


@pytest.mark.parametrize("policy", ["lstm", "transformer"])
def test_same_seed_same_training(policy: str, tmp_path: Path) -> None:
    kw = {"iterations": 3, "n_steps": 8, "env_config": EASY, "seed": 3, "progress": False}
    a = load_agent(train(policy, tmp_path / "a", **kw))
    b = load_agent(train(policy, tmp_path / "b", **kw))
    assert _rows(tmp_path / "a") == _rows(tmp_path / "b")
    for k, v in a.model.policy.state_dict().items():
        torch.testing.assert_close(b.model.policy.state_dict()[k], v, rtol=0, atol=0)
    c = load_agent(train(policy, tmp_path / "c", **{**kw, "seed": 4}))
    assert any(not torch.equal(c.model.policy.state_dict()[k], v)
               for k, v in a.model.policy.state_dict().items())


def test_adam_is_fused_with_sb3s_eps() -> None:
    cfg = resolve_env_config(EASY)
    opt = make_model("mlp", make_vec_env(cfg), n_steps=8).policy.optimizer
    assert isinstance(opt, torch.optim.Adam)
    assert opt.defaults["eps"] == 1e-5 and opt.defaults["fused"] is True
    assert opt.defaults["lr"] == 1e-4
    old = make_model("mlp", make_vec_env(cfg), n_steps=8, fused_adam=False).policy.optimizer
    assert not old.defaults["fused"] and old.defaults["eps"] == 1e-5
