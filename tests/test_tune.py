"""The tuner (toolkit/tuning, `sleepcruise tune`) on the synthetic family of
tests/tuning_support.py, whose score is a known function of one parameter: it finds the
optimum, keeps to its trial count and CPU budget, resumes, refuses bad input in one line,
and writes its table, plots and best trial."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest
import tuning_support as ts
from optuna.trial import TrialState
from typer.testing import CliRunner

from toolkit import cli
from toolkit.tuning import tune
from toolkit.tuning.budget import spent_cpu_s
from toolkit.tuning.trips import all_validation_trips, validation_trips

ts.ensure_registered()


def _finished(study) -> list:
    return [t for t in study.get_trials() if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]


@pytest.mark.parametrize("optimum", [3.0, 7.5])
def test_finds_the_known_optimum_within_its_trials(tmp_path, optimum) -> None:
    r = tune(ts.NAME, tmp_path, trials=30, seed=0, options={"optimum": optimum},
             progress=False)
    assert len(_finished(r.study)) == 30
    assert abs(r.study.best_params["x"] - optimum) < 0.5
    assert r.study.best_value > -0.25
    best = json.loads((tmp_path / "best.json").read_text())
    assert best["params"]["x"] == pytest.approx(r.study.best_params["x"])
    assert best["seed"] == 0 and "optuna" in best["versions"]
    assert best["trial"] == r.study.best_trial.number


def test_the_same_command_resumes_up_to_trials(tmp_path) -> None:
    tune(ts.NAME, tmp_path, trials=4, seed=1, progress=False)
    r = tune(ts.NAME, tmp_path, trials=7, seed=1, progress=False)
    numbers = [t.number for t in r.study.get_trials()]
    assert sorted(numbers) == list(range(7)) and len(_finished(r.study)) == 7
    again = tune(ts.NAME, tmp_path, trials=7, seed=1, progress=False)
    assert len(again.study.get_trials()) == 7  # nothing more to do
    assert again.stopped.startswith("7 trials finished")


def test_resume_with_other_settings_is_refused(tmp_path) -> None:
    tune(ts.NAME, tmp_path, trials=1, seed=1, progress=False)
    with pytest.raises(ValueError, match=r"^--seed: .*started with seed = 1, now 2"):
        tune(ts.NAME, tmp_path, trials=2, seed=2, progress=False)


def test_the_budget_stops_the_study(tmp_path) -> None:
    budget_s = 0.6  # room for ≥ 2 whole trials of 0.1 s burnt plus a trial's overhead
    r = tune(ts.NAME, tmp_path, trials=50, budget_cpu_h=budget_s / 3600, seed=0,
             options={"burn_cpu_s": 0.05, "steps": 2}, progress=False)
    assert r.stopped.startswith("CPU budget spent")
    n = len(r.study.get_trials())
    assert 2 <= n < 50
    spent = spent_cpu_s(r.study)
    last = max(r.study.get_trials(), key=lambda t: t.number).user_attrs["cpu_s"]
    assert spent >= budget_s and spent - last < budget_s  # stopped at the first trial past it
    table = pd.read_csv(tmp_path / "study.csv")
    assert table["cpu_s"].sum() == pytest.approx(spent)
    whole = table[table["cut"].isna()]
    assert len(whole) >= 2 and (whole["cpu_s"] >= 0.1 * 0.9).all()  # 2 steps × 0.05 s, measured
    assert set(table.loc[table["cut"].notna(), "state"]) <= {"PRUNED"}


def test_a_trial_whose_last_report_is_past_the_budget_is_kept(tmp_path) -> None:
    # one report per trial, each its last: the trial that crosses the budget completes
    r = tune(ts.NAME, tmp_path, trials=50, budget_cpu_h=0.3 / 3600, seed=0,
             options={"burn_cpu_s": 0.05, "steps": 1}, progress=False)
    assert r.stopped.startswith("CPU budget spent")
    trials = r.study.get_trials()
    assert 2 <= len(trials) < 50
    assert all(t.state == TrialState.COMPLETE and "cut" not in t.user_attrs for t in trials)
    # two reports: a trial past the budget at its first report is cut, not at its last
    r2 = tune(ts.NAME, tmp_path / "two", trials=50, budget_cpu_h=0.3 / 3600, seed=0,
              options={"burn_cpu_s": 0.05, "steps": 2}, progress=False)
    cut = [t for t in r2.study.get_trials() if t.user_attrs.get("cut")]
    assert all(len(t.intermediate_values) == 1 and t.state == TrialState.PRUNED for t in cut)


def test_patience_stops_a_converged_family(tmp_path) -> None:
    r = tune(ts.NAME, tmp_path, trials=200, patience=5, seed=0, prune=False, progress=False)
    done = sorted(_finished(r.study), key=lambda t: t.number)
    assert r.stopped.startswith("converged") and len(done) < 200
    best = r.study.best_trial.number
    assert [t.number for t in done if t.number > best] == list(range(best + 1, best + 6))


def test_the_pruner_stops_poor_trials(tmp_path) -> None:
    r = tune(ts.NAME, tmp_path, trials=20, seed=0, options={"steps": 3}, progress=False)
    pruned = [t for t in r.study.get_trials() if t.state == TrialState.PRUNED]
    assert pruned and all(len(t.intermediate_values) < 3 or t.user_attrs.get("cut")
                          for t in pruned)
    r2 = tune(ts.NAME, tmp_path / "off", trials=10, seed=0, prune=False, progress=False)
    assert all(t.state == TrialState.COMPLETE for t in r2.study.get_trials())


def test_outputs_table_plots_and_best(tmp_path) -> None:
    tune(ts.NAME, tmp_path, trials=6, seed=3, progress=False)
    table = pd.read_csv(tmp_path / "study.csv")
    assert list(table["trial"]) == list(range(6))
    assert {"trial", "state", "value", "cpu_s", "param_x"} <= set(table.columns)
    assert set(table["state"]) <= {"COMPLETE", "PRUNED"}
    md = (tmp_path / "study.md").read_text().splitlines()
    assert md[0].startswith("| trial | state | value | cpu_s") and len(md) == 2 + 6
    for name in ("history.png", "importance.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_validation_subset_is_seeded_and_from_validation() -> None:
    full = all_validation_trips()
    assert validation_trips() == tuple(full) and len(full) == 20
    a, b, c = validation_trips(5, 0), validation_trips(5, 0), validation_trips(5, 1)
    assert a == b and a != c and len(set(a)) == 5 and set(a) <= set(full)


def _cli(*args):
    return CliRunner().invoke(cli.app, [str(a) for a in args], prog_name="sleepcruise")


def test_cli_runs_a_study(tmp_path) -> None:
    r = _cli("tune", ts.NAME, "--out", tmp_path, "--trials", 3, "--no-progress")
    assert r.exit_code == 0, r.output
    assert "stopped: 3 trials finished" in r.output and "best trial" in r.output
    assert (tmp_path / "study.db").is_file()


def test_cli_help_explains_every_flag() -> None:
    r = CliRunner().invoke(cli.app, ["tune", "--help"], prog_name="sleepcruise",
                           env={"COLUMNS": "200"})
    assert r.exit_code == 0
    for flag in ("--out", "--trials", "--budget-cpu-h", "--validation-trips", "--storage",
                 "--seed", "--objective", "--space", "--option", "--patience", "--prune",
                 "--final", "--progress", "--config", "--map"):
        assert flag in r.output, flag


@pytest.mark.parametrize(("args", "names"), [
    (["nope"], ["family 'nope'", "allowed", "ppo-lstm", "actn"]),
    ([ts.NAME, "--space", "y=0:1"], ["--space y", "unknown parameter", "allowed: x"]),
    ([ts.NAME, "--space", "x=5:5"], ["--space x=5.0:5.0", "empty range"]),
    ([ts.NAME, "--space", "x=:5"], ["--space x=:5", "empty range"]),
    ([ts.NAME, "--space", "x=6:2"], ["--space x=6.0:2.0", "inverted range"]),
    ([ts.NAME, "--space", "x=0:500"], ["--space x=0.0:500.0", "outside the allowed range"]),
    ([ts.NAME, "--space", "x=abc:2"], ["--space x", "'abc' is not a number"]),
    ([ts.NAME, "--space", "x"], ["--space 'x'", "expected NAME=LOW:HIGH"]),
    ([ts.NAME, "--budget-cpu-h", "-1"], ["--budget-cpu-h = -1.0", "> 0"]),
    ([ts.NAME, "--budget-cpu-h", "0"], ["--budget-cpu-h = 0.0", "> 0"]),
    ([ts.NAME, "--trials", "0"], ["--trials = 0", "allowed 1 to"]),
    ([ts.NAME, "--validation-trips", "21"], ["--validation-trips = 21", "allowed 1 to 20"]),
    ([ts.NAME, "--option", "speed=3"], ["--option speed", "unknown option", "optimum"]),
    ([ts.NAME, "--option", "steps=0"], ["--option steps", "greater than or equal to 1"]),
    ([ts.NAME, "--objective", "fast"], ["objective = 'fast'", "paper", "whole_route"]),
    ([ts.NAME, "--patience", "0"], ["--patience = 0", ">= 1"]),
    (["mpc-osqp", "--space", "w_speed=1:2"], ["--space w_speed", "unknown parameter",
                                             "w_jerk"]),
    (["mpc-osqp", "--space", "level=3:12"], ["--space level=3.0:12.0", "outside"]),
    (["ppo-lstm", "--space", "lr=0.01:0.001"], ["--space lr=0.01:0.001", "inverted"]),
    (["ppo-mlp", "--space", "transformer_output_scale=0.1:0.5"],
     ["--space transformer_output_scale", "unknown parameter"]),
    (["ppo-lstm", "--option", "n_steps=4"], ["batch_size", "n_steps*n_envs = 4"]),
])
def test_bad_input_is_one_line_naming_it(tmp_path, args, names) -> None:
    out = tmp_path / "study"
    r = _cli("tune", *args, "--out", out, "--no-progress")
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    for name in names:
        assert name in lines[0], (name, lines[0])
    assert not (out / "study.db").exists()  # refused before any work


def test_a_killed_trial_cpu_still_counts() -> None:
    """The budget counts every trial's CPU time whatever its state (a killed trial's up to
    its last report): a study of trials with stored cpu_s adds them all."""

    class _T:
        def __init__(self, cpu):
            self.user_attrs = {"cpu_s": cpu} if cpu is not None else {}

    class _S:
        def get_trials(self, deepcopy=False):
            return [_T(1.5), _T(None), _T(2.0)]

    assert math.isclose(spent_cpu_s(_S()), 3.5)


def test_the_first_trial_scores_the_family_defaults_once(tmp_path) -> None:
    """A family's untuned point is the study's first trial (moved into the space: x = 12 is
    clipped to the range's 10), marked ``default`` in the table, and not queued again when
    the study resumes; the winner is then never below the defaults."""
    from dataclasses import replace

    from toolkit.tuning.registry import get_family, register_family

    name = "synthetic-defaults"
    try:
        get_family(name)
    except ValueError:
        register_family(replace(ts.FAMILY, name=name, defaults=lambda options: {"x": 12.0}))
    r = tune(name, tmp_path, trials=3, seed=0, progress=False)
    first = min(r.study.get_trials(), key=lambda t: t.number)
    assert first.params == {"x": 10.0} and first.user_attrs["default"] is True
    r = tune(name, tmp_path, trials=6, seed=0, progress=False)
    table = pd.read_csv(tmp_path / "study.csv")
    assert len(table) == 6 and table["default"].tolist() == [True] + [False] * 5
    assert r.study.best_value >= first.value
    assert json.loads((tmp_path / "best.json").read_text())["default"] is False
    # where the defaults are the optimum (x = 10 after clipping), best.json says the winner is
    # the defaults
    tune(name, tmp_path / "at", trials=2, seed=0, options={"optimum": 10.0}, progress=False)
    assert json.loads((tmp_path / "at" / "best.json").read_text())["default"] is True
    # the plain synthetic family declares no defaults: nothing is queued
    plain = tune(ts.NAME, tmp_path / "plain", trials=2, seed=0, progress=False)
    assert not any(t.user_attrs.get("default") for t in plain.study.get_trials())


def test_the_real_families_defaults_are_the_untuned_controllers() -> None:
    """PPO's default point is TrainConfig's (the paper's PPO; the entropy bonus 0 moved to the
    log range's floor, the minibatch the whole rollout); the MPCs' is MpcOptions's: its spec
    builds the same controller options as the bare ``mpc-osqp``."""
    from controllers.mpc.options import MpcOptions, weights_for_level
    from controllers.ppo.config import TrainConfig
    from toolkit.tuning.registry import get_family

    fam = get_family("ppo-transformer")
    opts = fam.make_options({})
    point = fam.space.nearest(fam.defaults(opts))
    cfg = TrainConfig.model_fields
    assert point == {"lr": cfg["lr"].default, "n_epochs": cfg["n_epochs"].default,
                     "batch_size": 20, "gamma": cfg["gamma"].default,
                     "gae_lambda": cfg["gae_lambda"].default,
                     "clip_range": cfg["clip_range"].default, "ent_coef": 1e-6,
                     "log_std_init": cfg["log_std_init"].default,
                     "transformer_output_scale": 1.0}
    mpc = get_family("mpc-osqp")
    point = mpc.space.nearest(mpc.defaults(None))
    base = MpcOptions()
    assert point["level"] == base.level and point["horizon_s"] == base.horizon_s
    weights = weights_for_level(base.level)
    assert all(point[k] == weights[k.removeprefix("w_")] for k in point if k.startswith("w_"))
    assert mpc.spec(point, None) == ("mpc-osqp:level=5,horizon=5,w_jerk=1,w_wrist=1,"
                                     "w_wake_l1=5,w_wake_l2=5,w_soft_l1=20,w_soft_l2=20")
    assert get_family("actn").defaults is None  # the grid scores every level anyway


def test_log_trials_prints_one_line_per_finished_trial(tmp_path, capsys) -> None:
    """Without a progress bar (a worker process), each finished trial is one line: its
    number, state, value and the CPU hours spent of the budget."""
    import re

    tune(ts.NAME, tmp_path, trials=3, seed=0, budget_cpu_h=1.0, progress=False,
         log_trials=True)
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("tune ")]
    assert len(lines) == 3
    pattern = r"tune synthetic: trial (\d) COMPLETE -?\d+\.\d{4}; \d\.\d{3} of 1 CPU h spent"
    assert [int(re.fullmatch(pattern, ln).group(1)) for ln in lines] == [0, 1, 2]
    tune(ts.NAME, tmp_path / "quiet", trials=2, seed=0, progress=False)
    assert "tune synthetic" not in capsys.readouterr().out
