"""`sleepcruise repro budget`: the equal-budget verdict. An opt-in stage (not in the default
set); its budget flag refused in one line; the verdict's pairs, Holm and holds / refuted on
constructed tables; the tuning curves never fall; and one real run end to end, shrunk (three
families, one test setting × two seeds, 600 m routes, a budget of seconds), which never drives
a test trip while tuning or training, gives every learned row three seeds and resumes."""

from __future__ import annotations

import json
import re
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tuning_support as ts
from typer.testing import CliRunner

from analysis import budget_verdict
from analysis.labels import pool_training_seeds, seed_label
from toolkit import cli
from toolkit.cli import repro as repro_cmd
from toolkit.protocol import get_split
from toolkit.report.bundle import load_bundle
from toolkit.repro import budget, budget_curves, budget_rows
from toolkit.repro import options as repro_options
from toolkit.repro import stages as repro_stages


def invoke(*args: object):
    return CliRunner().invoke(cli.app, [str(a) for a in args], prog_name="sleepcruise")


def one_line_error(result) -> str:
    assert result.exit_code == 2, result.output
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    assert "Traceback" not in result.output
    return err


# ------------------------------------------------------------------ the stage and its flag
def test_budget_is_opt_in_not_a_default_stage() -> None:
    assert "budget" not in repro_stages.stage_names()
    assert "budget" not in repro_stages.check_request(None, ())  # the default run
    assert repro_stages.check_request(["budget"], ()) == ["budget"]
    assert repro_stages.all_stage_names()[-1] == "budget"
    assert repro_cmd.REPRO_OPT_IN_STAGES == repro_stages.OPT_IN_STAGES
    assert "budget" not in repro_cmd.REPRO_STAGES


@pytest.mark.parametrize(("value", "needle"), [
    ("-1", "--budget-cpu-h = -1.0"), ("0", "--budget-cpu-h = 0.0"),
    ("nan", "--budget-cpu-h = nan"), ("inf", "--budget-cpu-h = inf"),
    ("abc", "'--budget-cpu-h'"),
])
def test_bad_budget_is_one_line_naming_the_flag(value: str, needle: str, tmp_path) -> None:
    err = one_line_error(invoke("repro", "budget", "--quick", "--out", tmp_path,
                                "--budget-cpu-h", value))
    assert needle in err, err
    if value != "abc":  # typer's own message for a non-number
        assert "> 0" in err
    assert not (tmp_path / "quick" / "budget").exists()  # refused before any work


def test_budget_flag_needs_the_stage_and_options_check_it(tmp_path) -> None:
    err = one_line_error(invoke("repro", "fig3", "--quick", "--out", tmp_path,
                                "--budget-cpu-h", "0.5"))
    assert "--budget-cpu-h = 0.5" in err and "repro budget" in err
    for bad in (0, -2.0, float("nan"), "1", True):
        with pytest.raises(ValueError, match="--budget-cpu-h"):
            repro_options.ReproOptions(out=tmp_path, quick=True, budget_cpu_h=bad)
    quick = repro_options.ReproOptions(out=tmp_path, quick=True)
    assert quick.budget.budget_cpu_h == repro_options.BUDGET_CPU_H_QUICK
    assert repro_options.ReproOptions(out=tmp_path).budget.budget_cpu_h == (
        repro_options.BUDGET_CPU_H_FULL)
    assert repro_options.ReproOptions(out=tmp_path, budget_cpu_h=3).budget.budget_cpu_h == 3.0
    assert quick.budget.families == repro_options.BUDGET_FAMILIES
    assert quick.budget.seeds >= 3 and repro_options.budget_scale(False).seeds >= 3
    with pytest.raises(ValueError, match="seeds = 2"):
        replace(quick.budget, seeds=2)
    # every study of the stage has the same budget, trips and seed
    jobs = budget.tune_jobs(quick)
    assert [j.family for j in jobs] == list(repro_options.BUDGET_FAMILIES)
    assert {(j.budget_cpu_h, j.validation, j.seed) for j in jobs} == {
        (repro_options.BUDGET_CPU_H_QUICK, 1, 0)}
    assert all(j.out == tmp_path / "quick" / "budget" / j.family for j in jobs)


# ------------------------------------------------------------------ the verdict's statistics
RL = ("LSTM-tuned", "TF-tuned", "LSTM-over-OSQP")
MPC = ("OSQP-tuned", "CasADi-tuned")


def constructed(rl_shift: float, *, rl: tuple[str, ...] = RL, mpc: tuple[str, ...] = MPC,
                noise: float = 0.05, seed: int = 0) -> pd.DataFrame:
    """5 settings × 6 trip seeds; each RL row with 3 training seeds whose return is the MPCs'
    plus ``rl_shift`` (trip effects shared, so the pairs are tight)."""
    rng = np.random.default_rng(seed)
    trips = [(k, s) for k in range(5) for s in range(6)]
    base = {t: 0.5 + 0.1 * t[0] - 0.02 * t[1] for t in trips}
    rows = []

    def add(label: str, shift: float) -> None:
        for k, s in trips:
            rows.append({"controller": label, "setting": k, "seed": s,
                         "accumulated_reward": base[k, s] + shift + rng.normal(0, noise),
                         "late_rate_route": 0.1 - 0.2 * shift + rng.normal(0, noise),
                         "late_rate": 0.1, "rel_max_movement": 0.5,
                         "woke": bool(rng.random() < 0.2)})

    for label in mpc:
        add(label, 0.0)
    for label in rl:
        for t in range(3):
            add(seed_label(label, t), rl_shift + 0.01 * t)
    return pd.DataFrame(rows)


def test_the_pairs_are_every_rl_row_against_every_mpc_and_holm_is_above_raw() -> None:
    pairs = budget_verdict.verdict_pairs(RL, MPC)
    assert pairs == [(a, b) for a in RL for b in MPC] and len(pairs) == 6
    tests = budget_verdict.pair_tests(constructed(0.02), pairs, n_boot=2000)
    assert list(dict.fromkeys(zip(tests["a"], tests["b"], strict=True))) == pairs
    assert len(tests) == 6 * 3
    assert set(tests["metric"]) == {"accumulated_reward", "late_rate_route", "woke"}
    assert (tests["p_holm"] >= tests["p"] - 1e-12).all()
    assert (tests["n_boot"] >= 7199).all()  # raised to what 18 Holm tests need
    assert (tests["training_seeds_a"] == 3).all() and (tests["training_seeds_b"] == 1).all()
    text = budget_verdict.format_pairs(tests)
    lines = text.splitlines()
    assert len(lines) == 7 and "Holm over 18 tests" in lines[0]
    assert all(f" {a} vs {b}: " in line for (a, b), line in zip(pairs, lines[1:], strict=True))


@pytest.mark.parametrize(("shift", "verdict"), [(0.3, "holds"), (-0.3, "refuted"),
                                                (0.0, "undecided")])
def test_a_clear_difference_decides_the_verdict(shift: float, verdict: str) -> None:
    df = constructed(shift, noise=0.02)
    tests = budget_verdict.pair_tests(df, budget_verdict.verdict_pairs(RL, MPC))
    assert set(tests["verdict"]) == {verdict}
    ret = tests[tests["metric"] == "accumulated_reward"]
    assert np.allclose(ret["diff"], shift + 0.01, atol=0.03)
    if shift:
        assert (ret["p_holm"] <= 0.05).all()
        assert set(ret["outcome"]) == {"better" if shift > 0 else "worse"}


def test_rows_pool_the_training_seeds_and_carry_the_regret() -> None:
    df = constructed(0.1, rl=("LSTM-tuned",), mpc=("OSQP-tuned",))
    bound = df[df["controller"] == "OSQP-tuned"].assign(
        controller="Bound", accumulated_reward=lambda d: d["accumulated_reward"] + 1.0)
    df = pd.concat([df, bound], ignore_index=True)
    roles = {"LSTM-tuned": budget_rows.ROLE_RL, "OSQP-tuned": budget_rows.ROLE_MPC,
             "Bound": budget_rows.ROLE_BOUND, "absent": budget_rows.ROLE_REFERENCE}
    table = budget_verdict.row_table(df, roles, oracle="Bound")
    assert list(table["controller"]) == ["LSTM-tuned", "OSQP-tuned", "Bound"]
    assert list(table["n_training_seeds"]) == [3, 1, 1]
    assert list(table["n_trips"]) == [90, 30, 30]
    lstm = table.set_index("controller").loc["LSTM-tuned"]
    assert lstm["reward_regret"] == pytest.approx(0.9, abs=0.05)
    assert lstm["reward_regret_lo"] < lstm["reward_regret"] < lstm["reward_regret_hi"]
    assert np.isnan(table.set_index("controller").loc["Bound", "reward_regret"])
    text = budget_verdict.format_rows(table)
    assert "LSTM-tuned*" in text
    # the text table's trips column counts the trips (30), not trips x seeds (90)
    lstm_line = next(line for line in text.splitlines() if line.startswith("LSTM-tuned*"))
    assert lstm_line.split()[3:5] == ["3", "30"]


def test_the_winners_become_rows_with_three_seeds(tmp_path) -> None:
    """From the studies' best records: a PPO winner is retrained with seeds 0-2 (three
    labelled specs), actn's is BestFixed<k>, the MPC's is its spec, and the RL-over-MPC agent
    sits on the tuned OSQP without its level; a family without a complete trial has no
    row."""
    opts = repro_options.ReproOptions(out=tmp_path, quick=True)
    osqp = "mpc-osqp:level=6.5,horizon=4,w_jerk=2"
    tuned = {"ppo-lstm": {"best": {"trial": 7, "params": {}, "spec": "ppo-lstm:x"}},
             "ppo-transformer": {"best": None},
             "mpc-osqp": {"best": {"trial": 3, "params": {"level": 6.5}, "spec": osqp}},
             "mpc-casadi": {"best": {"trial": 0, "params": {}, "spec": "mpc-casadi:level=2"}},
             "actn": {"best": {"trial": 4, "params": {"level": 4}, "spec": "actn:4"}}}
    rows, units = budget.plan_rows(opts, tuned)
    assert [(r.label, r.role) for r in rows] == [
        ("LSTM-tuned", budget_rows.ROLE_RL), ("LSTM-over-OSQP", budget_rows.ROLE_OVER_MPC),
        ("OSQP-tuned", budget_rows.ROLE_MPC), ("CasADi-tuned", budget_rows.ROLE_MPC),
        ("BestFixed4-tuned", budget_rows.ROLE_FIXED)]
    by = {r.label: r for r in rows}
    winner = (budget.stage_dir(opts) / "ppo-lstm" / "winner" / "trial00007").resolve()
    assert by["LSTM-tuned"].specs == tuple(
        f"{seed_label('LSTM-tuned', k)}=ppo-lstm:{winner / f'seed{k}'}" for k in range(3))
    assert all(s.endswith(",low_level=mpc-osqp:horizon=4,w_jerk=2")
               for s in by["LSTM-over-OSQP"].specs) and len(by["LSTM-over-OSQP"].specs) == 3
    assert by["BestFixed4-tuned"].specs == ("BestFixed4-tuned=actn:4",)
    assert by["OSQP-tuned"].specs == (f"OSQP-tuned={osqp}",)
    # the PPO winner trains as one population; over the MPC (whose steps, not the network,
    # are the cost) each seed is its own single run, so the seeds share the workers
    assert [u.label for u in units] == ["LSTM-tuned", "LSTM-over-OSQP", "LSTM-over-OSQP.seed1",
                                        "LSTM-over-OSQP.seed2"]
    assert units[0].seeds == (0, 1, 2)
    assert [u.seeds for u in units[1:]] == [(0,), (1,), (2,)]
    assert {u.row for u in units[1:]} == {"LSTM-over-OSQP"}
    over_dir = units[1].out.parent
    assert [u.out for u in units[1:]] == [over_dir / f"seed{k}" for k in range(3)]
    assert all(f"path={over_dir.resolve() / f'seed{k}'}," in s
               for k, s in enumerate(by["LSTM-over-OSQP"].specs))
    over = [json.loads(c) for u in units[1:] for c in u.configs]
    assert [c["seed"] for c in over] == [0, 1, 2]
    assert {c["low_level"] for c in over} == {"mpc-osqp:horizon=4,w_jerk=2"}
    assert {tuple(c["settings"]) for c in over} == {tuple(get_split("train").settings)}
    assert budget.mpc_seat("mpc-osqp:level=5") == "mpc-osqp"


def test_the_longest_units_train_first_and_rows_sum_their_seeds(tmp_path, monkeypatch) -> None:
    """The RL-over-MPC seeds (hours each) start before the PPO winners' populations, so the
    short units fill the cores at the end; the records come back per row, in the units'
    order, an over-MPC row summing its seeds' CPU."""
    ran: list[str] = []

    def fake(unit):
        ran.append(unit.label)
        return {"label": unit.label, "out": str(unit.out), "cpu_s": 10.0 * len(ran)}

    monkeypatch.setattr(budget, "run_train_unit", fake)
    units = [budget.TrainUnit("LSTM-tuned", tmp_path / "a", (0, 1, 2), {}, best={"trial": 1}),
             *[budget.TrainUnit(seed_label("LSTM-over-OSQP", k), tmp_path / "o" / f"seed{k}",
                                (k,), {}, configs=("{}",), row="LSTM-over-OSQP")
               for k in range(3)],
             budget.TrainUnit("TF-tuned", tmp_path / "t", (0, 1, 2), {}, best={"trial": 2})]
    rows = budget.train_units(units, workers=1)
    assert ran == ["LSTM-over-OSQP", "LSTM-over-OSQP.seed1", "LSTM-over-OSQP.seed2",
                   "LSTM-tuned", "TF-tuned"]
    assert list(rows) == ["LSTM-tuned", "LSTM-over-OSQP", "TF-tuned"]
    assert rows["LSTM-over-OSQP"]["cpu_s"] == 10.0 + 20.0 + 30.0
    assert rows["LSTM-over-OSQP"]["out"] == str(tmp_path / "o")
    assert rows["LSTM-tuned"]["cpu_s"] == 40.0 and rows["TF-tuned"]["cpu_s"] == 50.0


def test_the_main_runs_untuned_agents_join_where_on_disk(tmp_path) -> None:
    opts = repro_options.ReproOptions(out=tmp_path, quick=True, oracle=True)
    assert budget_rows.reference_rows(opts) == []
    for run in (opts.results_dir / "fig3_runs" / "lstm" / "seed0",
                opts.results_dir / "protocols" / "generalisation" / "transformer" / "seed0"):
        (run / "model").mkdir(parents=True)
        (run / "model" / "model.json").write_text("{}")
    rows = budget_rows.reference_rows(opts)
    assert [(r.label, r.role, len(r.specs)) for r in rows] == [
        ("LSTM", budget_rows.ROLE_REFERENCE, 1), ("TF-gen", budget_rows.ROLE_REFERENCE, 1)]
    assert rows[0].specs[0].startswith("LSTM=ppo-lstm:")
    assert [r.specs for r in budget_rows.bound_rows(opts)] == [("Bound-clairvoyant=oracle",)]
    assert budget_rows.bound_rows(replace(opts, oracle=False)) == []


def test_the_main_runs_bundle_stands_in_for_agents_not_on_disk_and_for_the_bound(
        tmp_path) -> None:
    """At the paper's scale the untuned agents (every seed the main table used) and the
    three bounds come from the shipped CARLA Town07 bundle: its records on the same 100 test
    trips, unchanged. An agent driven from disk is not taken again, the bound only with the
    oracle, nothing at the quick scale (other trips)."""
    opts = repro_options.ReproOptions(out=tmp_path, quick=False)
    rows, trips = budget_rows.stored_rows(opts)
    ref, bound = budget_rows.ROLE_REFERENCE, budget_rows.ROLE_BOUND
    assert [(r.label, r.role, len(r.specs)) for r in rows] == [
        ("LSTM", ref, 3), ("TF", ref, 3), ("LSTM-gen", ref, 3), ("TF-gen", ref, 3),
        ("Bound-clairvoyant", bound, 1), ("Bound-whole_route", bound, 1), ("Bound-late", bound, 1)]
    scaled = repro_options.scale(False)
    assert len(trips) == 15 * len(scaled["settings"]) * len(scaled["seeds"]) == 1500
    shipped = load_bundle(budget_rows.main_run_bundle(opts)).trips
    for label in ("TF.seed2", "Bound-late"):
        np.testing.assert_array_equal(
            trips.loc[trips.controller == label, "accumulated_reward"].to_numpy(),
            shipped.loc[shipped.controller == label, "accumulated_reward"].to_numpy())
    assert "run" not in trips.columns
    rows, _ = budget_rows.stored_rows(replace(opts, oracle=False), driven=["LSTM"])
    assert [r.label for r in rows] == ["TF", "LSTM-gen", "TF-gen"]
    assert budget_rows.stored_rows(replace(opts, quick=True))[0] == []


def test_at_the_papers_scale_the_verdict_and_its_bundle_hold_the_stored_rows(
        tmp_path, monkeypatch) -> None:
    """The stage's glue at the paper's scale, with the studies and the driving stubbed: the
    untuned agents and the bounds join from the shipped bundle without being driven, and so
    do a tuned constant at the paper's level 2 and a tuned CasADi MPC whose winner is its
    defaults spelled out (the bundle's ``actn:2`` and ``mpc-casadi:level=5``, relabelled);
    a tuned OSQP MPC at another point is driven. The verdict's table has them with three
    seeds and a regret, and the stage's own bundle holds the taken ones as its run ``main``,
    from which the report rebuilds the same rows."""
    from toolkit.report import document

    opts = repro_options.ReproOptions(out=tmp_path, quick=False, workers=1)
    families = opts.budget.families
    tuned = {f: {"family": f, "best": None, "cpu_s": 0.0, "states": {}, "stopped": "-"}
             for f in families}
    tuned["actn"] = {"family": "actn", "cpu_s": 36.0, "states": {"COMPLETE": 11},
                     "stopped": "grid done", "best": {"trial": 2, "params": {"level": 2},
                                                      "spec": "actn:2", "value": 2.0}}
    defaults = ("mpc-casadi:level=5,horizon=5,w_jerk=1,w_wrist=1,w_wake_l1=5,w_wake_l2=5,"
                "w_soft_l1=20,w_soft_l2=20")
    tuned["mpc-casadi"] = {"family": "mpc-casadi", "cpu_s": 1800.0, "states": {"COMPLETE": 7},
                           "stopped": "budget", "best": {"trial": 0, "params": {},
                                                         "spec": defaults, "value": 2.5}}
    monkeypatch.setattr(budget, "tune_families", lambda o: tuned)
    monkeypatch.setattr(budget, "OVER_MPC_SEAT", "none")  # no RL-over-MPC training here
    osqp = "mpc-osqp:level=3.5,horizon=3"
    tuned["mpc-osqp"] = {"family": "mpc-osqp", "cpu_s": 1800.0, "states": {"COMPLETE": 19},
                         "stopped": "budget", "best": {"trial": 13, "params": {},
                                                       "spec": osqp, "value": 2.48}}
    shipped = load_bundle(budget_rows.main_run_bundle(opts)).trips
    driven: list[list[str]] = []

    def compare(o, rows):
        specs = [s for r in rows if not r.bundle for s in r.specs]
        driven.append(specs)
        df = shipped[shipped.controller == "mpc-osqp:level=5"].drop(columns="run").assign(
            controller="OSQP-tuned", spec=osqp)  # stands for driving it
        out = budget.stage_dir(o) / "comparison"
        out.mkdir(parents=True)
        df.to_parquet(out / "results.parquet")
        (out / "manifest.json").write_text("{}")
        return df.reset_index(drop=True)

    monkeypatch.setattr(budget, "compare", compare)
    budget.run_budget(opts)
    assert driven == [[f"OSQP-tuned={osqp}"]]  # nothing the bundle holds is driven again
    rows = pd.read_csv(budget.stage_dir(opts) / budget.ROWS_CSV).set_index("controller")
    assert list(rows.index) == ["OSQP-tuned", "CasADi-tuned", "BestFixed2-tuned", "LSTM", "TF",
                                "LSTM-gen", "TF-gen", "Bound-clairvoyant", "Bound-whole_route",
                                "Bound-late"]
    for label, held in (("CasADi-tuned", "mpc-casadi:level=5"), ("BestFixed2-tuned", "actn:2")):
        assert rows.loc[label, "accumulated_reward_mean"] == pytest.approx(
            shipped.loc[shipped.controller == held, "accumulated_reward"].mean())
    assert rows.loc["LSTM", "n_training_seeds"] == 3 and rows.loc["LSTM", "n_trips"] == 300
    assert rows.loc["LSTM", "reward_regret"] > 0
    text = (budget.stage_dir(opts) / budget.VERDICT_TXT).read_text()
    assert "Taken from the main run's results bundle carla-town07" in text
    assert "CasADi-tuned (its records of mpc-casadi:level=5: the same controller)" in text
    bundle = load_bundle(budget.stage_dir(opts) / "bundle")
    assert set(bundle.trips["run"]) == {"budget", "main"}
    assert bundle.manifest["runs"]["main"]["bundle"] == "carla-town07"
    table = document.sections(bundle, ["budget"])[0].table
    assert re.findall(r"^\| `([^`]+)` \|", table, re.M) == list(rows.index)


def test_a_bundle_of_other_trips_or_another_config_stands_in_for_nothing(
        tmp_path, monkeypatch, capsys) -> None:
    opts = repro_options.ReproOptions(out=tmp_path, quick=False)
    shipped = load_bundle(budget_rows.main_run_bundle(opts))
    folder = tmp_path / "bundle"
    folder.mkdir()
    monkeypatch.setattr(budget_rows, "main_run_bundle", lambda _: folder)
    trips = shipped.trips
    one_tf_trip = trips.index[trips.controller == "TF.seed1"][0]
    trips.drop(index=one_tf_trip).to_csv(folder / "trips.csv.gz", index=False,
                                         compression="gzip")
    (folder / "manifest.json").write_text(json.dumps(shipped.manifest))
    assert [r.label for r in budget_rows.stored_rows(opts)[0]] == [
        "LSTM", "LSTM-gen", "TF-gen", "Bound-clairvoyant", "Bound-whole_route", "Bound-late"]
    assert "TF: not taken" in capsys.readouterr().out
    manifest = json.loads(json.dumps(shipped.manifest))
    manifest["runs"]["main"]["config_id"] = "0" * 16
    (folder / "manifest.json").write_text(json.dumps(manifest))
    assert budget_rows.stored_rows(opts)[0] == []
    assert "config id '0000000000000000'" in capsys.readouterr().out


def test_a_trainings_cpu_is_on_disk_while_it_runs(tmp_path) -> None:
    """The ledger rewrites the CPU seconds spent so far (on top of an earlier sitting's) while
    the block runs, so a training killed midway keeps them; done stays false (the caller marks
    it)."""
    path = tmp_path / "unit" / budget.TRAIN_CPU_JSON
    seen: list[float] = []
    with budget.cpu_ledger(path, 100.0, every_s=0.02, on_write=seen.append) as spent:
        busy_until = time.process_time() + 0.3
        while time.process_time() < busy_until:
            pass
        time.sleep(0.1)
        mid = json.loads(path.read_text())
        assert mid["done"] is False and 100.25 <= mid["cpu_s"] <= spent()
    after = json.loads(path.read_text())
    assert after["done"] is False and mid["cpu_s"] <= after["cpu_s"] <= spent()
    assert seen and seen == sorted(seen) and seen[0] >= 100.0


def test_a_workers_training_prints_its_progress(tmp_path, capsys) -> None:
    """A training in a worker (no bar) prints iterations done and CPU so far: a single run's
    rewards.csv rows, a population's slowest member's."""
    single = tmp_path / "single"
    single.mkdir()
    (single / "rewards.csv").write_text("iteration,x\n1,0\n2,0\n3,0\n")
    assert budget.iterations_done(single) == 3
    pop = tmp_path / "pop"
    for member, rows in (("seed0", 5), ("seed1", 2)):
        (pop / member).mkdir(parents=True)
        (pop / member / "rewards.csv").write_text("iteration\n" + "1\n" * rows)
    assert budget.iterations_done(pop) == 2
    assert budget.iterations_done(tmp_path / "none") == 0
    unit = budget.TrainUnit("LSTM-tuned", pop, (0, 1), {}, progress=False)
    line = budget._progress_line(unit, every_s=0.0)
    line(5400.0)
    assert capsys.readouterr().out == "train LSTM-tuned: 2 iterations, 1.50 CPU h so far\n"
    quiet = budget._progress_line(unit, every_s=3600.0)
    quiet(5400.0)
    assert capsys.readouterr().out == ""


# ------------------------------------------------------------------ tuning curves
def test_a_tuning_curve_is_the_best_complete_value_so_far() -> None:
    trials = pd.DataFrame({
        "trial": [3, 0, 1, 2, 4],
        "state": ["COMPLETE", "PRUNED", "COMPLETE", "PRUNED", "COMPLETE"],
        "value": [0.4, 0.9, 0.5, 2.0, 0.45],  # pruned values are never the winner
        "cpu_s": [36.0, 360.0, 720.0, 36.0, 18.0]})
    c = budget_curves.tuning_curve(trials)
    assert list(c["trial"]) == [0, 1, 2, 3, 4]
    assert np.allclose(c["cpu_h"], np.cumsum([360, 720, 36, 36, 18]) / 3600)
    assert np.isnan(c["best_value"].iloc[0])
    assert list(c["best_value"].iloc[1:]) == [0.5, 0.5, 0.5, 0.5]


# ------------------------------------------------------------------ one real run, shrunk
ROOT = Path(__file__).resolve().parents[1]
FAMILIES = ("ppo-lstm", "mpc-osqp")


def _tiny_scale(quick_scale):
    def tiny(quick: bool, map_kind: str = repro_options.REPRO_MAP) -> dict:
        s = quick_scale(quick, map_kind)
        return {**s, "settings": s["settings"][:1], "seeds": s["seeds"][:2],
                "env": {**s["env"], "route": {"length_m": 600.0}}}
    return tiny


def _tiny_budget(budget_scale):
    def tiny(quick: bool, budget_cpu_h: float | None = None):
        return replace(budget_scale(quick, budget_cpu_h), families=FAMILIES,
                       ppo_options=(("iterations", 2), ("eval_every", 2), ("n_steps", 4)),
                       ppo_space=("batch_size=2,4",), over_mpc_iterations=1,
                       over_mpc_n_steps=2)
    return tiny


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory):
    """The stage run twice through the stage runner (the second resumes), every env reset
    recorded, and where the comparison began."""
    out = tmp_path_factory.mktemp("budget")
    marks: dict[str, int] = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(repro_options, "scale", _tiny_scale(repro_options.scale))
        mp.setattr(repro_options, "budget_scale", _tiny_budget(repro_options.budget_scale))
        seen = ts.spy_resets(mp)
        compare = budget.compare

        def marked(opts, rows):
            marks.setdefault("compare", len(seen))
            return compare(opts, rows)

        mp.setattr(budget, "compare", marked)
        opts = repro_options.ReproOptions(out=out, quick=True, workers=1, oracle=False,
                                          budget_cpu_h=0.0015)
        paths = repro_stages.run(opts, ["budget"])
        d = budget.stage_dir(opts)
        first = {f: pd.read_csv(d / f / "study.csv") for f in FAMILIES}
        n_seen = len(seen)
        again = repro_stages.run(opts, ["budget"])
        second = {f: pd.read_csv(d / f / "study.csv") for f in FAMILIES}
    return {"opts": opts, "dir": d, "paths": paths, "again": again, "seen": seen,
            "n_first": n_seen, "marks": marks, "first": first, "second": second}


def test_the_run_writes_the_verdict_figure_manifest_and_bundle(run) -> None:
    d = run["dir"]
    names = {Path(p).name for p in run["paths"]}
    assert {budget.VERDICT_TXT, budget.ROWS_CSV, budget.PAIRS_CSV, budget.CURVES_CSV,
            budget.CURVES_PNG, budget.MANIFEST_JSON, "bundle"} <= names
    assert not (run["opts"].results_dir / "timing.json").exists()  # the main run's untouched
    assert (d / budget.CURVES_PNG).read_bytes()[:4] == b"\x89PNG"
    text = (d / budget.VERDICT_TXT).read_text()
    assert "RL vs MPC at equal budget" in text and "0.0015 CPU h of tuning per family" in text
    pairs = pd.read_csv(d / budget.PAIRS_CSV)
    assert set(zip(pairs["a"], pairs["b"], strict=True)) == {
        ("LSTM-tuned", "OSQP-tuned"), ("LSTM-over-OSQP", "OSQP-tuned")}
    assert set(pairs["verdict"]) <= set(budget_verdict.VERDICTS)
    assert (pairs["p_holm"] >= pairs["p"] - 1e-12).all()
    manifest = json.loads((d / budget.MANIFEST_JSON).read_text())
    assert manifest["setup"]["budget_cpu_h"] == 0.0015
    assert manifest["training_seeds"] == [0, 1, 2]
    assert "optuna" in manifest["versions"] and "numpy" in manifest["versions"]
    for f in FAMILIES:
        fam = manifest["families"][f]
        assert fam["budget_cpu_h"] == 0.0015 and fam["spent_cpu_h"] > 0
        assert fam["spent_cpu_h"] == pytest.approx(run["first"][f]["cpu_s"].sum() / 3600)
        assert fam["winner"] is not None
    bundle = json.loads((d / "bundle" / "manifest.json").read_text())
    assert bundle["name"] == "quick-carla-town07-budget"


def test_report_rebuilds_the_verdict_from_the_bundle(run) -> None:
    from toolkit.report import document
    from toolkit.report.bundle import load_bundle

    bundle = load_bundle(run["dir"] / "bundle")
    secs = {s.key.split("/")[1]: s for s in document.sections(bundle, ["budget", "budget-pairs"])}
    assert set(secs) == {"budget", "budget-pairs"}
    assert "0.0015 CPU h of tuning per family" in secs["budget"].caption
    rows = pd.read_csv(run["dir"] / budget.ROWS_CSV)
    for label in rows["controller"]:
        assert f"`{label}`" in secs["budget"].table
    # its trips column counts distinct trips, as the main table does, not trips x seeds
    for r in rows.itertuples():
        per_seed = r.n_trips // r.n_training_seeds
        assert re.search(rf"^\| `{re.escape(str(r.controller).rstrip('*'))}` \| [^|]+ \| "
                         rf"{r.n_training_seeds} \| {per_seed} \|", secs["budget"].table, re.M)
    # in the verdict's order (roles: tuned RL first), though the manifest sorts its keys
    labels = re.findall(r"^\| `([^`]+)` \|", secs["budget"].table, re.M)
    assert labels == [str(c).rstrip("*") for c in rows["controller"]]
    verdicts = json.loads((run["dir"] / budget.MANIFEST_JSON).read_text())["verdicts"]
    for pair, verdict in verdicts.items():
        a, b = pair.split(" vs ")
        assert f"| `{a}` vs `{b}` | {verdict} |" in secs["budget-pairs"].table
    main = load_bundle(ROOT / "results" / "bundles" / "town07")  # not a budget bundle
    assert document.sections(main, ["budget", "budget-pairs"]) == []
    # a report of the budget bundle holds its own tables, not the paper's claims
    assert [s.key.split("/")[1] for s in document.sections(bundle)] == [
        "budget", "budget-tuning", "budget-pairs", "seeds"]
    assert document.default_tables(main) == tuple(
        n for n in document.TABLE_NAMES if not n.startswith("budget"))
    with pytest.raises(ValueError, match="report table 'nope': unknown"):
        document.sections(main, ["nope"])


def test_the_report_states_each_familys_budget_and_winner(run) -> None:
    from toolkit.report import document

    bundle = load_bundle(run["dir"] / "bundle")
    [sec] = document.sections(bundle, ["budget-tuning"])
    manifest = json.loads((run["dir"] / budget.MANIFEST_JSON).read_text())
    lines = sec.table.splitlines()[2:]
    assert [re.match(r"\| `([^`]+)` \|", ln).group(1) for ln in lines] == list(FAMILIES)
    for f, line in zip(FAMILIES, lines, strict=True):
        fam = manifest["families"][f]
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1] == "0.0015"  # the same budget for every family
        assert cells[2] == f"{fam['spent_cpu_h']:.3f}"
        assert cells[3].startswith(f"{sum(fam['trials'].values())} (")
        win = fam["winner"]
        assert cells[5] == f"{win['value']:.3f}"
        if cells[4] != "the defaults":  # the parameters in the search space's order
            assert [c.rsplit(" ", 1)[0] for c in cells[6].split(", ")] == list(win["params"])
        assert cells[4] == ("the defaults" if run["first"][f].loc[
            run["first"][f]["trial"] == win["trial"], "default"].item() else
            f"trial {win['trial']}")
    # a budget bundle written before the study records were kept: no table, no error
    old = {**bundle.manifest, "budget": {k: v for k, v in bundle.manifest["budget"].items()
                                         if k != "families"}}
    assert document.sections(replace(bundle, manifest=old), ["budget-tuning"]) == []


def test_every_learned_row_has_three_training_seeds(run) -> None:
    rows = pd.read_csv(run["dir"] / budget.ROWS_CSV)
    learned = rows[rows["role"].isin([budget_rows.ROLE_RL, budget_rows.ROLE_OVER_MPC])]
    assert set(learned["controller"]) == {"LSTM-tuned", "LSTM-over-OSQP"}
    assert (learned["n_training_seeds"] >= 3).all()
    assert set(rows["controller"]) == {"LSTM-tuned", "LSTM-over-OSQP", "OSQP-tuned"}
    trips = pd.read_parquet(run["dir"] / "comparison" / "results.parquet")
    pooled = pool_training_seeds(trips)
    for label in learned["controller"]:
        assert sorted(pooled.loc[pooled["controller"] == label, "training_seed"].unique()) == [
            0, 1, 2]
    over = trips.loc[trips["controller"] == "LSTM-over-OSQP", "spec"].iloc[0]
    assert "low_level=mpc-osqp:" in over and "level=" not in over.split("low_level=")[1][:12]


def test_tuning_and_training_never_drive_a_test_trip(run) -> None:
    test = get_split("test")
    val = get_split("validation")
    train = get_split("train")
    before = run["seen"][:run["marks"]["compare"]]
    assert before
    assert not [t for t in before if t[0] in test.settings or t[1] in test.seeds]
    allowed = ({(k, s) for k in val.settings for s in val.seeds}
               | {(k, s) for k in train.settings for s in train.seeds})
    assert set(before) <= allowed
    driven = set(run["seen"][run["marks"]["compare"]:run["n_first"]])
    scaled = repro_options.scale(True)
    assert driven == {(scaled["settings"][0], s) for s in scaled["seeds"][:2]}


def test_the_tuning_curves_never_fall(run) -> None:
    curves = pd.read_csv(run["dir"] / budget.CURVES_CSV)
    assert set(curves["family"]) == set(FAMILIES)
    for _, g in curves.groupby("family"):
        best = g.sort_values("trial")["best_value"].dropna().to_numpy()
        assert best.size and (np.diff(best) >= 0).all()
        assert (np.diff(g.sort_values("trial")["cpu_h"].to_numpy()) >= 0).all()


def test_running_again_resumes(run) -> None:
    for f in FAMILIES:  # the budget was spent (or the grid done): no new trial
        assert len(run["second"][f]) == len(run["first"][f])
    assert len(run["seen"]) == run["n_first"]  # nothing trained or driven again
    assert {Path(p).name for p in run["again"]} == {Path(p).name for p in run["paths"]}


def test_status_reads_where_the_run_stands(run, monkeypatch, tmp_path) -> None:
    """``--status`` from the folder alone: the finished run's studies, units and trips; then a
    copy with one unit cut back to a resumable state: its iterations and the CPU it has left
    at its own rate so far."""
    import shutil

    from toolkit.repro import budget_status

    monkeypatch.setattr(repro_options, "scale", _tiny_scale(repro_options.scale))
    monkeypatch.setattr(repro_options, "budget_scale", _tiny_budget(repro_options.budget_scale))
    text = budget_status.status_text(run["opts"])
    for f in FAMILIES:
        n = len(run["first"][f])
        assert f"  {f}: {n} trials (" in text and "of 0.0015 CPU h" in text
    units = budget_status.training_status(run["opts"])
    assert [u.label for u in units] == ["LSTM-tuned", "LSTM-over-OSQP", "LSTM-over-OSQP.seed1",
                                        "LSTM-over-OSQP.seed2"]
    assert all(u.done and u.remaining_cpu_s == 0.0 for u in units)
    n_trips = len(pd.read_parquet(run["dir"] / "comparison" / "results.parquet"))
    assert f"finished: {n_trips} trips driven" in text
    # a copy, one over-MPC seed as a killed sitting leaves it: 1 iteration of 4, 30 CPU s
    opts = replace(run["opts"], out=tmp_path)
    shutil.copytree(run["dir"], budget.stage_dir(opts))
    for f in FAMILIES:  # the winners' records name their own folders: point them here
        best = budget.stage_dir(opts) / f / "best.json"
        best.write_text(best.read_text().replace(str(run["dir"]), str(budget.stage_dir(opts))))
    seed = next(u for u in budget.plan_rows(opts, budget_status._winners(opts))[1]
                if u.label == "LSTM-over-OSQP.seed1")
    monkeypatch.setattr(budget_status, "_schedule", lambda unit: 4)
    (seed.out / budget.TRAIN_CPU_JSON).write_text(json.dumps({"cpu_s": 30.0, "done": False}))
    rewards = seed.out / "rewards.csv"
    rewards.write_text("".join(rewards.read_text().splitlines(keepends=True)[:2]))
    (budget.stage_dir(opts) / "comparison" / "results.parquet").unlink()  # killed mid-way
    assert f"comparison:\n  {n_trips} trips driven so far" in budget_status.status_text(opts)
    shutil.rmtree(budget.stage_dir(opts) / "comparison")
    [u] = [u for u in budget_status.training_status(opts) if u.label == seed.label]
    assert (u.iterations_done, u.iterations, u.done) == (1, 4, False)
    assert u.remaining_cpu_s == pytest.approx(90.0)  # 3 iterations at 30 CPU s each
    text = budget_status.status_text(opts, cores=2)
    assert "LSTM-over-OSQP.seed1: 1 of 4 iterations, 0.01 CPU h so far; 0.03 CPU h to go" in text
    assert "left: 0.03 CPU h of training, about 0.0 h on 2 cores" in text
    assert text.endswith("comparison:\n  not started")


def test_status_needs_the_budget_stage(tmp_path) -> None:
    result = CliRunner().invoke(cli.app, ["repro", "--status", "--out", str(tmp_path)])
    assert result.exit_code != 0
    assert "--status: only the budget stage reports where its run stands" in result.output
    result = CliRunner().invoke(cli.app, ["repro", "budget", "--status", "--quick", "--out",
                                          str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert "ppo-lstm: not started" in result.output
    assert "waits for every study's winner" in result.output
    assert not any(tmp_path.iterdir())  # nothing written
