"""Runner: identical tables for identical seeds (serial and parallel), resume, atomic files;
registry: specs and clear refusals; paper_repro scripts run with --quick."""

import json
import os

import numpy as np
import pandas as pd
import pytest

from controllers import episode, registry
from controllers.base import Controller
from toolkit import runner

ENV = {"route": {"length_m": 900.0, "checkpoint_spacing_m": 300.0}}
CTRLS = ["actn:2", "actn:8", "rand"]
METRIC_COLS = [
    "late_rate",
    "woke",
    "rel_max_movement",
    "accumulated_reward",
    "rms_jerk_mps3",
    "iso_awv_mps2",
    "n_sections",
]


def _table(tmp, workers):
    df = runner.run_comparison(
        CTRLS, [0, 1], [0, 1], tmp, env_config=ENV, workers=workers, progress=False
    )
    return df.sort_values(["controller", "setting", "seed"]).reset_index(drop=True)


def test_identical_tables_serial_and_parallel(tmp_path):
    a = _table(tmp_path / "serial", 1)
    b = _table(tmp_path / "parallel", 2)
    pd.testing.assert_frame_equal(
        a[["controller", "setting", "seed", *METRIC_COLS]],
        b[["controller", "setting", "seed", *METRIC_COLS]],
    )
    assert len(a) == 12
    for f in ("results.parquet", "results.csv", "summary.csv", "manifest.json"):
        assert (tmp_path / "serial" / f).is_file()
    man = json.loads((tmp_path / "serial" / "manifest.json").read_text())
    assert man["seeds"] == [0, 1] and "numpy" in man["versions"] and "traffic" in man["env_config"]
    cfg_id = runner.config_id(runner.make_env_config(ENV))
    assert man["config_id"] == cfg_id and man["config_files"] == {}  # no file named
    assert man["trips_dir"] == f"trips/{cfg_id}" and man["records_dir"] == f"records/{cfg_id}"
    assert man["config_id_version"] == man["versions"]["sleepcruise"]
    # one checked trip file per trip, under the config id, holding its own key
    files = sorted((tmp_path / "serial" / "trips" / cfg_id).glob("*.json"))
    assert len(files) == 12
    doc = json.loads(files[0].read_text())
    assert doc["format"] == "sleepcruise-trip" and doc["config_id"] == cfg_id
    assert len(doc["row_sha256"]) == 64 and doc["row"]["seed"] == doc["seed"]
    kept = sorted(p.name for p in (tmp_path / "serial" / "records" / cfg_id).glob("*.meta.json"))
    assert len(kept) == 12  # keep_records=2 covers both seeds


def test_same_trip_for_every_controller(tmp_path):
    df = _table(tmp_path, 1)
    # same (setting, seed) → same route → same ETA whatever the controller
    eta = df.groupby(["setting", "seed"]).route_eta_s.nunique()
    assert (eta == 1).all()


def test_resume_skips_finished_trips(tmp_path, monkeypatch):
    _table(tmp_path, 1)
    trips, episodes = [], []
    real_trip, real_episode = runner.run_trip, episode.run_episode
    # count every trip the runner starts and every episode driven; both still run for real
    monkeypatch.setattr(runner, "run_trip", lambda *a, **k: trips.append(a) or real_trip(*a, **k))
    monkeypatch.setattr(
        episode, "run_episode", lambda *a, **k: episodes.append(a) or real_episode(*a, **k)
    )
    df = runner.run_comparison(
        CTRLS, [0, 1], [0, 1], tmp_path, env_config=ENV, workers=1, progress=False
    )
    assert trips == [] and episodes == []  # no finished trip is driven again
    assert len(df) == 12
    df = runner.run_comparison(
        CTRLS, [0, 1], [0, 1, 2], tmp_path, env_config=ENV, workers=1, progress=False
    )
    assert len(trips) == len(episodes) == 6  # only the new seed's trips
    assert {key.seed for key, *_ in trips} == {2}
    assert len(df) == 18


def test_changed_config_does_not_reuse_old_trips(tmp_path):
    a = runner.run_comparison(["actn:5"], [0], [0], tmp_path, env_config=ENV, workers=1,
                              progress=False)
    other = {**ENV, "reward": {"eps_threshold": 0.6}}
    b = runner.run_comparison(["actn:5"], [0], [0], tmp_path, env_config=other, workers=1,
                              progress=False)
    assert a.late_rate.iloc[0] == b.late_rate.iloc[0]  # same driving
    assert a.accumulated_reward.iloc[0] != b.accumulated_reward.iloc[0]  # re-scored


def test_killed_run_leaves_no_partial_file(tmp_path, monkeypatch):
    real = runner.run_trip
    n = {"k": 0}

    def dying(*a, **k):
        n["k"] += 1
        if n["k"] == 3:
            raise KeyboardInterrupt  # the user kills the run mid-way
        return real(*a, **k)

    monkeypatch.setattr(runner, "run_trip", dying)
    with pytest.raises(KeyboardInterrupt):
        runner.run_comparison(
            CTRLS, [0], [0, 1], tmp_path, env_config=ENV, workers=1, progress=False
        )
    trips = list((tmp_path / "trips").rglob("*.json"))
    assert len(trips) == 2 and all(p.suffix == ".json" for p in trips)
    for p in trips:
        json.loads(p.read_text())  # complete JSON
    assert not (tmp_path / "results.parquet").exists()
    leftovers = [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == []
    monkeypatch.setattr(runner, "run_trip", real)
    df = runner.run_comparison(
        CTRLS, [0], [0, 1], tmp_path, env_config=ENV, workers=1, progress=False
    )
    assert len(df) == 6


def test_registry_specs_and_refusals():
    assert registry.make("actn:8").act(np.zeros((5, 14)), {}) == 8.0
    assert registry.make("actn:level=3").act(np.zeros((5, 14)), {}) == 3.0
    with pytest.raises(ValueError, match="unknown; available"):
        registry.make("nonesuch")
    with pytest.raises(ValueError, match=r"actn level = 12.0: allowed \[0.0, 10.0\]"):
        registry.make("actn:12")
    with pytest.raises(ValueError, match="needs a level"):
        registry.make("actn")
    with pytest.raises(ValueError, match="discrete"):
        registry.make("rand:discrete=maybe")


def test_spec_lists_keep_comma_separated_options():
    assert registry.split_specs("actn:2,mpc-osqp:level=5,horizon=6,rand,L=actn:level=3") == [
        "actn:2", "mpc-osqp:level=5,horizon=6", "rand", "L=actn:level=3"]
    # a colon-free labelled spec after a spec with options starts a new spec; an option whose
    # value names a controller (low_level=mpc-osqp) stays an option
    assert registry.split_specs(
        "TF=ppo-transformer:/runs/tf,Bound-clairvoyant=oracle,ppo-lstm:path=D,low_level=mpc-osqp"
    ) == ["TF=ppo-transformer:/runs/tf", "Bound-clairvoyant=oracle",
          "ppo-lstm:path=D,low_level=mpc-osqp"]


def test_user_controller_registers_without_editing_package(tmp_path):
    class Half(Controller):
        def act(self, observation, info):
            return 5.0

    registry.register("half-test", lambda arg, opts: Half(), "test", overwrite=True)
    row = runner.run_trip(
        runner.TripKey("half-test", None, 0), runner.make_env_config(ENV).model_dump_json()
    )
    assert row["mean_level"] == 5.0


def test_random_baseline_is_seeded():
    a, b = registry.make("rand"), registry.make("rand")
    a.reset(seed=4)
    b.reset(seed=4)
    assert [a.act(None, {}) for _ in range(10)] == [b.act(None, {}) for _ in range(10)]


@pytest.fixture(scope="module")
def repro_out(tmp_path_factory):
    return tmp_path_factory.mktemp("repro")


@pytest.mark.parametrize(
    "script",
    [
        "fig4_cloud",
        "fig5_late_rate",
        "fig6_wakeup_rate",
        "fig_reward",
        "fig_route",
        "fig_timeseries",
    ],
)
def test_paper_repro_scripts_quick(script, repro_out):
    import importlib

    mod = importlib.import_module(f"paper_repro.{script}")
    paths = mod.main(["--quick", "--out", str(repro_out), "--workers", "2"])
    assert paths and all(os.path.getsize(p) > 1000 for p in paths)


def test_run_all_prints_claims(repro_out, capsys):
    from paper_repro.run_all import main

    main(["--quick", "--out", str(repro_out)], figures=["fig5"])
    out = capsys.readouterr().out
    assert "Actn8 wakes the infant most" in out and "wake-up rate [95% CI]" in out


def test_results_are_readable_by_others(tmp_path):
    """Atomic writes must not leave mkstemp's private 0600 mode on results and figures."""
    from envs.io import default_file_mode

    runner.run_comparison(["actn:2"], [0], [0], tmp_path, env_config=ENV, workers=1,
                          progress=False)
    for name in ("results.parquet", "results.csv", "manifest.json"):
        assert (tmp_path / name).stat().st_mode & 0o777 == default_file_mode()
