"""Training a population: ``sleepcruise train --each-seed / --each-setting`` writes one run
folder per member (loadable as ``ppo-<policy>:DIR/<member>``), refuses a second start without
``--resume`` and finishes at once with it; bad values are one line naming the flag; the
reproduction groups Fig. 3's pending seeds of a policy into one population
(:func:`toolkit.repro.training.plan_training`) and continues a stored one."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from toolkit import cli
from toolkit.repro import options as repro_options
from toolkit.repro import stages as repro_stages
from toolkit.repro import training as repro_training

SHORT_ENV = {"route": {"length_m": 1500.0}}
TINY = ("--iterations", "2", "--n-steps", "2")


def invoke(*args: object):
    return CliRunner().invoke(cli.app, [str(a) for a in args], prog_name="sleepcruise")


def one_line_error(result, *needles: str) -> str:
    """Exit 2, one ``error:`` line on stderr naming every needle, no traceback."""
    assert result.exit_code == 2, result.output
    err = result.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in err, err
    return err


@pytest.fixture(scope="module")
def env_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("env") / "env.json"
    path.write_text(json.dumps(SHORT_ENV))
    return path


@pytest.fixture(scope="module")
def population(tmp_path_factory: pytest.TempPathFactory, env_file: Path) -> Path:
    """Two mlp members (training seeds 0 and 1), 2 iterations, trained through the CLI."""
    out = tmp_path_factory.mktemp("pop") / "pop"
    r = invoke("train", "--policy", "mlp", "--each-seed", "0-1", *TINY, "--config", env_file,
               "--out", out)
    assert r.exit_code == 0, r.output
    for k in (0, 1):
        assert f"seed{k}: ppo-mlp:{out / f'seed{k}'}" in r.stdout
    return out


def test_each_seed_writes_one_loadable_run_folder_per_member(population: Path) -> None:
    from controllers import registry

    assert (population / "population.json").is_file()
    for k in (0, 1):
        run = population / f"seed{k}"
        cfg = json.loads((run / "train.json").read_text())
        assert cfg["seed"] == k and cfg["policy"] == "mlp" and cfg["iterations"] == 2
        assert cfg["env_config"]["route"]["length_m"] == 1500.0
        assert (run / "rewards.csv").is_file() and any((run / "logs").rglob("events.out.*"))
        ctrl = registry.make(f"ppo-mlp:{run}")
        assert ctrl.policy_kind == "mlp" and ctrl.metadata["seed"] == k


def test_second_start_needs_resume_and_resume_finishes_at_once(population: Path,
                                                               env_file: Path) -> None:
    args = ("train", "--policy", "mlp", "--each-seed", "0-1", *TINY, "--config", env_file,
            "--out", population)
    one_line_error(invoke(*args), "--out", "--resume", "population.json")
    model = population / "seed1" / "model" / "model.zip"
    before = model.stat().st_mtime_ns
    r = invoke(*args, "--resume")
    assert r.exit_code == 0, r.output
    assert f"seed1: ppo-mlp:{population / 'seed1'}" in r.stdout
    assert model.stat().st_mtime_ns == before  # finished: nothing trained, nothing rewritten
    # other members or configs than the stored population's are refused, naming --resume
    one_line_error(invoke("train", "--policy", "mlp", "--each-seed", "0-2", *TINY, "--config",
                          env_file, "--out", population, "--resume"), "--resume", "--each-seed")


def test_single_runs_and_populations_keep_to_their_folders(population: Path) -> None:
    # a single run into a population's folder, or resuming one member on its own: refused
    one_line_error(invoke("train", "--policy", "mlp", *TINY, "--out", population),
                   "population.json", "--each-seed")
    one_line_error(invoke("train", "--policy", "mlp", *TINY, "--out", population / "seed0",
                          "--resume"), "member of the population", str(population))
    # a population into a single run's folder: refused before any work
    single = population.parent / "single"
    single.mkdir()
    (single / "train.json").write_text(json.dumps({"policy": "mlp"}))
    one_line_error(invoke("train", "--policy", "mlp", "--each-seed", "0-1", *TINY,
                          "--out", single), "--out", "single training run")
    assert not (single / "population.json").exists()


def test_members_are_settings_times_seeds(tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """--each-setting × --each-seed: one member per pair, named setting<k>-seed<s>, each with
    its one setting (no pool); what train_population is given, without training."""
    import controllers.ppo.population as population

    calls: list[tuple[list, Path, bool]] = []
    monkeypatch.setattr(population, "train_population",
                        lambda members, out, *, resume, progress: calls.append(
                            (list(members), Path(out), resume)))
    out = tmp_path / "pop"
    r = invoke("train", "--policy", "mlp", "--each-setting", "0,5", "--each-seed", "1-2", *TINY,
               "--lr", "0.001", "--out", out)
    assert r.exit_code == 0, r.output
    ((members, got_out, resume),) = calls
    assert got_out == out and resume is False
    names = ["setting0-seed1", "setting0-seed2", "setting5-seed1", "setting5-seed2"]
    assert [m.name for m in members] == names
    assert [(m.config.setting, m.config.settings, m.config.seed) for m in members] == [
        (0, None, 1), (0, None, 2), (5, None, 1), (5, None, 2)]
    assert {m.config.lr for m in members} == {0.001}  # the other flags reach every member
    assert [ln.split(": ")[0] for ln in r.stdout.splitlines()[-4:]] == names
    calls.clear()
    r = invoke("train", "--policy", "mlp", "--each-setting", "3", "--seed", "4", *TINY,
               "--out", out)
    assert r.exit_code == 0, r.output
    assert [(m.name, m.config.seed) for m in calls[0][0]] == [("setting3", 4)]


@pytest.mark.parametrize(("args", "needles"), [
    (("--each-seed", "2-1"), ("--each-seed = '2-1'", "descending")),
    (("--each-seed", "0,0"), ("--each-seed = '0,0'", "repeated")),
    (("--each-seed", ""), ("--each-seed = ''", "empty", "allowed")),
    (("--each-seed", "a"), ("--each-seed = 'a'", "allowed")),
    (("--each-seed", "0-1", "--seed", "3"), ("--seed 3", "--each-seed 0-1", "not both")),
    (("--each-setting", "0,1", "--setting", "2"), ("--setting 2", "--each-setting 0,1")),
    (("--each-setting", "0", "--settings", "1,2"), ("--settings 1,2", "--each-setting 0")),
    (("--each-setting", "99999"), ("--each-setting = '99999'", "setting 99999", "9999")),
    (("--each-seed", "99999999999"), ("--each-seed = '99999999999'", "2147483647")),
])
def test_bad_population_flags_are_one_line(args: tuple[str, ...], needles: tuple[str, ...],
                                           tmp_path: Path) -> None:
    out = tmp_path / "never"
    one_line_error(invoke("train", "--policy", "mlp", *args, *TINY, "--out", out), *needles)
    assert not out.exists()


def test_help_tells_each_setting_from_settings() -> None:
    r = CliRunner().invoke(cli.app, ["train", "--help"], prog_name="sleepcruise",
                           env={"COLUMNS": "250"})
    text = " ".join(r.stdout.replace("│", " ").split())
    assert "--each-seed" in text and "--each-setting" in text
    assert "unlike --settings, which trains ONE agent" in text
    assert "not the trip pool's `seeds`" in text


# --- the reproduction: Fig. 3's seeds of a policy as one population -----------------------

def test_repro_groups_fig3_seeds_and_leaves_the_reused_seed_out(tmp_path: Path) -> None:
    """On the generated maps seed 0 is the shipped agent copied in: seeds 1 and 2 of each
    network are one population in <results>/fig3_runs/<policy>."""
    opts = repro_options.ReproOptions(out=tmp_path, oracle=False, map_kind="town07")
    jobs = repro_stages.pending_training(opts, ["fig3"])
    plan = repro_training.plan_training(jobs)
    assert all(isinstance(u, repro_training.PopulationJob) for u in plan)
    assert [(u.policy, u.out, [j.run.name for j in u.jobs], u.resume) for u in plan] == [
        (p, opts.results_dir / "fig3_runs" / p, ["seed1", "seed2"], False)
        for p in ("lstm", "transformer")]
    for u in plan:
        assert [j.run for j in u.jobs] == [repro_training.run_dir(opts.results_dir, u.policy, k)
                                           for k in (1, 2)]
        members = repro_training.population_members(u.jobs)
        assert [m.config.seed for m in members] == [1, 2]
        assert (u.out / "seed0" / "model" / "model.json").is_file()  # reused, not a member


def test_repro_generalisation_agents_stay_single_runs(tmp_path: Path) -> None:
    """LSTM-gen and TF-gen are different networks in one parent folder: two groups of one,
    each trained as a single run in its folder (the protocol's path)."""
    opts = repro_options.ReproOptions(out=tmp_path, quick=True)
    jobs = repro_stages.pending_training(opts, ["claims"])
    plan = repro_training.plan_training(jobs)
    assert plan == jobs and len(plan) == 2
    assert {j.run for j in plan} == {opts.results_dir / "protocols" / "generalisation" / p
                                     / "seed0" for p in ("lstm", "transformer")}


def _fig3_jobs(opts: repro_options.ReproOptions) -> list[repro_training.TrainJob]:
    return [j for j in repro_stages.pending_training(opts, ["fig3"]) if j.policy == "lstm"]


def test_repro_continues_a_stored_population_and_keeps_older_runs(tmp_path: Path) -> None:
    from controllers.ppo.population.members import population_record

    opts = repro_options.ReproOptions(out=tmp_path, quick=True, protocols=())
    jobs = _fig3_jobs(opts)
    out = opts.results_dir / "fig3_runs" / "lstm"
    out.mkdir(parents=True)
    # the population a killed repro left: the same members continue it
    record = population_record(repro_training.population_members(jobs))
    (out / "population.json").write_text(json.dumps(record))
    (unit,) = repro_training.plan_training(jobs)
    assert isinstance(unit, repro_training.PopulationJob) and unit.resume
    assert [j.run.name for j in unit.jobs] == ["seed0", "seed1"]
    # another population stored there (fewer seeds then): each job trains as a single run
    (out / "population.json").write_text(json.dumps({"members": record["members"][:1]}))
    assert repro_training.plan_training(jobs) == jobs
    # no population, seed 0 a single run begun earlier: it continues alone, seed 1 too
    (out / "population.json").unlink()
    (out / "seed0").mkdir()
    (out / "seed0" / "train.json").write_text("{}")
    assert repro_training.plan_training(jobs) == jobs


def test_repro_trains_and_resumes_a_population(tmp_path: Path) -> None:
    """A real 2-member mlp population through train_in_parallel; asked for one iteration
    more, the plan continues it from its checkpoint."""
    f3 = repro_options.Fig3Options(out=tmp_path, quick=True, n_steps=2, policies=("mlp",))
    jobs = [repro_training.TrainJob("mlp", repro_training.run_dir(tmp_path, "mlp", k), 2, k,
                                    False, f3) for k in (0, 1)]
    repro_training.train_in_parallel(jobs, workers=1)
    out = tmp_path / "fig3_runs" / "mlp"
    assert (out / "population.json").is_file()
    for k in (0, 1):
        meta = json.loads((out / f"seed{k}" / "model" / "model.json").read_text())
        assert meta["iterations"] == 2 and meta["population"]["member"] == f"seed{k}"
    more = [repro_training.TrainJob(j.policy, j.run, 3, j.seed, True, f3) for j in jobs]
    (unit,) = repro_training.plan_training(more)
    assert isinstance(unit, repro_training.PopulationJob) and unit.resume
    repro_training.train_in_parallel(more, workers=1)
    for k in (0, 1):
        meta = json.loads((out / f"seed{k}" / "model" / "model.json").read_text())
        assert meta["iterations"] == 3 and meta["resumed_from_iteration"] == 2
