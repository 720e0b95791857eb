"""The population benchmark (issue 21): ``bench_population`` and ``sleepcruise bench train
--population``. Not timed tests: the structure of the result and the relationships between
its figures, on tiny runs (mlp, 4 iterations, a pool of 3 trips)."""

from __future__ import annotations

import json
import math

import pytest
from typer.testing import CliRunner

from toolkit import cli
from toolkit.bench import train as bench
from toolkit.bench.train import (
    PAPER_ENV_STEPS,
    PAPER_ITERATIONS,
    bench_population,
    parse_populations,
)

TINY = {"iterations": 4, "warmup": 1, "pool_size": 3}
FIGURES = ("members", "seconds_per_member_for_paper_schedule", "env_floor_s_for_paper_schedule",
           "ratio_to_env_floor", "rollout_s_per_iteration", "update_s_per_iteration",
           "env_s_per_iteration", "iterations", "target_ratio", "meets_target")


def invoke(*args: str):
    return CliRunner().invoke(cli.app, [str(a) for a in args], prog_name="sleepcruise")


@pytest.fixture(scope="module")
def result() -> dict:
    return bench_population(("mlp",), (1, 2), **TINY)


def test_layout_per_policy_and_population(result: dict) -> None:
    assert set(result) == {"mlp", "map", "_machine"}
    assert result["map"]["kind"] == "town07"  # the engine's default env: the generated map
    assert set(result["mlp"]) == {"1", "2"}
    for k, r in result["mlp"].items():
        assert set(FIGURES) <= set(r), sorted(set(FIGURES) - set(r))
        assert r["members"] == int(k) and r["iterations"] == TINY["iterations"]
        assert r["iterations_timed"] == TINY["iterations"] - TINY["warmup"]
        assert r["target_ratio"] == 1.5 and isinstance(r["meets_target"], bool)
    machine = result["_machine"]
    assert machine["torch_threads"] == 1 and machine["cpu_count"] >= 1
    assert len(machine["load_average"]) == 3 and machine["populations"] == [1, 2]
    json.dumps(result)  # JSON as it is


def test_figures_are_consistent(result: dict) -> None:
    for k, r in result["mlp"].items():
        members = int(k)
        per_member = r["seconds_per_member_for_paper_schedule"]
        assert per_member > 0 and math.isfinite(per_member)
        assert r["env_step_s_median"] > 0
        assert r["env_floor_s_for_paper_schedule"] == pytest.approx(
            PAPER_ENV_STEPS * r["env_step_s_median"])
        assert PAPER_ENV_STEPS == 40_000
        assert r["ratio_to_env_floor"] == pytest.approx(
            per_member / r["env_floor_s_for_paper_schedule"])
        assert r["meets_target"] == (r["ratio_to_env_floor"] <= r["target_ratio"])
        cpu_floor = r["env_floor_cpu_s_for_paper_schedule"]
        assert cpu_floor > 0 and r["ratio_to_env_floor_cpu"] == pytest.approx(
            per_member / cpu_floor)
        # per member: the population's seconds per iteration over K
        assert per_member == pytest.approx(PAPER_ITERATIONS * r["cpu_s_per_iteration"] / members)
        parts = (r["rollout_s_per_iteration"] + r["update_s_per_iteration"]
                 + r["log_s_per_iteration"])
        assert r["cpu_s_per_iteration"] == pytest.approx(parts)
        assert r["rollout_s_per_iteration"] > 0 and r["update_s_per_iteration"] > 0
        assert r["env_s_per_iteration"] > 0
        # every member's env steps of the timed iterations, 20 sections each
        assert r["env_steps_timed"] == members * r["n_steps"] * r["iterations_timed"]
        assert r["pool_trips_warmed"] == TINY["pool_size"]


def test_every_pool_trip_is_warmed_before_timing(monkeypatch: pytest.MonkeyPatch) -> None:
    """The pre-pass resets an env once to each trip of the pool (the route cache is by trip),
    once for a population whose members share the pool."""
    from controllers.ppo.config import make_train_config

    seen: list[int] = []
    real_reset = bench.SleepCruiseEnv.reset

    def reset(self, *args, **kwargs):
        seen.append(int(kwargs["options"]["trip_seed"]))
        return real_reset(self, *args, **kwargs)

    monkeypatch.setattr(bench.SleepCruiseEnv, "reset", reset)
    configs = [make_train_config("mlp", seed=s, data_regime="pool", pool_size=3)
               for s in (0, 1)]
    assert bench._warm_route_cache(configs) == 3
    assert sorted(seen) == sorted(int(s) for s in configs[0].pool_seeds())


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"populations": (0,)}, "populations"),
    ({"populations": (65,)}, "1..64"),
    ({"policies": ("cnn",)}, "cnn"),
    ({"iterations": 3, "warmup": 3}, "iterations > warmup"),
])
def test_bad_arguments_are_refused(kwargs: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
        bench_population(**{"policies": ("mlp",), **TINY, **kwargs})


def test_parse_populations() -> None:
    assert parse_populations("4") == (4,)
    assert parse_populations("1, 2,4,8,16") == (1, 2, 4, 8, 16)
    for bad in ("0", "-2", "65", "x", "2.5", "", "1,,2", "4,4"):
        with pytest.raises(ValueError, match="--population"):
            parse_populations(bad)


@pytest.mark.parametrize(("value", "needle"), [
    ("0", "0 is out of range"), ("-3", "-3 is out of range"), ("65", "65 is out of range"),
    ("two", "'two' is not an integer"), ("1.5", "'1.5' is not an integer"),
    ("4,4", "4 repeated"),
])
def test_cli_refuses_bad_population(value: str, needle: str) -> None:
    r = invoke("bench", "train", f"--population={value}", "--policies", "mlp", "--json")
    assert r.exit_code == 2, r.output
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in err
    assert "--population" in err and repr(value) in err and needle in err and "1..64" in err
    assert r.stdout == ""  # refused before any work


def test_cli_population_json_and_table() -> None:
    r = invoke("bench", "train", "--population", "1,2", "--policies", "mlp",
               "--iterations", "3", "--json")
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert set(res) == {"mlp", "map", "_machine"} and set(res["mlp"]) == {"1", "2"}
    assert res["map"]["kind"] == "carla-town07"  # --map's default
    for k, fig in res["mlp"].items():
        assert fig["members"] == int(k) and fig["iterations"] == 3 and fig["warmup"] == 2
        assert fig["seconds_per_member_for_paper_schedule"] > 0
    r = invoke("bench", "train", "--population", "1", "--policies", "mlp", "--iterations", "2")
    assert r.exit_code == 0, r.output
    lines = r.stdout.strip().splitlines()
    assert lines[0].split()[:3] == ["policy", "K", "s/member"]
    assert lines[1].split()[:2] == ["mlp", "1"] and "paper schedule" in lines[-1]


def test_cli_help_names_the_flag() -> None:
    r = CliRunner().invoke(cli.app, ["bench", "train", "--help"], prog_name="sleepcruise",
                           env={"COLUMNS": "250"})
    assert r.exit_code == 0, r.output
    text = " ".join(r.stdout.replace("│", " ").split())
    assert "--population" in text and "population sizes K" in text


def test_module_entry_point(capsys: pytest.CaptureFixture[str]) -> None:
    bench.main(["--population", "1", "--policies", "mlp", "--iterations", "2", "--warmup", "1",
                "--pool-size", "2"])
    res = json.loads(capsys.readouterr().out)
    assert res["mlp"]["1"]["members"] == 1 and res["_machine"]["pool_size"] == 2
    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--population", "0"])
    assert exit_info.value.code == 2
    assert "--population = '0'" in capsys.readouterr().err


def test_stacking_bench_times_the_three_ways() -> None:
    from toolkit.bench.stacking import bench_stacking

    res = bench_stacking(("mlp",), members=2, repeats=2)
    row = res["mlp"]
    assert row["members"] == 2 and row["batch_per_member"] == 20
    for way in ("stacked_s", "vmap_s", "sequential_s"):
        assert 0 < row[way] < 5.0, (way, row[way])


def test_cli_stacking_refuses_an_unknown_policy() -> None:
    from typer.testing import CliRunner

    from toolkit.cli import app

    result = CliRunner().invoke(app, ["bench", "stacking", "--policies", "gru"])
    assert result.exit_code == 2
    assert "--policies = 'gru'" in result.output


def test_repro_training_bench_builds_the_reproductions_jobs(tmp_path) -> None:
    from toolkit.bench.repro_training import training_jobs
    from toolkit.repro.training import PopulationJob, plan_training

    jobs = training_jobs(tmp_path, iterations=7)
    # Fig. 3's three seeds and the generalisation agents' three seeds, of both networks
    assert len(jobs) == 12 and {j.iterations for j in jobs} == {7}
    kinds = sorted((j.policy, j.run.parent.parent.name) for j in jobs)
    assert kinds.count(("lstm", "fig3_runs")) == 3 and kinds.count(("lstm", "generalisation")) == 3
    assert kinds.count(("transformer", "fig3_runs")) == 3
    plan = plan_training(jobs)
    populations = [u for u in plan if isinstance(u, PopulationJob)]
    assert sorted(len(u.jobs) for u in populations) == [3, 3, 3, 3]
    assert len(plan) == 4  # one population per network and protocol
