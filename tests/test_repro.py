"""toolkit.repro orchestration without simulating or training: options, Fig. 3 wiring (with a
stand-in trainer), trip sampling, refusals; the paper_repro scripts stay thin."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from controllers.ppo.config import make_train_config
from toolkit.repro import fig3 as repro_fig3
from toolkit.repro import figures as repro_figures
from toolkit.repro import lineup as repro_lineup
from toolkit.repro import options as repro_options
from toolkit.repro import results as repro_results
from toolkit.repro import stages as repro_stages
from toolkit.repro import training as repro_training

ROOT = Path(__file__).resolve().parents[1]


def test_options_and_scale(tmp_path: Path) -> None:
    o = repro_options.ReproOptions(out=tmp_path, quick=True)
    assert o.results_dir == tmp_path / "quick"
    assert o.figure_stem("x") == tmp_path / "quick" / "figures" / "x"
    assert (tmp_path / "quick" / "figures").is_dir()
    assert repro_options.ReproOptions(out=tmp_path).results_dir == tmp_path / "full"
    assert repro_options.scale(True)["cloud_trips"] == 6
    assert len(repro_options.scale(False)["seeds"]) == 10
    # CARLA's Town07 by default, as the paper drove; the generated maps on request
    assert repro_options.scale(False)["env"] == {"map": {"kind": "carla-town07"}}
    assert repro_options.scale(True, "town07")["env"] == {"map": {"kind": "town07"},
                                                  "route": {"length_m": 1500.0}}
    with pytest.raises(ValueError, match="map = 'town08'"):
        repro_options.ReproOptions(map_kind="town08")
    assert repro_options.Fig3Options(quick=True).resolved() == (2, 30, 5)
    assert repro_options.Fig3Options().resolved() == (3, 2000, 100)
    assert repro_options.Fig3Options(iterations=40, window=3).resolved() == (3, 40, 3)
    with pytest.raises(ValueError, match="must be >= 1"):
        repro_options.Fig3Options(seeds=0).resolved()


def test_sampled_trips_are_the_same_for_every_controller() -> None:
    df = pd.DataFrame([{"controller": c, "setting": s, "seed": k}
                       for c in ("a", "b") for s in (0, 1) for k in range(5)])
    out = repro_results.sampled_trips(df, 4)
    keys = {c: set(map(tuple, g[["setting", "seed"]].to_numpy())) for c, g in
            out.groupby("controller")}
    assert len(keys["a"]) == 4 and keys["a"] == keys["b"]


def test_run_refuses_unknown_figures(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="unknown figure"):
        repro_stages.run(repro_options.ReproOptions(out=tmp_path), ["fig7"])


def test_fig3_trains_judges_and_draws(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []

    def fake_train(config, run, *, resume, progress):
        iterations, seed = config.iterations, config.seed
        calls.append((config.policy, seed, config))
        run = Path(run)
        (run / "model").mkdir(parents=True)
        (run / "model" / "model.json").write_text(json.dumps({"iterations": iterations}))
        it = np.arange(1, iterations + 1)
        reward = np.r_[np.zeros(10), np.ones(iterations - 10)] * (1 + seed)
        pd.DataFrame({"iteration": it, "ep_reward_mean": reward}).to_csv(
            run / "rewards.csv", index=False)

    fake = SimpleNamespace(train=fake_train, make_train_config=make_train_config,
                           MODEL_DIR="model", MODEL_JSON="model.json",
                           REWARDS_CSV="rewards.csv", TRAIN_JSON="train.json")
    monkeypatch.setattr(repro_training, "ppo_train", lambda: fake)
    opts = repro_options.Fig3Options(out=tmp_path, quick=True, iterations=40, window=1)
    res = repro_fig3.fig3(opts)
    assert [(p, s) for p, s, _ in calls] == [("lstm", 0), ("lstm", 1),
                                             ("transformer", 0), ("transformer", 1)]
    cfg = calls[0][2]
    assert cfg.env_config.route.length_m == 1500.0 and cfg.setting == 0
    assert cfg.data_regime == "pool" and cfg.n_steps == 20 and cfg.checkpoint_every == 4
    assert res["policies"]["lstm"]["convergence_iteration_mean_curve"] == 11
    assert res["policies"]["lstm"]["within_paper_claim"] is True
    assert json.loads((tmp_path / "fig3_convergence.json").read_text()) == res
    assert all(Path(p).stat().st_size > 1000 for p in res["figures"])
    # finished runs are reused, not retrained; without --reuse an existing run is refused
    calls.clear()
    repro_fig3.fig3(repro_options.Fig3Options(out=tmp_path, quick=True, iterations=40, reuse=True))
    assert calls == []
    with pytest.raises(SystemExit, match="--reuse"):
        repro_fig3.fig3(opts)
    # the comparison picks up the seed-0 agents
    from controllers import registry

    monkeypatch.setattr(registry, "available", lambda: {})
    specs = repro_lineup.controllers([], tmp_path, quick=True)
    assert specs == ["actn:2", "actn:8", "rand",
                     f"LSTM=ppo-lstm:{tmp_path / 'fig3_runs' / 'lstm' / 'seed0'}",
                     f"TF=ppo-transformer:{tmp_path / 'fig3_runs' / 'transformer' / 'seed0'}"]


def test_training_is_called_from_one_place_only() -> None:
    """PPO training (``controllers.ppo.train``) is called only by toolkit/repro/training.py
    here (and by the `train` command and the tuner's PPO families)."""
    import re

    allowed = {"toolkit/repro/training.py", "toolkit/cli/train.py", "toolkit/tuning/ppo.py"}
    hits = []
    for pkg in ("toolkit", "paper_repro", "analysis"):
        for path in (ROOT / pkg).rglob("*.py"):
            name = path.relative_to(ROOT).as_posix()
            if re.search(r"ppo\.train\b", path.read_text()) and name not in allowed:
                hits.append(name)
    assert not hits


@pytest.mark.parametrize("script", ["fig3_convergence", "fig4_cloud", "run_all"])
def test_scripts_help(script: str) -> None:
    r = subprocess.run([sys.executable, str(ROOT / "paper_repro" / f"{script}.py"), "--help"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and "--quick" in r.stdout


def test_each_stage_does_only_its_work(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    """reward/route/fig3 alone run no evaluation and return only what they wrote; a results
    stage builds the table once per run and prints the claims."""
    built = []

    def no_eval(opts):
        raise AssertionError("evaluation ran")

    monkeypatch.setattr(repro_results, "_build_results", no_eval)
    opts = repro_options.ReproOptions(out=tmp_path, quick=True, protocols=())
    paths = repro_stages.run(opts, ["reward", "route"])
    assert sorted(p.name for p in paths) == ["fig_reward.pdf", "fig_reward.png",
                                             "fig_route.pdf", "fig_route.png", "timing.json"]
    assert all(p.is_file() for p in paths)
    assert "Actn8" not in capsys.readouterr().out  # no claims printed

    fig3_files = [tmp_path / "quick" / "fig3_convergence.png"]
    monkeypatch.setattr(repro_fig3, "fig3", lambda o: {"figures": [str(f) for f in fig3_files]})
    timing = tmp_path / "quick" / "timing.json"
    assert repro_stages.run(opts, ["fig3"]) == [
        *fig3_files, tmp_path / "quick" / "fig3_convergence.json", timing]

    table = pd.DataFrame({"controller": ["actn:2"], "setting": [0], "seed": [0]})

    def build(o):
        built.append(o)
        return table

    monkeypatch.setattr(repro_results, "_build_results", build)
    monkeypatch.setattr(repro_stages, "print_claims", lambda df: print("CLAIMS", len(df)))
    monkeypatch.setattr(repro_figures, "fig5", lambda o: [
        repro_results.ensure_results(o) is table and tmp_path / "f5.png"])
    monkeypatch.setattr(repro_stages, "FIGURES",
                        {**repro_stages.FIGURES, "fig5": repro_figures.fig5})
    assert repro_stages.run(opts, ["fig5", "claims"]) == [tmp_path / "f5.png", timing]
    assert len(built) == 1 and "CLAIMS 1" in capsys.readouterr().out


def test_run_writes_where_its_time_went(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    """timing.json: the total, the evaluation apart from the stage that triggered it, and
    each controller's summed trip seconds, largest first."""
    import json
    import time

    table = pd.DataFrame({"controller": ["a", "b", "a"], "setting": [0, 0, 1],
                          "seed": [0, 0, 0], "wall_s": [1.0, 5.0, 2.0]})

    def build(o):
        time.sleep(0.2)
        return table

    monkeypatch.setattr(repro_results, "_build_results", build)
    monkeypatch.setattr(repro_stages, "print_claims", lambda df: None)
    monkeypatch.setattr(repro_figures, "fig5", lambda o: [
        repro_results.ensure_results(o) is table and tmp_path / "f5.png"])
    monkeypatch.setattr(repro_stages, "FIGURES",
                        {**repro_stages.FIGURES, "fig5": repro_figures.fig5})
    opts = repro_options.ReproOptions(out=tmp_path, quick=True, protocols=())
    repro_stages.run(opts, ["fig5"])
    info = json.loads((tmp_path / "quick" / "timing.json").read_text())
    assert info["parts_wall_s"]["evaluation"] >= 0.2
    assert info["parts_wall_s"]["fig5"] < 0.2  # the evaluation is not counted twice
    assert info["total_wall_s"] >= info["parts_wall_s"]["evaluation"]
    assert list(info["trip_seconds_per_controller"].items()) == [("b", 5.0), ("a", 3.0)]
    assert "wall time" in capsys.readouterr().out


def test_a_resumed_run_adds_a_sitting_and_a_killed_one_counts_its_finished_parts(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """timing.json over sittings: a sitting killed in its second stage leaves its training
    and first stage (a checkpoint); the sitting that resumes adds its own, and the totals are
    the sums over both."""
    import time

    def slow_stage(o):
        time.sleep(0.2)
        return []

    def killed(o):
        raise KeyboardInterrupt

    opts = repro_options.ReproOptions(out=tmp_path, quick=True, protocols=())
    monkeypatch.setattr(repro_stages, "FIGURES", {"reward": slow_stage, "route": killed})
    with pytest.raises(KeyboardInterrupt):
        repro_stages.run(opts, ["reward", "route"])
    timing = tmp_path / "quick" / "timing.json"
    first = json.loads(timing.read_text())
    assert [s["finished"] for s in first["sittings"]] == [False]
    assert first["parts_wall_s"]["reward"] >= 0.2 and "route" not in first["parts_wall_s"]

    monkeypatch.setattr(repro_stages, "FIGURES", {"reward": slow_stage, "route": slow_stage})
    repro_stages.run(opts, ["reward", "route"])
    info = json.loads(timing.read_text())
    assert [s["finished"] for s in info["sittings"]] == [False, True]
    assert info["parts_wall_s"]["reward"] == pytest.approx(
        sum(s["parts_wall_s"]["reward"] for s in info["sittings"]))
    assert info["parts_wall_s"]["reward"] >= 0.4 and info["parts_wall_s"]["route"] >= 0.2
    assert info["total_wall_s"] == pytest.approx(sum(s["wall_s"] for s in info["sittings"]))


def test_check_request_refuses_before_work() -> None:
    assert repro_stages.check_request(None, ()) == repro_stages.stage_names()
    assert "fig3" in repro_stages.stage_names() and "claims" in repro_stages.stage_names()
    with pytest.raises(ValueError, match="unknown figure"):
        repro_stages.check_request(["fig3", "fig9"], ())
    with pytest.raises(ValueError, match="unknown protocol"):
        repro_stages.check_request(["fig3"], ("nope",))
    with pytest.raises(ValueError, match="more than once"):
        repro_stages.check_request(["fig4", "fig4"], ())
    assert "1.5 km" in repro_stages.quick_description()


def test_paper_scale_reuses_the_shipped_agents_unless_retrain(tmp_path) -> None:
    from controllers.ppo.shipped import shipped_agent

    assert shipped_agent("lstm", repro_training.SHIPPED_GEN_NAME) is not None
    # the shipped agents were trained on the generated maps: reused there ...
    opts = repro_options.ReproOptions(out=tmp_path / "a", oracle=False, map_kind="town07")
    assert opts.results_dir == tmp_path / "a" / "full-generated"
    # seed 0 of each generalisation agent is the shipped one; seeds 1 and 2 train
    pending = repro_stages.pending_training(opts, ["claims"])
    assert sorted((j.policy, j.seed) for j in pending) == [
        ("lstm", 1), ("lstm", 2), ("transformer", 1), ("transformer", 2)]
    for policy in ("lstm", "transformer"):
        run = opts.results_dir / "protocols" / "generalisation" / policy / "seed0"
        assert (run / "model" / "model.json").is_file()
    one_seed = repro_options.ReproOptions(out=tmp_path / "a1", oracle=False, map_kind="town07",
                                          agent_seeds=1)
    assert repro_stages.pending_training(one_seed, ["claims"]) == []  # nothing: reused
    again = repro_options.ReproOptions(out=tmp_path / "b", oracle=False, retrain=True,
                                       map_kind="town07")
    jobs = repro_stages.pending_training(again, ["claims"])
    assert sorted((j.policy, j.seed) for j in jobs) == [
        (p, k) for p in ("lstm", "transformer") for k in range(3)]
    assert all(j.iterations == 2000 for j in jobs)
    # Fig. 3's seed-0 runs are the shipped :paper agents, with their reward logs
    f3_jobs = repro_stages.pending_training(opts, ["fig3"])
    assert sorted((j.policy, j.seed) for j in f3_jobs) == [
        ("lstm", 1), ("lstm", 2), ("transformer", 1), ("transformer", 2)]
    seed0 = repro_training.run_dir(opts.results_dir, "transformer", 0)
    assert (seed0 / "rewards.csv").is_file() and (seed0 / "model" / "model.zip").is_file()
    assert len(repro_stages.pending_training(again, ["fig3"])) == 6  # --retrain: all of them
    # ... but not on CARLA's Town07, the default map, where they are trained on Town07
    town = repro_options.ReproOptions(out=tmp_path / "c", oracle=False)
    jobs = repro_stages.pending_training(town, ["claims"])
    assert sorted(j.policy for j in jobs) == ["lstm"] * 3 + ["transformer"] * 3
    assert all(j.opts.map_kind == "carla-town07" for j in jobs)
    assert not (town.results_dir / "protocols" / "generalisation" / "lstm").exists()
    assert len(repro_stages.pending_training(town, ["fig3"])) == 6


def test_quick_reproduction_drives_carla_town07_by_default(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]
                                                           ) -> None:
    """`sleepcruise repro --quick` runs on CARLA's Town07 unless told otherwise: the tuning and
    the comparison drive the shipped Town07 (shrunk here to 1 setting × 2 seeds), every trip
    to its end without a collision, and the printed tables name the map."""
    import json

    quick_scale = repro_options.scale

    def tiny(quick: bool, map_kind: str = repro_options.REPRO_MAP) -> dict:
        scaled = quick_scale(quick, map_kind)
        return {**scaled, "settings": scaled["settings"][:1], "seeds": scaled["seeds"][:2],
                "cloud_trips": 2, "tune": scaled["tune"].subset(1, 1)}

    monkeypatch.setattr(repro_options, "scale", tiny)
    opts = repro_options.ReproOptions(out=tmp_path, quick=True, protocols=(), oracle=False,
                                      workers=1)
    paths = repro_stages.run(opts, ["fig5"])
    assert any(p.name == "fig5_late_rate.png" for p in paths)
    manifest = json.loads((opts.results_dir / "manifest.json").read_text())
    assert manifest["env_config"]["map"]["kind"] == "carla-town07"
    df = repro_results.ensure_results(opts)
    assert set(df.controller) >= {"actn:2", "actn:8", "rand"} and len(df) >= 8
    # every trip ends at the route's end or at the paper's wake-up termination
    assert (df.completed | df.woke).all() and (df.collisions == 0).all()
    assert df.query("controller == 'actn:2'").completed.all()
    out = capsys.readouterr().out
    assert "map: CARLA Town07" in out


def test_repro_maps_read_the_map_kinds_table(tmp_path: Path) -> None:
    """The reproduction's map labels, folder suffixes and help come from envs.map_kinds;
    it drives CARLA Town07 and the generated maps, not a map file."""
    from envs.map_kinds import map_kind

    assert repro_options.map_name("carla-town07") == "CARLA Town07" == map_kind(
        "carla-town07").label
    assert repro_options.map_name("town07") == map_kind("town07").label
    opts = repro_options.ReproOptions(out=tmp_path, map_kind="town07")
    assert opts.results_dir == tmp_path / ("full" + map_kind("town07").results_suffix)
    assert opts.results_dir.name == "full-generated"
    with pytest.raises(ValueError, match="map = 'file'"):
        repro_options.check_map("file")
    assert repro_options.maps_help() == "; ".join(
        f"{k}: {map_kind(k).help}" for k in ("carla-town07", "town07"))
