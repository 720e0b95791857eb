"""Sensitivity of the baseline claims: one row per claim, one column per variant, valid
verdicts, the figure on disk; variants' configs and profile files."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from analysis.claims import VERDICTS
from envs.vehicle.profiles import get_profile
from toolkit import sensitivity as sens
from toolkit.cli import app

TINY = {"route": {"length_m": 600.0}}


def test_variant_configs(tmp_path: Path) -> None:
    v = {x.name: x for x in sens.get_variants()}
    assert sens.variant_names()[0] == "default"
    assert sens.variant_config(v["wake-1.5"], TINY, tmp_path)["sleep"]["threshold_mps2"] == 1.5
    assert sens.variant_config(v["sleep-vdv"], None, tmp_path)["sleep"]["model"] == "vdv"
    cfg = sens.variant_config(v["ramps-below-wake"], TINY, tmp_path)
    assert cfg["route"]["length_m"] == 600.0
    prof = get_profile(cfg["autopilot"]["profile"])
    for level in range(11):
        p = prof.params(level)
        assert p.max_accel_mps2 <= 1.5 + 1e-12 and p.curve_lat_accel_mps2 <= 1.8 + 1e-12
    assert json.loads(Path(cfg["autopilot"]["profile"]).read_text())["speed_factor"] == [1.0, 1.15]
    with pytest.raises(ValueError, match="unknown variant"):
        sens.get_variants(["nope"])


def test_sensitivity_table_and_figure(tmp_path: Path) -> None:
    from toolkit.protocol import get_split

    test = get_split("test")
    opts = sens.SensitivityOptions(out=tmp_path, settings=test.settings[:2],
                                   seeds=test.seeds[:2], env=TINY,
                                   variants=("default", "ramps-below-wake"), workers=1,
                                   n_boot=200, progress=False)
    table = sens.run_sensitivity(opts)
    assert list(table.columns) == ["default", "ramps-below-wake"]
    assert len(table) == 4 and table.index.is_unique
    assert set(table.to_numpy().ravel()) <= set(VERDICTS)
    saved = pd.read_csv(tmp_path / "sensitivity.csv", index_col="claim")
    assert saved.equals(table)
    assert (tmp_path / "fig_sensitivity.png").stat().st_size > 0
    assert (tmp_path / "fig_sensitivity.pdf").is_file()
    assert (tmp_path / "ramps-below-wake" / "claims.csv").is_file()
    assert "| claim | default | ramps-below-wake |" in (tmp_path / "sensitivity.md").read_text()
    # the CLI resumes from disk (on the map the study ran on) and prints the table
    r = CliRunner().invoke(app, ["sensitivity", "--out", str(tmp_path), "--variants",
                                 "default", "--settings",
                                 ",".join(map(str, test.settings[:2])),
                                 "--seeds", ",".join(map(str, test.seeds[:2])),
                                 "--workers", "1", "--n-boot", "200", "--config",
                                 str(_tiny_config(tmp_path)), "--map", "town07"])
    assert r.exit_code == 0, r.output
    assert "| claim | default |" in r.output


def _tiny_config(tmp_path: Path) -> Path:
    p = tmp_path / "tiny.json"
    p.write_text(json.dumps(TINY))
    return p


def test_cli_refuses_unknown_variant(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["sensitivity", "--out", str(tmp_path), "--variants", "nope"])
    assert r.exit_code == 2 and "unknown variant" in r.output
