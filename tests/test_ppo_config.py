"""TrainConfig's PPO coefficients and config files (TOML / JSON)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from controllers.ppo import make_vec_env
from controllers.ppo.config import TrainConfig, load_train_config, make_train_config
from controllers.ppo.model import model_from_config
from envs.config import ConfigError

TINY = {"route": {"length_m": 600.0}}


def test_defaults_are_sb3s_and_reach_the_model() -> None:
    cfg = make_train_config("mlp", env_config=TINY, n_steps=8)
    assert (cfg.ent_coef, cfg.clip_range, cfg.gae_lambda, cfg.vf_coef, cfg.max_grad_norm) == (
        0.0, 0.2, 0.95, 0.5, 0.5)
    model = model_from_config(cfg, make_vec_env(cfg.env_config))
    assert (model.ent_coef, model.clip_range(1.0), model.gae_lambda, model.vf_coef,
            model.max_grad_norm) == (0.0, 0.2, 0.95, 0.5, 0.5)
    custom = make_train_config(cfg, ent_coef=0.01, clip_range=0.1, gae_lambda=0.9,
                               vf_coef=0.25, max_grad_norm=1.0, n_epochs=4, batch_size=4,
                               log_std_init=-1.0)
    model = model_from_config(custom, make_vec_env(cfg.env_config))
    assert (model.ent_coef, model.clip_range(1.0), model.gae_lambda, model.vf_coef,
            model.max_grad_norm, model.n_epochs, model.batch_size) == (
        0.01, 0.1, 0.9, 0.25, 1.0, 4, 4)
    assert float(model.policy.log_std.detach()[0]) == -1.0
    # they decide what is learned: a resume must match them
    assert custom.run_key()["ent_coef"] == 0.01


def test_from_file_reads_toml_and_json(tmp_path: Path) -> None:
    toml = tmp_path / "run.toml"
    toml.write_text('policy = "lstm"\niterations = 30\nent_coef = 0.005\nclip_range = 0.15\n'
                    'n_epochs = 5\nbatch_size = 10\n\n[env_config.route]\nlength_m = 1200.0\n')
    cfg = TrainConfig.from_file(toml)
    assert (cfg.policy, cfg.iterations, cfg.ent_coef, cfg.clip_range, cfg.n_epochs,
            cfg.batch_size) == ("lstm", 30, 0.005, 0.15, 5, 10)
    assert cfg.env_config.route.length_m == 1200.0
    js = tmp_path / "run.json"
    js.write_text(cfg.to_json())
    assert TrainConfig.from_file(js) == cfg == load_train_config(js)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('policy = "lstm"\nent_coeff = 0.1\n', r"ent_coeff = 0.1: unknown field"),
        ('policy = "lstm"\nclip_range = 0.0\n',
         r"clip_range = 0.0: .*allowed 0.0 < clip_range <= 1.0"),
        ('policy = "lstm"\nent_coef = -0.1\n', r"ent_coef = -0.1: .*allowed 0.0 <= ent_coef"),
        ('policy = "lstm"\ngae_lambda = 1.5\n', r"gae_lambda = 1.5: .*<= 1.0"),
        ('policy = "lstm"\nmax_grad_norm = nan\n', r"max_grad_norm = nan: "),
        ('policy = "lstm"\nvf_coef = "big"\n', r"vf_coef = 'big': "),
        ('policy = "lstm"\n[env_config.route]\nlenght_m = 5\n',
         r"env_config.route.lenght_m = 5: unknown field"),
        ("policy = lstm\n", "is not valid TOML"),
    ],
)
def test_bad_files_name_the_file_field_value_and_range(text: str, message: str,
                                                       tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as err:
        TrainConfig.from_file(path)
    assert str(path) in str(err.value)


def test_bad_json_and_missing_files(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text("[1, 2]")
    with pytest.raises(ConfigError, match="list") as err:
        TrainConfig.from_file(path)
    assert str(path) in str(err.value)
    with pytest.raises(ConfigError, match="does not exist"):
        TrainConfig.from_file(tmp_path / "nowhere.toml")


def test_old_train_json_without_the_new_fields_loads_with_todays_behaviour(
        tmp_path: Path) -> None:
    cfg = make_train_config("mlp", env_config=TINY, n_steps=8)
    old = json.loads(cfg.to_json())
    for key in ("ent_coef", "clip_range", "gae_lambda", "vf_coef", "max_grad_norm"):
        del old[key]
    path = tmp_path / "train.json"
    path.write_text(json.dumps(old))
    assert TrainConfig.from_file(path) == cfg
