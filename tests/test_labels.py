"""Training-seed labels and pooling (analysis.labels)."""

from __future__ import annotations

import pandas as pd
import pytest

from analysis.labels import (
    SEED_TAG,
    TRAINING_SEED,
    pool_training_seeds,
    seed_label,
    seed_of_label,
    training_seeds,
)


def test_seed_label_round_trip() -> None:
    assert SEED_TAG == ".seed"
    assert seed_label("LSTM", 0) == "LSTM" and seed_label("LSTM-gen", 2) == "LSTM-gen.seed2"
    for label in ("LSTM", "TF-gen", "mpc-osqp:level=5", "BestFixed3"):
        for k in (0, 1, 7):
            assert seed_of_label(seed_label(label, k)) == (label, k)
    assert seed_of_label(".seed3") == (".seed3", 0)  # no agent label before the tag
    assert seed_of_label("x.seedy") == ("x.seedy", 0)
    with pytest.raises(ValueError, match="seed must be an integer >= 0, got -1"):
        seed_label("LSTM", -1)
    with pytest.raises(ValueError, match=r"got 1\.5"):
        seed_label("LSTM", 1.5)  # type: ignore[arg-type]


def _rows() -> pd.DataFrame:
    labels = ["LSTM", "LSTM.seed1", "LSTM.seed2", "actn:2", "TF-gen.seed1"]
    return pd.DataFrame([{"controller": c, "setting": 0, "seed": s, "late_rate": 0.1 * i}
                         for i, c in enumerate(labels) for s in (0, 1)])


def test_pool_training_seeds() -> None:
    raw = _rows()
    out = pool_training_seeds(raw)
    assert list(out.columns) == ["controller", TRAINING_SEED, "setting", "seed", "late_rate"]
    assert list(out.controller) == ["LSTM"] * 6 + ["actn:2"] * 2 + ["TF-gen"] * 2
    assert list(out[TRAINING_SEED]) == [0, 0, 1, 1, 2, 2, 0, 0, 1, 1]
    assert out[TRAINING_SEED].dtype == "int64"
    assert list(raw.controller)[2] == "LSTM.seed1"  # the input is not changed
    pd.testing.assert_frame_equal(pool_training_seeds(out), out)  # idempotent
    assert training_seeds(out[out.controller == "LSTM"]) == 3
    assert training_seeds(out[out.controller == "actn:2"]) == 1 == training_seeds(raw)


def test_pool_training_seeds_bad_input() -> None:
    with pytest.raises(ValueError, match="lacks column 'controller'"):
        pool_training_seeds(pd.DataFrame({"x": [1]}))
    extra = pd.DataFrame([{"controller": "LSTM.seed01", "setting": 0, "seed": 1,
                           "late_rate": 0.0}])
    dup = pd.concat([_rows(), extra], ignore_index=True)
    with pytest.raises(ValueError, match=r"controller 'LSTM' with training seed 1 drove the "
                                         r"same trip \(setting=0, seed=1\); their labels: "
                                         r"\['LSTM.seed01', 'LSTM.seed1'\]"):
        pool_training_seeds(dup)
    clash = _rows().assign(training_seed=5)
    with pytest.raises(ValueError, match="row labelled 'LSTM.seed1' has training_seed 5, "
                                         "its label says 1"):
        pool_training_seeds(clash)
    with pytest.raises(ValueError, match=r"training_seed must be an integer >= 0, got -2"):
        pool_training_seeds(_rows().assign(training_seed=-2))
    with pytest.raises(ValueError, match=r"training_seed must be an integer >= 0, got 'a'"):
        pool_training_seeds(_rows().assign(training_seed="a"))
