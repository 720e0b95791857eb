"""The runner never mixes or reuses the wrong results: trips keyed by a hash of the full
controller spec and by a config id that covers the files the config names; records keyed
like trips; repeated controllers refused; one run per output folder (a lock); temporary
files swept; a damaged trip file re-run; a snapshot restores its own trip."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from controllers import registry
from controllers.baselines import FixedLevel
from envs.config import ConfigError, make_env_config
from envs.gym.env import SleepCruiseEnv
from envs.maps.mapfile import save_map, save_route
from envs.maps.planner import build_route
from envs.maps.town07 import generate_town07_map
from toolkit import runner

ENV = {"route": {"length_m": 600.0, "checkpoint_spacing_m": 300.0}}  # two sections
METRICS = ["late_rate", "woke", "rel_max_movement", "accumulated_reward", "route_eta_s"]


def _run(ctrls, out, env=ENV, seeds=(0,), settings=(0,), **kw):
    kw.setdefault("workers", 1)
    kw.setdefault("progress", False)
    return runner.run_comparison(list(ctrls), list(settings), list(seeds), out, env_config=env,
                                 **kw)


@pytest.fixture
def count_trips(monkeypatch):
    """Keys of the trips the runner drives (they still run for real)."""
    started = []
    real = runner.run_trip

    def counting(key, *a, **k):
        started.append(key)
        return real(key, *a, **k)

    monkeypatch.setattr(runner, "run_trip", counting)
    return started


# -- trip keys ----------------------------------------------------------------------------
def test_specs_with_one_readable_slug_get_their_own_trips(tmp_path):
    """``argtest:ppoA/x`` and ``argtest:ppoA_x`` slugged alike before: every row showed B."""
    levels = {"ppoA/x": 2.0, "ppoA_x": 8.0}
    registry.register("argtest", lambda arg, opts: FixedLevel(levels[arg]), "test",
                      overwrite=True)
    a, b = runner.TripKey("argtest:ppoA/x", 0, 0), runner.TripKey("argtest:ppoA_x", 0, 0)
    assert a.slug != b.slug and a.slug.startswith("argtest_ppoA_x-")  # readable prefix kept
    assert "." not in runner.TripKey("actn:2.5", 0, 0).slug  # records append suffixes
    df = _run(["argtest:ppoA/x", "argtest:ppoA_x"], tmp_path)
    assert dict(zip(df.spec, df.mean_level, strict=True)) == {
        "argtest:ppoA/x": 2.0, "argtest:ppoA_x": 8.0}
    assert len(list((tmp_path / "trips").rglob("*.json"))) == 2


# -- config ids cover the files a config names ---------------------------------------------
def _route_file(path, seed):
    _, route = build_route(make_env_config(ENV), seed)
    save_route(route, path)


def test_edited_route_file_reruns_trips_and_restoring_it_reuses_them(tmp_path, count_trips):
    route = tmp_path / "route.json"
    _route_file(route, 1)
    env = {**ENV, "route": {**ENV["route"], "path": str(route)}}
    first = _run(["actn:5"], tmp_path / "out", env)
    id1 = runner.config_id(make_env_config(env))
    _route_file(route, 2)  # same path, same config text, another route
    id2 = runner.config_id(make_env_config(env))
    assert id2 != id1
    second = _run(["actn:5"], tmp_path / "out", env)
    assert len(count_trips) == 2  # re-run, not reused
    assert second.route_eta_s.iloc[0] != first.route_eta_s.iloc[0]
    fresh = _run(["actn:5"], tmp_path / "fresh", env)  # the edited file, from scratch
    pd.testing.assert_frame_equal(second[METRICS], fresh[METRICS])
    _route_file(route, 1)  # back to the first contents: its trips are reused
    again = _run(["actn:5"], tmp_path / "out", env)
    assert len(count_trips) == 3
    pd.testing.assert_frame_equal(again[METRICS], first[METRICS])
    man = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert man["config_id"] == id1 and man["trips_dir"] == f"trips/{id1}"
    assert man["config_files"]["route.path"]["path"] == str(route)
    assert len(man["config_files"]["route.path"]["sha256"]) == 64
    assert {"env_config", "controllers", "seeds", "versions"} <= set(man)  # existing keys


def test_edited_map_file_reruns_trips(tmp_path, count_trips):
    path = tmp_path / "map.json"
    save_map(generate_town07_map(7), path)
    env = {**ENV, "map": {"kind": "file", "path": str(path)}}
    first = _run(["actn:5"], tmp_path / "out", env)
    save_map(generate_town07_map(8), path)
    second = _run(["actn:5"], tmp_path / "out", env)
    assert len(count_trips) == 2
    assert second.route_eta_s.iloc[0] != first.route_eta_s.iloc[0]


def test_config_id_covers_profile_file_version_and_refuses_missing_files(tmp_path, monkeypatch):
    from envs.vehicle.profiles import INTENDED

    path = tmp_path / "gentle.json"
    path.write_text(INTENDED.model_copy(update={"name": "gentle"}).model_dump_json())
    cfg = make_env_config({"autopilot": {"profile": str(path)}})
    before = runner.config_id(cfg)
    assert runner.config_id(cfg.model_dump_json()) == before  # JSON or model: one id
    path.write_text(INTENDED.model_copy(
        update={"name": "gentle", "speed_factor": (0.9, 1.0)}).model_dump_json())
    assert runner.config_id(cfg) != before
    plain = runner.config_id(make_env_config(ENV))
    monkeypatch.setattr(runner, "_package_version", lambda: "99.0")
    assert runner.config_id(make_env_config(ENV)) != plain
    gone = make_env_config({"route": {"path": str(tmp_path / "nope.json")}})
    with pytest.raises(ConfigError, match=r"route.path = .*nope.json.*does not exist"):
        runner.config_id(gone)


def test_run_trip_refuses_a_file_changed_during_the_run(tmp_path):
    route = tmp_path / "route.json"
    _route_file(route, 1)
    cfg = make_env_config({**ENV, "route": {**ENV["route"], "path": str(route)}})
    cfg_id = runner.config_id(cfg)
    _route_file(route, 2)
    with pytest.raises(RuntimeError, match="changed during the run"):
        runner.run_trip(runner.TripKey("actn:5", 0, 0), cfg.model_dump_json(),
                        expected_config_id=cfg_id)


# -- records keyed by config -------------------------------------------------------------
def test_records_match_their_config_after_switching_back(tmp_path):
    other = {**ENV, "reward": {"eps_threshold": 0.6}}
    key = runner.TripKey("actn:5", 0, 0)
    _run(["actn:5"], tmp_path, ENV, keep_records=1)
    id_a = json.loads((tmp_path / "manifest.json").read_text())["config_id"]
    _run(["actn:5"], tmp_path, other, keep_records=1)
    id_b = json.loads((tmp_path / "manifest.json").read_text())["config_id"]
    df = _run(["actn:5"], tmp_path, ENV, keep_records=1)  # back: trips and records reused
    rec = runner.load_record(tmp_path, key)  # the folder's last run: config A
    assert rec.meta["config"]["reward"]["eps_threshold"] == 0.3
    assert runner.load_record(tmp_path, key, id_b).meta["config"]["reward"]["eps_threshold"] == 0.6
    assert runner.record_stem(tmp_path, key) == tmp_path / "records" / id_a / key.slug
    assert rec.sections.reward.sum() == pytest.approx(df.accumulated_reward.iloc[0])


# -- repeated controllers ------------------------------------------------------------------
@pytest.mark.parametrize(
    ("ctrls", "match"),
    [
        (["A=actn:2", "A=actn:8"], r"label 'A' is given twice \('A=actn:2' and 'A=actn:8'\)"),
        (["actn:2", "actn:2"], r"spec 'actn:2' is given twice"),
        (["X=actn:2", "Y=actn:2"], r"spec 'actn:2' is given twice \('X=actn:2' and 'Y=actn:2'\)"),
        (["mpc-osqp:level=5,horizon=6", "mpc-osqp:horizon=6,level=5"], "is given twice"),
    ],
)
def test_repeated_controllers_refused_before_any_work(tmp_path, count_trips, ctrls, match):
    with pytest.raises(ValueError, match=match):
        _run(ctrls, tmp_path / "out")
    assert count_trips == [] and not (tmp_path / "out").exists()


def test_repeated_seeds_refused(tmp_path):
    with pytest.raises(ValueError, match="seeds: 3 is given twice"):
        _run(["actn:2"], tmp_path, seeds=(3, 3))


# -- one run per output folder ----------------------------------------------------------
def test_held_lock_refuses_a_second_run_naming_folder_and_pid(tmp_path, count_trips):
    with runner.output_lock(tmp_path):
        with pytest.raises(runner.OutputFolderBusy) as err:
            _run(["actn:2"], tmp_path)
        msg = str(err.value)
        assert str(tmp_path) in msg and f"pid {os.getpid()}" in msg
    assert count_trips == []
    assert len(_run(["actn:2"], tmp_path)) == 1  # released: the folder is free again


_HOLDER = textwrap.dedent("""
    import sys, time
    from toolkit.runner import output_lock
    from pathlib import Path
    with output_lock(Path(sys.argv[1])):
        print("locked", flush=True)
        time.sleep(120)
""")


def test_second_process_refused_and_a_killed_holder_leaves_no_lock(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(tmp_path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        busy = rf"{tmp_path}' is in use by another run \(pid {proc.pid} "
        with pytest.raises(runner.OutputFolderBusy, match=busy):
            _run(["actn:2"], tmp_path)
    finally:
        proc.kill()  # SIGKILL: no clean-up runs in the holder
        proc.wait()
    assert len(_run(["actn:2"], tmp_path)) == 1  # the dead holder's lock is gone


# -- damaged and temporary files ---------------------------------------------------------
def test_damaged_trip_files_are_named_and_rerun(tmp_path, count_trips):
    first = _run(["actn:2", "actn:8"], tmp_path, seeds=(0, 1))
    cfg_id = json.loads((tmp_path / "manifest.json").read_text())["config_id"]
    trips = tmp_path / "trips" / cfg_id
    p_cut = trips / f"{runner.TripKey('actn:2', 0, 0).slug}.json"
    p_empty = trips / f"{runner.TripKey('actn:2', 0, 1).slug}.json"
    p_other = trips / f"{runner.TripKey('actn:8', 0, 0).slug}.json"
    text = p_cut.read_text()
    p_cut.write_text(text[: len(text) // 2])  # truncated
    p_empty.write_text("")
    p_other.write_text(text)  # another trip's (complete) file
    stale = [trips / ".x.abcd1234.tmp.json", tmp_path / "records" / cfg_id / ".y.k2_x9qzz.tmp.npz",
             tmp_path / ".results.zz1234ab.tmp.csv"]
    for p in stale:
        p.write_text("half")
    count_trips.clear()
    with pytest.warns(runner.TripFileWarning) as caught:
        again = _run(["actn:2", "actn:8"], tmp_path, seeds=(0, 1))
    msgs = [str(w.message) for w in caught]
    assert any(p_cut.name in m and "not valid JSON" in m for m in msgs)
    assert any(p_empty.name in m and "empty file" in m for m in msgs)
    assert any(p_other.name in m and "holds trip" in m for m in msgs)
    assert any("removed 3 temporary file(s)" in m for m in msgs)
    assert sorted((k.controller, k.seed) for k in count_trips) == [
        ("actn:2", 0), ("actn:2", 1), ("actn:8", 0)]
    assert not any(p.exists() for p in stale) and (tmp_path / runner.LOCK_NAME).exists()
    pd.testing.assert_frame_equal(again[METRICS], first[METRICS])


def test_tampered_row_fails_its_checksum(tmp_path, count_trips):
    _run(["actn:2"], tmp_path)
    (path,) = (tmp_path / "trips").rglob("*.json")
    doc = json.loads(path.read_text())
    doc["row"]["late_rate"] = 0.0
    path.write_text(json.dumps(doc))
    with pytest.warns(runner.TripFileWarning, match="checksum"):
        _run(["actn:2"], tmp_path)
    assert len(count_trips) == 2


def test_interrupted_run_with_file_config_resumes_its_trips(tmp_path, monkeypatch):
    route = tmp_path / "route.json"
    _route_file(route, 1)
    env = {**ENV, "route": {**ENV["route"], "path": str(route)}}
    real, started = runner.run_trip, []

    def dying(key, *a, **k):
        started.append(key)
        if len(started) == 2:
            raise KeyboardInterrupt
        return real(key, *a, **k)

    monkeypatch.setattr(runner, "run_trip", dying)
    with pytest.raises(KeyboardInterrupt):
        _run(["actn:2"], tmp_path / "out", env, seeds=(0, 1, 2))
    started.clear()
    monkeypatch.setattr(runner, "run_trip", lambda key, *a, **k: started.append(key)
                        or real(key, *a, **k))
    df = _run(["actn:2"], tmp_path / "out", env, seeds=(0, 1, 2))
    assert [k.seed for k in started] == [1, 2] and len(df) == 3  # seed 0 reused


# -- snapshots restore their own trip ----------------------------------------------------
def test_restore_after_reset_to_another_seed_restores_its_own_trip():
    env = SleepCruiseEnv({"route": {"length_m": 900.0, "checkpoint_spacing_m": 300.0}},
                         record_ticks=True)
    env.reset(seed=5)
    env.step([1.0])
    snap = env.snapshot()
    branch = [env.step([3.0])[:2] for _ in range(2)]
    rec = env.trip_record()
    env.reset(seed=9)  # another trip: another route and traffic
    env.step([7.0])
    assert env.scenario.trip_seed == 9
    env.restore(snap)
    assert env.scenario.trip_seed == 5 and env.backend.scenario is env.scenario
    again = [env.step([3.0])[:2] for _ in range(2)]
    for (o1, r1), (o2, r2) in zip(branch, again, strict=True):
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2
    rec2 = env.trip_record()
    assert rec2.meta["trip_seed"] == 5
    pd.testing.assert_frame_equal(rec.sections.drop(columns="decision_time_s"),
                                  rec2.sections.drop(columns="decision_time_s"))
    np.testing.assert_array_equal(rec.ticks["speed_mps"], rec2.ticks["speed_mps"])


def test_restore_into_a_fresh_env_and_refusals():
    import pickle

    cfg = {"route": {"length_m": 600.0, "checkpoint_spacing_m": 300.0}}
    env = SleepCruiseEnv(cfg)
    env.reset(seed=3)
    snap = env.snapshot()
    want = env.step([4.0])[:2]
    fresh = SleepCruiseEnv(cfg)  # never reset
    fresh.restore(pickle.loads(pickle.dumps(snap)))
    got = fresh.step([4.0])[:2]
    np.testing.assert_array_equal(want[0], got[0])
    assert want[1] == got[1]
    with pytest.raises(ValueError, match="another configuration"):
        SleepCruiseEnv({**cfg, "reward": {"eps_threshold": 0.5}}).restore(snap)
    with pytest.raises(ValueError, match="expected the dict"):
        env.restore({"backend": snap["backend"]})


def test_backend_that_cannot_restore_its_trip_is_refused():
    from envs.sim.numba_backend import NumbaBackend

    class StateOnly(NumbaBackend):  # restores the state, not the trip (the old behaviour)
        def restore(self, snapshot):
            self.state = snapshot.state

    cfg = make_env_config({"route": {"length_m": 600.0, "checkpoint_spacing_m": 300.0}})
    env = SleepCruiseEnv(cfg, backend=StateOnly(cfg))
    env.reset(seed=5)
    snap = env.snapshot()
    env.restore(snap)  # same trip: fine
    env.reset(seed=9)
    with pytest.raises(ValueError, match="did not bring back the snapshot's trip"):
        env.restore(snap)
    with pytest.raises(RuntimeError, match="call reset"):
        env.step([3.0])
