"""The tuned constant baseline when its level is a paper baseline's (``BestFixed2=actn:2``
beside ``actn:2``): the runner refuses one controller twice, so the reproduction drives it
once and gives the alias the same rows — in the results table and in the bundle."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from toolkit import runner
from toolkit.report.bundle import BundleError, export_bundle, load_bundle
from toolkit.repro import lineup, results
from toolkit.repro.options import ReproOptions

ENV = {"route": {"length_m": 600.0, "checkpoint_spacing_m": 300.0}}  # two sections
#: Columns that are the machine's, not the trip's.
TIMING = {"wall_s", "decision_time_ms_mean", "decision_time_ms_max", "act_time_ms_mean",
          "solve_ms_median", "solve_ms_p95", "solve_ms_max"}


def test_drive_once_keeps_the_first_entry_and_maps_later_labels_to_it() -> None:
    specs = ["actn:2", "actn:8", "rand", "BestFixed2=actn:2",
             "mpc-osqp:level=5,horizon=6", "M=mpc-osqp:horizon=6,level=5"]
    driven, aliases = lineup.drive_once(specs)
    assert driven == ["actn:2", "actn:8", "rand", "mpc-osqp:level=5,horizon=6"]
    assert aliases == {"BestFixed2": "actn:2", "M": "mpc-osqp:level=5,horizon=6"}
    assert lineup.drive_once(["actn:2", "BestFixed3=actn:3"]) == (
        ["actn:2", "BestFixed3=actn:3"], {})


def test_alias_rows_are_what_a_second_drive_gives(tmp_path: Path) -> None:
    specs = ["actn:2", "actn:8", "BestFixed2=actn:2"]
    with pytest.raises(ValueError, match="is given twice"):
        runner.run_comparison(specs, [0, 3], [0], tmp_path / "refused", env_config=ENV,
                              workers=1, progress=False)
    driven, aliases = lineup.drive_once(specs)
    table = lineup.with_aliases(
        runner.run_comparison(driven, [0, 3], [0], tmp_path / "once", env_config=ENV,
                              workers=1, progress=False), specs, aliases)
    assert list(dict.fromkeys(table["controller"])) == ["actn:2", "actn:8", "BestFixed2"]
    alone = runner.run_comparison(["BestFixed2=actn:2"], [0, 3], [0], tmp_path / "alone",
                                  env_config=ENV, workers=1, progress=False)
    keep = [c for c in alone.columns if c not in TIMING | {"run"}]
    got = table[table["controller"] == "BestFixed2"].sort_values(["setting", "seed"])
    want = alone.sort_values(["setting", "seed"])
    pd.testing.assert_frame_equal(got[keep].reset_index(drop=True),
                                  want[keep].reset_index(drop=True))


def test_the_main_table_drives_a_duplicate_once_and_records_the_alias(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    driven: list[list[str]] = []

    def fake_comparison(ctrls, settings, seeds, out, **kw):
        driven.append(list(ctrls))
        return pd.DataFrame({"controller": [c.split("=")[0] for c in ctrls],
                             "setting": 0, "seed": 0, "accumulated_reward": 1.0})

    monkeypatch.setattr(runner, "run_comparison", fake_comparison)
    monkeypatch.setattr(lineup, "best_fixed_spec", lambda opts: "BestFixed2=actn:2")
    opts = ReproOptions(out=tmp_path, quick=True, protocols=(), oracle=False)
    table = results._build_results(opts)
    assert "BestFixed2=actn:2" not in driven[0] and "actn:2" in driven[0]
    assert list(table["controller"][:4]) == ["actn:2", "actn:8", "rand", "BestFixed2"]
    assert json.loads((opts.results_dir / results.ALIASES_FILE).read_text()) == {
        "BestFixed2": "actn:2"}


def test_bundle_takes_the_aliases_after_their_source_and_refuses_bad_ones(
        tmp_path: Path) -> None:
    run = tmp_path / "run"
    runner.run_comparison(["actn:2", "actn:8"], [0], [0], run, env_config=ENV, workers=1,
                          progress=False)
    kw = {"name": "t", "title": "t", "map_kind": "town07", "map_label": "generated",
          "command": "test"}
    out = export_bundle(tmp_path / "b", {"main": run}, aliases={"BestFixed2": "actn:2"}, **kw)
    bundle = load_bundle(out)
    assert list(dict.fromkeys(bundle.trips["controller"])) == ["actn:2", "BestFixed2", "actn:8"]
    assert bundle.manifest["aliases"] == {"BestFixed2": "actn:2"}
    a = bundle.trips[bundle.trips["controller"] == "actn:2"].drop(columns="controller")
    b = bundle.trips[bundle.trips["controller"] == "BestFixed2"].drop(columns="controller")
    pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True))
    with pytest.raises(BundleError, match=r"source controller\(s\) \['actn:5'\]"):
        export_bundle(tmp_path / "c", {"main": run}, aliases={"X": "actn:5"}, **kw)
    with pytest.raises(BundleError, match=r"label\(s\) \['actn:8'\] already there"):
        export_bundle(tmp_path / "c", {"main": run}, aliases={"actn:8": "actn:2"}, **kw)


def test_an_alias_driven_once_is_timed_once() -> None:
    """Where the time went counts an alias's trips once, under the controller driven."""
    from toolkit.report import document
    from toolkit.repro import tables

    df = pd.DataFrame({"controller": ["actn:2", "BestFixed2", "rand"],
                       "wall_s": [3.0, 3.0, 1.0]})
    assert tables.trip_seconds(df, ["BestFixed2"]) == {"actn:2": 3.0, "rand": 1.0}
    assert tables.trip_seconds(df) == {"actn:2": 3.0, "BestFixed2": 3.0, "rand": 1.0}

    class Stub:  # the two fields the timing table reads
        manifest = {"aliases": {"BestFixed2": "actn:2"}, "timing": {
            "total_wall_s": 60.0, "parts_wall_s": {}, "trip_seconds_per_controller":
                {"actn:2": 180.0, "BestFixed2": 180.0}}}

    parts = list(document._timing_table(Stub())["part"])
    assert parts == ["total", "trips of `actn:2` (CPU, summed)"]
