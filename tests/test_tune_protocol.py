"""The tuning protocol: every env reset a study makes is recorded (the env patched) and
trials are scored on validation trips only, PPO trains on the train split only, and no trip
of the test split is ever driven, by the study or by --final. Tiny sizes: one validation
trip, two PPO iterations of four sections."""

from __future__ import annotations

import json

import pytest
import tuning_support as ts

from toolkit.protocol import get_split
from toolkit.tuning import run_final, tune
from toolkit.tuning.trips import ProtocolError, score_spec


@pytest.fixture
def driven(monkeypatch):
    """Every (setting, trip seed) an env is reset to."""
    return ts.spy_resets(monkeypatch)


def _split_trips(name: str) -> set[tuple[int, int]]:
    sp = get_split(name)
    return {(k, s) for k in sp.settings for s in sp.seeds}


def _never_test(seen) -> None:
    test = get_split("test")
    assert seen
    assert not [t for t in seen if t[0] in test.settings or t[1] in test.seeds]


def test_actn_scores_on_validation_only(tmp_path, driven) -> None:
    r = tune("actn", tmp_path, trials=2, validation=1, seed=0, progress=False)
    trips = {tuple(t) for t in r.settings["validation_trips"]}
    assert len(trips) == 1 and trips <= _split_trips("validation")
    assert set(driven) == trips and len(driven) == 2  # one trip per trial
    _never_test(driven)
    best = json.loads((tmp_path / "best.json").read_text())
    assert best["spec"] == f"actn:{best['params']['level']}"
    # the value is the trip's episode return of that level
    assert best["value"] == pytest.approx(best["returns"][0])


def test_ppo_trains_on_train_and_scores_on_validation(tmp_path, driven) -> None:
    r = tune("ppo-mlp", tmp_path, trials=1, validation=1, seed=0, progress=False,
             options={"iterations": 2, "eval_every": 1, "n_steps": 4},
             space=["batch_size=2,4"], env_config={"route": {"length_m": 800.0}})
    val = {tuple(t) for t in r.settings["validation_trips"]}
    train = _split_trips("train")
    scored = [t for t in driven if t in val]
    trained = [t for t in driven if t not in val]
    assert len(scored) == 2  # one evaluation per stage (iterations 1 and 2)
    assert trained and set(trained) <= train
    _never_test(driven)
    trial = r.study.trials[0]
    assert sorted(trial.intermediate_values) == [1, 2]
    # best.json's training config is the study's, its world included: it retrains as is
    from controllers.ppo.config import make_train_config
    from toolkit.runner import config_id

    best = json.loads((tmp_path / "best.json").read_text())
    cfg = make_train_config(best["train_config"])
    assert config_id(cfg.env_config) == r.settings["env_config_id"]
    rec = run_final(r, progress=False, trips=sorted(val))
    assert rec["spec"].startswith("ppo-mlp:") and (tmp_path / "final.json").is_file()
    assert rec["train_config"]["settings"] == list(get_split("train").settings)
    _never_test(driven)


def test_the_driver_refuses_a_test_trip() -> None:
    test = get_split("test")
    with pytest.raises(ProtocolError, match="not a validation trip"):
        score_spec("actn:3", [(test.settings[0], test.seeds[0])], "paper", None)
