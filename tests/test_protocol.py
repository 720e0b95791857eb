"""The evaluation protocol: disjoint, stratified, deterministic splits; the tuned fixed level."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from toolkit import protocol
from toolkit.protocol import get_split, setting_stratum, split_names, tune_fixed_level


def test_splits_are_disjoint_in_settings_and_seeds() -> None:
    splits = [get_split(n) for n in split_names()]
    for i, a in enumerate(splits):
        for b in splits[i + 1:]:
            assert not set(a.settings) & set(b.settings), (a.name, b.name)
            assert not set(a.seeds) & set(b.seeds), (a.name, b.name)
    assert min(get_split("test").seeds) >= 1000
    assert [len(s.settings) for s in splits] == [10, 5, 10]
    assert protocol.TRAIN_SETTING in get_split("train").settings


def test_splits_are_stratified() -> None:
    family = [setting_stratum(i) for i in range(protocol.FAMILY_SIZE)]
    classes, bands = {c for c, _ in family}, {b for _, b in family}
    assert len(classes) >= 2 and len(bands) == 3
    for name in split_names():
        strata = [setting_stratum(i) for i in get_split(name).settings]
        assert {c for c, _ in strata} == classes, name
        assert {b for _, b in strata} == bands, name
        assert all(0 <= i < protocol.FAMILY_SIZE for i in get_split(name).settings)


def test_splits_are_deterministic() -> None:
    before = {n: get_split(n) for n in split_names()}
    protocol._splits.cache_clear()
    assert {n: get_split(n) for n in split_names()} == before
    code = ("from toolkit.protocol import get_split; "
            "print([get_split(n).settings for n in ('train','validation','test')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == str([before[n].settings for n in ("train", "validation", "test")])
    with pytest.raises(ValueError, match="unknown"):
        get_split("dev")


def test_tuned_fixed_level_maximises_mean_reward(tmp_path: Path) -> None:
    train = get_split("train")
    level, table = tune_fixed_level(
        train, tmp_path, env_config={"route": {"length_m": 600.0}},
        settings=train.settings[:2], seeds=train.seeds[:2], levels=(0, 4, 8), progress=False)
    assert list(table["level"]) == [0, 4, 8] and (table["n_trips"] == 4).all()
    assert level == int(table.loc[table["reward_mean"].idxmax(), "level"])
    assert table.set_index("level").loc[level, "reward_mean"] == table["reward_mean"].max()
    assert protocol.best_fixed_spec(level) == f"BestFixed{level}=actn:{level}"
    from controllers.registry import split_label

    assert split_label(protocol.best_fixed_spec(level)) == (f"BestFixed{level}", f"actn:{level}")


def test_repro_runs_on_held_out_trips_with_the_tuned_baseline(monkeypatch, tmp_path: Path) -> None:
    from controllers import registry
    from toolkit.repro import lineup as repro_lineup
    from toolkit.repro import options as repro_options

    test, train = get_split("test"), get_split("train")
    for quick in (True, False):
        scaled = repro_options.scale(quick)
        assert set(scaled["settings"]) <= set(test.settings)
        assert set(scaled["seeds"]) <= set(test.seeds)
        assert set(scaled["tune"].settings) <= set(train.settings)
    full = repro_options.scale(False)
    assert len(full["settings"]) * len(full["seeds"]) >= 100
    monkeypatch.setattr(registry, "available", lambda: {})
    specs = repro_lineup.controllers([], tmp_path, quick=True, best_fixed="BestFixed4=actn:4")
    assert specs == ["actn:2", "actn:8", "rand", "BestFixed4=actn:4"]


def test_episode_return_stops_at_the_first_wake_up() -> None:
    import pandas as pd

    from analysis.metrics import episode_return

    sec = pd.DataFrame({"reward": [0.1, 0.2, 0.3, 0.4], "woke": [False, True, False, True]})
    assert episode_return(sec) == pytest.approx(0.3)
    assert episode_return(sec.assign(woke=False)) == pytest.approx(1.0)


def test_cli_splits_and_evaluate_split(tmp_path: Path) -> None:
    import json

    from typer.testing import CliRunner

    from toolkit.cli import app

    r = CliRunner().invoke(app, ["splits"])
    assert r.exit_code == 0 and all(n in r.output for n in split_names())
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({"route": {"length_m": 600.0}}))
    r = CliRunner().invoke(app, ["evaluate", "--split", "validation", "--controllers", "actn:2",
                                 "--out", str(tmp_path / "ev"), "--config", str(cfg),
                                 "--workers", "1"])
    assert r.exit_code == 0, r.output
    import pandas as pd

    df = pd.read_parquet(tmp_path / "ev" / "results.parquet")
    val = get_split("validation")
    assert set(df["setting"]) == set(val.settings) and set(df["seed"]) == set(val.seeds)
    r = CliRunner().invoke(app, ["evaluate", "--split", "dev"])
    assert r.exit_code == 2 and "unknown" in r.output


def test_cli_split_excludes_settings() -> None:
    from typer.testing import CliRunner

    from toolkit.cli import app

    r = CliRunner().invoke(app, ["evaluate", "--split", "test", "--seeds", "0-1"])
    assert r.exit_code == 2 and "alternative" in r.output


def test_repro_best_fixed_spec_writes_the_tuning_table(monkeypatch, tmp_path: Path) -> None:
    import pandas as pd

    from toolkit.repro import lineup as repro_lineup
    from toolkit.repro import options as repro_options

    seen = {}

    def fake_tune(split, out_dir, **kw):
        seen.update(split=split, out_dir=out_dir, **kw)
        return 3, pd.DataFrame({"level": [3], "reward_mean": [1.0]})

    monkeypatch.setattr(protocol, "tune_fixed_level", fake_tune)
    opts = repro_options.ReproOptions(out=tmp_path, quick=True, workers=1)
    assert repro_lineup.best_fixed_spec(opts) == "BestFixed3=actn:3"
    assert seen["split"].n_trips == 4 and seen["out_dir"] == tmp_path / "quick" / "tune_fixed"
    assert seen["env_config"] == repro_options.scale(True)["env"]
    assert (tmp_path / "quick" / "tune_fixed.csv").is_file()
