"""No silent section cut-off (docs/robustness.md#no-silent-cut-off).

A section ends early only on a deadlock (the ego did not advance 1 m in 300 s of simulated
time) or at its time wall, ``sim.max_section_time_s`` + 10 × its ETA; every early end is the
section table's ``end_reason``, counted by the ``early_ends`` / ``early_end`` metrics and
warned about in one line.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import envs.sim.backend as backend_module
from analysis.metrics import trip_metrics
from analysis.stats import controller_summary
from envs import kernel as K
from envs.config import make_env_config
from envs.gym.env import SleepCruiseEnv
from envs.gym.record import EARLY_END_REASONS, END_REASONS, SECTION_FIELDS, TripRecord
from envs.sim.backend import (
    DEADLOCK_PROGRESS_M,
    DEADLOCK_WINDOW_S,
    WALL_ETA_FACTOR,
    section_wall_s,
)
from toolkit.early_end import results_warning, trip_warning
from toolkit.soak import draw_overrides, reproduce, still_moving

THRESH = 2.0  # m/s², the wake threshold


class Standstill:
    """A low-level controller that holds the car at a standstill (brakes, every 0.5 s)."""

    period_s = 0.5
    compiled = False

    def reset(self, *, seed: int | None = None) -> None:
        """Nothing to reset."""

    def command(self, ctx: object) -> float:
        """-2 m/s²: the car never leaves its checkpoint."""
        return -2.0


def _drive(env: SleepCruiseEnv, levels: list[float] | float, seed: int) -> pd.DataFrame:
    """Drive one trip (a level per section, or one level for all); its section table."""
    env.reset(options={"trip_seed": seed})
    done, k = False, 0
    while not done:
        level = levels[k] if isinstance(levels, list) else levels
        _, _, term, trunc, _ = env.step(np.array([level]))
        done, k = term or trunc, k + 1
    return env.trip_record().sections


def test_reasons_agree_with_the_kernel_and_the_wall_formula() -> None:
    assert set(K.STOP_NAMES) - {"period"} <= set(END_REASONS)
    assert set(EARLY_END_REASONS) == {"deadlock", "time_wall"}
    assert K.STOP_NAMES[K.STOP_DEADLOCK] == "deadlock"
    assert K.STOP_NAMES[K.STOP_TIMEOUT] == "time_wall"
    assert "end_reason" in SECTION_FIELDS and "timeout" in SECTION_FIELDS
    assert section_wall_s(900.0, 643.2) == pytest.approx(900.0 + WALL_ETA_FACTOR * 643.2)
    assert section_wall_s(900.0, float("nan")) == 900.0
    assert DEADLOCK_WINDOW_S < 900.0  # a stuck section ends before the default wall


def test_long_section_reaches_its_checkpoint() -> None:
    """A 6 km section at level 5 (the issue: cut at ATA 900 s, 4.7 of 6 km, late rate 0.40):
    it now arrives, well after 900 s, with no early end."""
    env = SleepCruiseEnv(route__checkpoint_spacing_m=6000.0, route__length_m=6000.0)
    sec = _drive(env, 5.0, seed=0)
    assert len(sec) == 1
    row = sec.iloc[0]
    assert row["end_reason"] in ("checkpoint", "route_end")
    assert not row["timeout"]
    assert row["ata_s"] > 1000.0  # the old wall cut it at 900.0 s
    assert env.backend.last_result.ticks["position_m"][-1] >= row["end_m"]
    assert trip_warning(sec) is None


def test_a_standstill_ends_as_deadlock_after_the_window() -> None:
    env = SleepCruiseEnv(route__length_m=600.0, route__checkpoint_spacing_m=300.0)
    env.set_low_level(Standstill())
    sec = _drive(env, 5.0, seed=1)
    assert len(sec) == 1  # the early end truncates the trip
    row = sec.iloc[0]
    assert row["end_reason"] == "deadlock" and row["timeout"]
    ticks = env.backend.last_result.ticks
    assert ticks["time_s"][-1] == pytest.approx(DEADLOCK_WINDOW_S, abs=0.6)
    assert ticks["position_m"][-1] < DEADLOCK_PROGRESS_M
    line = trip_warning(sec)
    assert line is not None and line.startswith("warning: 1 section ended early")
    assert "deadlock" in line and "lower bound" in line


def test_the_built_in_autopilot_deadlocks_too(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled path: a window shorter than the red light ends the section at the line."""
    monkeypatch.setattr("envs.sim.numba_backend.DEADLOCK_WINDOW_S", 5.0)
    env = SleepCruiseEnv(
        traffic__density_veh_per_km=0.0, traffic__signal_green_s=[5.0, 5.0],
        traffic__signal_red_s=[60.0, 60.0], route__length_m=2000.0,
    )
    sec = _drive(env, 5.0, seed=4)
    assert "deadlock" in set(sec["end_reason"])
    assert sec["timeout"].iloc[-1] and sec["end_reason"].iloc[-1] == "deadlock"


def test_time_wall_is_an_early_end_and_a_moving_cut_is_seen(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A wall without the ETA term (factor 0) and 20 s: the moving car is cut there, as
    ``time_wall``; the soak's check sees that it still moved."""
    monkeypatch.setattr(backend_module, "WALL_ETA_FACTOR", 0.0)
    env = SleepCruiseEnv(sim__max_section_time_s=20.0, route__checkpoint_spacing_m=2000.0)
    sec = _drive(env, 5.0, seed=0)
    row = sec.iloc[0]
    assert row["end_reason"] == "time_wall" and row["timeout"]
    assert row["ata_s"] == pytest.approx(20.0, abs=0.02)
    assert still_moving(env.backend.last_result.ticks)
    assert "time_wall" in trip_warning(sec)


def test_external_controller_runs_past_the_base_wall() -> None:
    """An external controller's section also outlasts sim.max_section_time_s when its ETA
    allows: the tick buffer grows (10 s base, a 600 m section)."""

    class Creep(Standstill):
        def command(self, ctx: object) -> float:  # 1 m/s, held
            return float(np.clip(1.0 - ctx.speed_mps, -2.0, 1.0))

    env = SleepCruiseEnv(
        sim__max_section_time_s=10.0, route__length_m=600.0, route__checkpoint_spacing_m=600.0,
        traffic__density_veh_per_km=0.0,
    )
    env.set_low_level(Creep())
    sec = _drive(env, 5.0, seed=2)
    row = sec.iloc[0]
    wall = section_wall_s(10.0, row["eta_s"])
    assert row["ata_s"] > 10.0
    assert row["end_reason"] == ("time_wall" if row["ata_s"] >= wall - 0.01 else "checkpoint")
    assert env.backend.last_result.ticks.n_ticks > env.backend._max_ticks  # noqa: SLF001


def test_signal_jam_of_the_soak_clears() -> None:
    """Soak seed 2, trip 9623 (the 9,624th): green ≈ 10 s, red ≈ 60 s, traffic a ≈ 0.44 m/s².
    The queue discharges two cars a cycle; the ego used to be cut at 900 s, 80 m short of its
    checkpoint. The traffic model does clear the junction: the section arrives at ≈ 1084 s."""
    overrides, trip_seed = reproduce(2, 9623)
    tr = overrides["traffic"]
    assert tr["signal_green_s"] == [8.7419, 11.5164] and tr["max_accel_mps2"][0] == 0.437
    rng = np.random.default_rng([2, 9623])
    assert draw_overrides(rng) == overrides and int(rng.integers(0, 2**31 - 1)) == trip_seed
    levels = [float(rng.uniform(0.0, 10.0)) for _ in range(2)]  # the soak's level draws
    sec = _drive(SleepCruiseEnv(make_env_config(overrides)), levels, trip_seed)
    assert list(sec["end_reason"]) == ["checkpoint", "checkpoint"]
    assert not sec["timeout"].any()
    assert sec["ata_s"].iloc[1] - sec["ata_s"].iloc[0] > 900.0  # longer than the old wall
    assert sec["ata_s"].iloc[1] == pytest.approx(1084.4, abs=1.0)


def _record(reasons: list[str]) -> TripRecord:
    rows = []
    for i, reason in enumerate(reasons):
        row = {f: 0.0 for f in SECTION_FIELDS}
        row.update(section=i, start_m=100.0 * i, end_m=100.0 * (i + 1), eta_s=10.0 * (i + 1),
                   ata_s=12.0 * (i + 1), woke=False, end_reason=reason,
                   timeout=reason in EARLY_END_REASONS, controller_failed=False)
        rows.append(row)
    sections = pd.DataFrame(rows, columns=list(SECTION_FIELDS))
    return TripRecord(sections=sections, meta={"n_sections_route": 3})


def test_early_ends_metric_and_summary() -> None:
    clean = trip_metrics(_record(["checkpoint", "checkpoint", "route_end"]), THRESH)
    cut = trip_metrics(_record(["checkpoint", "deadlock"]), THRESH)
    assert clean["early_ends"] == 0 and clean["early_end"] is False
    assert cut["early_ends"] == 1 and cut["early_end"] is True
    # a record written before the end_reason column counts its timeouts
    old = _record(["checkpoint", "time_wall"])
    old.sections = old.sections.drop(columns=["end_reason"])
    assert trip_metrics(old, THRESH)["early_ends"] == 1
    rows = [{"controller": "A", "setting": 0, "seed": k, **(cut if k == 0 else clean)}
            for k in range(3)]
    rows += [{"controller": "B", "setting": 0, "seed": k, **clean} for k in range(3)]
    table = pd.DataFrame(rows)
    summary = controller_summary(table, n_boot=50).set_index("controller")
    assert summary.loc["A", "n_early_end"] == 1 and summary.loc["B", "n_early_end"] == 0
    assert summary.loc["A", "early_end_rate"] == pytest.approx(1 / 3)
    line = results_warning(table)
    assert line is not None and line.startswith("warning: 1 of 6 trips had an early end")
    assert results_warning(table[table["controller"] == "B"]) is None


def test_drive_prints_one_warning_line_for_an_early_end(
    monkeypatch: pytest.MonkeyPatch, tmp_path: object
) -> None:
    """``sleepcruise drive``: the early end in the summary (text and JSON) and one warning
    line on stderr; none for a trip that arrives."""
    import json

    from typer.testing import CliRunner

    from toolkit import cli

    monkeypatch.setattr(backend_module, "WALL_ETA_FACTOR", 0.0)
    cfg = tmp_path / "cut.json"
    cfg.write_text(json.dumps({"sim": {"max_section_time_s": 20.0},
                               "route": {"length_m": 1000.0, "checkpoint_spacing_m": 1000.0}}))
    runner = CliRunner()
    r = runner.invoke(cli.app, ["drive", "--config", str(cfg), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["end_reason"] == "time_wall" and summary["early_ends"] == 1
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "section 0 time_wall at 20.0 s" in warnings[0]
    monkeypatch.setattr(backend_module, "WALL_ETA_FACTOR", WALL_ETA_FACTOR)
    r = runner.invoke(cli.app, ["drive", "--config", str(cfg)])
    assert r.exit_code == 0 and "warning" not in r.stderr
    assert "ended:              checkpoint (early ends: 0)" in r.stdout


def test_evaluate_prints_one_warning_line_for_early_ends(
    monkeypatch: pytest.MonkeyPatch, tmp_path: object
) -> None:
    """Every command that drives trips through the runner (``evaluate`` here) warns in one
    line when a trip had an early end, and not otherwise."""
    import json

    from typer.testing import CliRunner

    from toolkit import cli

    monkeypatch.setattr(backend_module, "WALL_ETA_FACTOR", 0.0)
    cfg = tmp_path / "cut.json"
    cfg.write_text(json.dumps({"sim": {"max_section_time_s": 20.0},
                               "route": {"length_m": 1000.0, "checkpoint_spacing_m": 1000.0}}))
    args = ["evaluate", "--config", str(cfg), "--controllers", "actn:5", "--settings", "0",
            "--seeds", "0", "--workers", "1"]
    runner = CliRunner()
    r = runner.invoke(cli.app, [*args, "--out", str(tmp_path / "cut")])
    assert r.exit_code == 0, r.output
    warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and warnings[0].startswith("warning: 1 of 1 trips had an early end")
    monkeypatch.setattr(backend_module, "WALL_ETA_FACTOR", WALL_ETA_FACTOR)
    r = runner.invoke(cli.app, [*args, "--out", str(tmp_path / "arrives")])
    assert r.exit_code == 0 and "warning:" not in r.stderr
