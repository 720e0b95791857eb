"""The two agent protocols: multi-setting trip pools (controllers.ppo) and their repro hook
(toolkit.repro): paper (one model per setting, tested on other trips of it) and
generalisation (one model across the train settings, tested on held-out settings)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from controllers.ppo import training_env
from controllers.ppo.config import make_train_config
from controllers.ppo.data import TripSeedWrapper, trip_pairs, trip_pool
from envs.config import ConfigError
from toolkit.protocol import get_split, setting_stratum
from toolkit.repro import options as repro_options
from toolkit.repro import protocols as repro_protocols
from toolkit.repro import stages as repro_stages
from toolkit.repro import training as repro_training

SHORT = {"route": {"length_m": 600}}


def test_multi_setting_pool_trains_and_visits_several_settings(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from controllers.ppo.train import train

    visited: list[int] = []
    reset = training_env.MultiSettingEnv.reset

    def spy(self, *, seed=None, options=None):
        obs, info = reset(self, seed=seed, options=options)
        visited.append(info["setting"])
        return obs, info

    monkeypatch.setattr(training_env.MultiSettingEnv, "reset", spy)
    cfg = make_train_config("mlp", iterations=3, n_steps=8, settings=[0, 5, 7], seeds=[0, 1, 2],
                            data_regime="pool", env_config=SHORT, checkpoint_every=3)
    model_dir = train(cfg, tmp_path / "run", progress=False)
    meta = json.loads((model_dir / "model.json").read_text())
    assert meta["settings"] == [0, 5, 7] and meta["trip_pool"] == [0, 1, 2]
    assert len(set(visited)) > 1 and set(visited) <= {0, 5, 7}


def test_pair_draw_and_config_checks() -> None:
    env = training_env.make_env_fn(make_train_config("mlp", env_config=SHORT).env_config,
                                   "pool", trip_pool(4, 0), seed=1, settings=(3, 9))()
    wrapper = env.get_wrapper_attr("draw_trip").__self__
    assert isinstance(wrapper, TripSeedWrapper)
    pairs = {tuple(p) for p in trip_pairs((3, 9), trip_pool(4, 0))}
    seen = set()
    for _ in range(12):
        _, info = env.reset()
        seen.add((info["setting"], info["trip_seed"]))
    assert seen <= pairs and len({k for k, _ in seen}) == 2
    with pytest.raises(ConfigError, match="not both"):
        make_train_config("mlp", setting=1, settings=[1, 2])
    with pytest.raises(ConfigError, match="repeat"):
        make_train_config("mlp", settings=[1, 1])
    with pytest.raises(ConfigError, match="data_regime"):
        make_train_config("mlp", seeds=[1, 2])
    with pytest.raises(ConfigError, match="integer"):
        make_train_config("mlp", settings=[True])
    # a single-setting config is unchanged (resumable against an older train.json)
    assert make_train_config("mlp").run_key()["settings"] is None


def test_trip_pool_exclude_keeps_an_unaffected_pool() -> None:
    pool = trip_pool(10, 0)
    assert (trip_pool(10, 0, exclude=range(1000, 1010)) == pool).all()
    moved = trip_pool(10, 0, exclude=[int(pool[0])])
    assert int(pool[0]) not in moved and len(moved) == 10


def test_paper_protocol_pool_and_test_trips_are_disjoint(tmp_path: Path) -> None:
    settings = repro_protocols.paper_settings()
    assert len(settings) == 3 and set(settings) <= set(get_split("train").settings)
    strata = [setting_stratum(k) for k in settings]
    assert len({c for c, _ in strata}) == 3 and len({b for _, b in strata}) == 3
    for quick in (True, False):
        agents = repro_protocols.protocol_agents("paper", tmp_path, quick, policies=("lstm",))
        assert len(agents) == (2 if quick else 3)
        for a in agents:
            train = a.train_trips()
            test = {(k, s) for k in a.test_settings for s in a.test_seeds}
            assert len(train) == repro_protocols.PAPER_POOL_SIZE and not train & test
            assert a.train_settings == a.test_settings  # one model per setting
            assert not {s for _, s in train} & set(get_split("test").seeds)


def test_generalisation_protocol_never_trains_on_a_test_setting(tmp_path: Path) -> None:
    train, test = get_split("train"), get_split("test")
    for quick in (True, False):
        (a,) = repro_protocols.protocol_agents("generalisation", tmp_path, quick,
                                               policies=("lstm",))
        trained = {k for k, _ in a.train_trips()}
        assert trained == set(train.settings) and not trained & set(test.settings)
        assert set(a.test_settings) <= set(test.settings)
        assert {s for _, s in a.train_trips()} == set(train.seeds)


def test_repro_hook_trains_and_labels_agents_by_protocol(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[dict] = []

    def fake_train(policy, run, *, iterations, seed, resume, opts, **overrides):
        cfg = make_train_config(policy, iterations=iterations, seed=seed, **overrides)
        calls.append({"policy": policy, "run": run, **overrides})
        (run / "model").mkdir(parents=True)
        (run / "model" / "model.json").write_text(json.dumps({"iterations": iterations}))
        assert cfg.data_regime == "pool"

    monkeypatch.setattr(repro_training, "train_agent", fake_train)
    opts = repro_options.ReproOptions(out=tmp_path, quick=True, agent_iterations=2,
                                      agent_policies=("lstm", "transformer"))
    gen = repro_protocols.ensure_protocol_agents(opts, "generalisation")
    paper = repro_protocols.ensure_protocol_agents(opts, "paper")
    assert [a.label for a in gen] == ["LSTM-gen", "TF-gen"]
    ks = repro_protocols.paper_settings(2)
    assert [a.label for a in paper] == [f"{p}-s{k}" for k in ks for p in ("LSTM", "TF")]
    seed0 = opts.results_dir / "protocols" / "generalisation" / "lstm" / "seed0"
    assert gen[0].spec == f"LSTM-gen=ppo-lstm:{seed0}"
    assert calls[0]["settings"] == tuple(get_split("train").settings)
    assert calls[2]["setting"] == ks[0] and calls[2]["settings"] is None
    n = len(calls)
    repro_protocols.ensure_protocol_agents(opts, "paper")  # finished agents are reused
    assert len(calls) == n
    with pytest.raises(SystemExit, match="unknown protocol"):
        repro_stages.run(repro_options.ReproOptions(out=tmp_path, protocols=("nope",)), ["reward"])


def test_multi_setting_run_resumes(tmp_path: Path) -> None:
    from controllers.ppo.train import train

    cfg = make_train_config("mlp", iterations=2, n_steps=4, settings=[0, 5], seeds=[0, 1],
                            data_regime="pool", env_config=SHORT, checkpoint_every=1)
    train(cfg, tmp_path / "run", progress=False)
    with pytest.raises(ValueError, match="settings"):
        train(make_train_config(cfg, settings=[0, 6]), tmp_path / "run", resume=True,
              progress=False)
    model_dir = train(make_train_config(cfg, iterations=3), tmp_path / "run", resume=True,
                      progress=False)
    assert json.loads((model_dir / "model.json").read_text())["iterations"] == 3
