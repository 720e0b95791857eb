"""Results bundles and ``sleepcruise report``: the bundle's round trip and its refusals, the
report's tables on a constructed table, the whole-route objective's pricing of a wake-up,
the HTML page, and the README's results blocks against the shipped bundles."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from analysis.metrics import whole_route_return
from envs.gym.reward import DEFAULT_WAKE_PENALTY, objective_return
from toolkit.cli.app import app
from toolkit.report import document, tables
from toolkit.report.bundle import (
    BUNDLE_BUDGET_BYTES,
    SHIPPED_ROOT,
    TRIPS_FILE,
    BundleError,
    bundles_size_bytes,
    export_bundle,
    load_bundle,
)
from toolkit.repro import lineup

ROOT = Path(__file__).resolve().parents[1]
N_SECTIONS = 20


def _trips(rng: np.random.Generator, n_settings: int = 4, n_seeds: int = 5) -> pd.DataFrame:
    """A constructed results table: baselines, an MPC, an agent over three training seeds
    and the three bounds, each controller a level of return and wake-up probability."""
    controllers = {  # label → (mean reward per section, wake probability)
        "actn:2": (0.10, 0.05), "actn:8": (0.02, 0.95), "rand": (0.03, 0.9),
        "BestFixed3": (0.12, 0.2), "mpc-osqp:level=5": (0.13, 0.3),
        "LSTM": (0.12, 0.2), "LSTM.seed1": (0.10, 0.1), "LSTM.seed2": (0.14, 0.3),
        "Bound-clairvoyant": (0.2, 0.9), "Bound-whole_route": (0.18, 0.1),
        "Bound-late": (0.08, 0.0),
    }
    rows = []
    for label, (r_mean, p_wake) in controllers.items():
        for k in range(n_settings):
            for s in range(1000, 1000 + n_seeds):
                woke = bool(rng.random() < p_wake)
                wake_section = int(rng.integers(N_SECTIONS)) if woke else -1
                route = float(N_SECTIONS * r_mean + rng.normal(0, 0.2))
                paper = route * (wake_section + 1) / N_SECTIONS if woke else route
                late = float(abs(rng.normal(1.0 - 3 * r_mean, 0.05)))
                rows.append({
                    "controller": label, "spec": f"{label}=x:/abs/run/{label}",
                    "setting": k, "seed": s, "late_rate": late, "late_rate_route": late,
                    "woke": woke, "wake_section": wake_section, "wake_count": int(woke),
                    "rel_max_movement": float(rng.uniform(0.5, 1.2)),
                    "accumulated_reward": paper, "accumulated_reward_route": route,
                    "n_sections": N_SECTIONS, "rms_jerk_mps3": float(rng.uniform(0.3, 1.0)),
                    "iso_awv_mps2": 0.3, "wall_s": 1.0,
                })
    return pd.DataFrame(rows)


def _run_folder(path: Path, df: pd.DataFrame) -> Path:
    path.mkdir(parents=True)
    df.to_parquet(path / "results.parquet")
    (path / "manifest.json").write_text(json.dumps({"controllers": list(df.controller.unique()),
                                                    "specs": list(df.spec.unique()),
                                                    "seeds": [1000], "versions": {"x": "1"}}))
    return path


def test_a_wake_up_costs_the_same_in_the_first_and_the_last_section() -> None:
    rewards = np.full(N_SECTIONS, 0.2)
    first, last = np.zeros(N_SECTIONS, bool), np.zeros(N_SECTIONS, bool)
    first[0], last[-1] = True, True
    whole_first = objective_return(rewards, first, "whole_route")
    whole_last = objective_return(rewards, last, "whole_route")
    assert whole_first == pytest.approx(whole_last)
    assert whole_first == pytest.approx(4.0 - DEFAULT_WAKE_PENALTY)
    # the paper's return charges the early wake-up 19 sections and the late one nothing
    assert objective_return(rewards, first, "paper") == pytest.approx(0.2)
    assert objective_return(rewards, last, "paper") == pytest.approx(4.0)
    # the same through a results table of two such trips
    table = pd.DataFrame({"accumulated_reward_route": [4.0, 4.0], "wake_count": [1, 1],
                          "late_rate_route": [0.1, 0.1]})
    assert whole_route_return(table).tolist() == pytest.approx([2.5, 2.5])
    assert whole_route_return(table, 3.0).tolist() == pytest.approx([1.0, 1.0])
    with pytest.raises(ValueError, match="objective = 'late'"):
        objective_return(rewards, first, "late")


def test_bundle_round_trip_is_exact_deterministic_and_relative(tmp_path: Path) -> None:
    df = _trips(np.random.default_rng(0))
    run = _run_folder(tmp_path / "abs" / "run", df.assign(
        spec=df["spec"].str.replace("/abs/run", str(tmp_path / "abs" / "run"))))
    kwargs = dict(name="t", title="T", map_kind="town07", map_label="generated",
                  command="sleepcruise repro")
    a = export_bundle(tmp_path / "b1", {"main": run}, **kwargs)
    b = export_bundle(tmp_path / "b2", {"main": run}, **kwargs)
    assert (a / TRIPS_FILE).read_bytes() == (b / TRIPS_FILE).read_bytes()
    assert not list(tmp_path.glob(".*partial"))
    bundle = load_bundle(a)
    assert bundle.name == "t" and bundle.map_label == "generated"
    assert not bundle.trips["spec"].str.contains(str(tmp_path)).any()
    assert bundle.trips["spec"].str.startswith(tuple(df["controller"])).all()
    for col in ("accumulated_reward", "late_rate", "rel_max_movement"):
        np.testing.assert_array_equal(bundle.trips[col].to_numpy(), df[col].to_numpy())
    assert bundle.trips["woke"].dtype == bool
    assert bundle.manifest["runs"]["main"]["versions"] == {"x": "1"}
    # the run's own manifest names its agents by path too: relative like the trip table
    assert str(tmp_path) not in json.dumps(bundle.manifest)
    assert any("<run>" in s for s in bundle.manifest["runs"]["main"]["specs"])


def test_bundle_refusals_name_the_file_and_the_fault(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="no such folder"):
        load_bundle(tmp_path / "none")
    run = _run_folder(tmp_path / "run", _trips(np.random.default_rng(1), 2, 2))
    out = export_bundle(tmp_path / "b", {"main": run}, name="t", title="T", map_kind="town07",
                        map_label="g", command="c")
    manifest = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({**manifest, "bundle_format": 99}))
    with pytest.raises(BundleError, match="bundle_format = 99"):
        load_bundle(out)
    (out / "manifest.json").write_text(json.dumps(manifest))
    pd.DataFrame({"controller": ["a"]}).to_csv(out / TRIPS_FILE, compression="gzip")
    with pytest.raises(BundleError, match=r"lacks column\(s\)"):
        load_bundle(out)
    with pytest.raises(BundleError, match="more than one run"):
        export_bundle(tmp_path / "c", {"main": run, "again": run}, name="t", title="T",
                      map_kind="town07", map_label="g", command="c")


def test_a_bundle_is_one_run_of_another(tmp_path: Path) -> None:
    """A bundle's folder as a run of a new bundle: the selected controllers' records come
    over unchanged, and the new manifest names the bundle they came from."""
    df = _trips(np.random.default_rng(2), 2, 2)
    first = export_bundle(tmp_path / "b1", {"main": _run_folder(tmp_path / "run", df)},
                          name="first", title="T", map_kind="town07", map_label="g",
                          command="sleepcruise repro")
    other = _run_folder(tmp_path / "run2", df[df.controller == "actn:2"].assign(
        controller="new", spec="new=actn:2"))
    keep = {"LSTM": "LSTM", "LSTM.seed1": "LSTM.seed1"}
    second = load_bundle(export_bundle(
        tmp_path / "b2", {"budget": other, "main": first}, select={"main": keep},
        name="second", title="T2", map_kind="town07", map_label="g", command="c2"))
    assert list(dict.fromkeys(second.trips["controller"])) == ["new", "LSTM", "LSTM.seed1"]
    got = second.trips[second.trips["controller"] == "LSTM.seed1"]
    want = df[df["controller"] == "LSTM.seed1"]
    np.testing.assert_array_equal(got["accumulated_reward"].to_numpy(),
                                  want["accumulated_reward"].to_numpy())
    assert set(second.trips["run"]) == {"budget", "main"}
    assert second.manifest["runs"]["main"]["bundle"] == "first"
    assert second.manifest["runs"]["main"]["command"] == "sleepcruise repro"


def test_report_tables_pool_training_seeds_and_score_both_objectives() -> None:
    trips = _trips(np.random.default_rng(2))
    main = tables.main_table(trips, "paper", n_boot=500)
    rows = main.set_index("controller")
    assert "`LSTM.seed1`" not in rows.index and rows.loc["`LSTM`", "seeds"] == "3"
    assert rows.loc["`LSTM`", "trips"] == "20" and rows.loc["`actn:2`", "seeds"] == "—"
    # the bound of the objective is the last row; the other objectives' bounds are left out
    assert list(rows.index)[-1] == "`Bound-clairvoyant`"
    assert "`Bound-whole_route`" not in rows.index
    lstm_mean = float(rows.loc["`LSTM`", "episode return (paper) [95 % CI]"].split()[0])
    assert lstm_mean == pytest.approx(trips[trips.controller.str.startswith("LSTM")]
                                      ["accumulated_reward"].mean(), abs=0.005)
    whole = tables.main_table(trips, "whole_route", n_boot=500).set_index("controller")
    assert list(whole.index)[-1] == "`Bound-whole_route`"
    want = whole_route_return(trips[trips.controller == "actn:8"]).mean()
    assert float(whole.loc["`actn:8`", "whole-route return [95 % CI]"].split()[0]) == \
        pytest.approx(want, abs=0.005)
    seeds = tables.per_seed_table(trips)
    assert list(seeds["training seed"]) == ["0", "1", "2"]
    bounds = tables.bounds_table(trips)
    assert list(bounds["objective"]) == ["paper", "whole_route", "late"]
    verdicts = tables.verdict_table(trips, n_boot=300)
    assert set(verdicts["objective"]) == {"paper", "whole_route"}
    assert set(verdicts["verdict"]) <= {"holds", "refuted", "undecided"}
    penalty = tables.penalty_table(trips)
    assert len(penalty) == len(tables.PENALTIES)


def test_bound_labels_are_the_lineups() -> None:
    assert list(tables.BOUND_LABELS.values()) == list(lineup.BOUND_SPECS)
    assert lineup.BOUND_SPECS["Bound-whole_route"].endswith("objective=whole_route")


def test_report_command_writes_tables_and_a_self_contained_page(tmp_path: Path) -> None:
    run = _run_folder(tmp_path / "run", _trips(np.random.default_rng(3), 3, 3))
    bundle = export_bundle(tmp_path / "bundle", {"main": run}, name="t", title="T",
                           map_kind="town07", map_label="generated", command="c")
    out = tmp_path / "report"
    result = CliRunner().invoke(app, ["report", str(bundle), "--out", str(out),
                                      "--n-boot", "300"])
    assert result.exit_code == 0, result.output
    assert (out / "t" / "main.md").read_text().startswith("| controller |")
    page = (out / "report.html").read_text()
    assert "<table>" in page and "data:image/png;base64," in page
    assert not re.search(r"(src|href)=['\"]https?:", page)  # nothing from the network
    bad = CliRunner().invoke(app, ["report", str(tmp_path / "nope")])
    assert bad.exit_code == 2 and "no such folder" in bad.output


def test_readme_blocks_round_trip(tmp_path: Path) -> None:
    run = _run_folder(tmp_path / "run", _trips(np.random.default_rng(4), 2, 3))
    bundle = load_bundle(export_bundle(tmp_path / "bundle", {"main": run}, name="t",
                                       title="T", map_kind="town07", map_label="g",
                                       command="c"))
    readme = tmp_path / "README.md"
    readme.write_text("x\n<!-- report:t/bounds -->\nstale\n<!-- /report -->\ny\n")
    blocks = document.readme_blocks([bundle], n_boot=300)
    assert set(document.readme_drift(readme, [bundle], blocks)) == {"t/bounds"}
    assert document.update_readme(readme, [bundle], blocks) == ["t/bounds"]
    assert document.readme_drift(readme, [bundle], blocks) == {}
    assert readme.read_text().startswith("x\n<!-- report:t/bounds -->\n| bound |")
    # empty blocks side by side: each is its own block, the text between them stays
    readme.write_text("a\n<!-- report:t/bounds -->\n<!-- /report -->\nmiddle\n"
                      "<!-- report:t/penalty -->\n<!-- /report -->\nz\n")
    assert document.update_readme(readme, [bundle], blocks) == ["t/bounds", "t/penalty"]
    text = readme.read_text()
    assert "\nmiddle\n" in text and text.endswith("<!-- /report -->\nz\n")
    assert document.readme_drift(readme, [bundle], blocks) == {}
    readme.write_text("<!-- report:t/nothing -->\n\n<!-- /report -->\n")
    with pytest.raises(ValueError, match="name no table"):
        document.update_readme(readme, [bundle], blocks)


def _shipped() -> list[Path]:
    return sorted(p for p in (ROOT / SHIPPED_ROOT).glob("*") if (p / TRIPS_FILE).is_file())


def test_shipped_bundles_stay_under_the_size_budget() -> None:
    assert _shipped(), f"no bundle shipped under {SHIPPED_ROOT}"
    assert bundles_size_bytes(ROOT / SHIPPED_ROOT) <= BUNDLE_BUDGET_BYTES


#: The documents whose results tables are report blocks (README first).
REPORTED_DOCS = ("README.md", "docs/results.md")


def test_readme_results_tables_are_what_report_prints_for_the_shipped_bundles() -> None:
    from toolkit.repro.options import REPRO_MAP

    bundles = [load_bundle(p) for p in _shipped()]
    readme = (ROOT / "README.md").read_text()
    keys = re.findall(r"<!-- report:([\w./-]+) -->", readme)
    # every shipped bundle is shown somewhere (the README is a door: some only in results.md)
    shown = {k.split("/")[0] for doc in REPORTED_DOCS
             for k in re.findall(r"<!-- report:([\w./-]+) -->", (ROOT / doc).read_text())}
    assert shown == {b.name for b in bundles}
    assert REPRO_MAP in {k.split("/")[0] for k in keys}
    # the headline tables come from the reproduction's own map, and come first
    # (the equal-budget verdict first where its bundle is shipped)
    names = {b.name for b in bundles}
    budget = f"{REPRO_MAP}-budget"
    assert keys[0] == (f"{budget}/budget" if budget in names else f"{REPRO_MAP}/main")
    headline = [k for k in keys if k.split("/")[1] == "main"]
    assert headline[0] == f"{REPRO_MAP}/main"
    assert {b.manifest["map_kind"] for b in bundles if b.name == REPRO_MAP} == {REPRO_MAP}
    blocks = document.readme_blocks(bundles)  # computed once for both documents
    for doc in REPORTED_DOCS:
        drift = document.readme_drift(ROOT / doc, bundles, blocks)
        assert not drift, f"{doc}: blocks differ from `sleepcruise report`: {sorted(drift)}"


def test_bench_oracle_takes_every_objective_and_refuses_others() -> None:
    result = CliRunner().invoke(app, ["bench", "oracle", "--objective", "late_route"])
    assert result.exit_code == 2
    assert "--objective = 'late_route': allowed reward, late, whole_route" in result.output
