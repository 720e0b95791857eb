"""Per-trip metrics (analysis.metrics) on hand-built trip records."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from analysis.metrics import METRIC_KEYS, comfort_class, metrics_table, rms_jerk_mps3, trip_metrics
from envs.gym.record import SECTION_FIELDS, STATE_FIELDS, TICK_FIELDS, TripRecord

THRESH = 2.0  # m/s², the paper's wake threshold


def make_sections(
    eta_s: list[float],
    ata_s: list[float],
    *,
    peak_true: list[float] | None = None,
    peak_sensed: list[float] | None = None,
    woke_at: int | None = None,
    wake_time_s: float = math.nan,
) -> pd.DataFrame:
    n = len(eta_s)
    rows = []
    for i in range(n):
        row = {f: 0.0 for f in SECTION_FIELDS}
        row |= {f: 0.0 for f in STATE_FIELDS}
        row.update(
            section=i, level=5.0, level_requested=5.0, start_m=100.0 * i, end_m=100.0 * (i + 1),
            eta_s=eta_s[i], ata_s=ata_s[i], eps=eta_s[i] / ata_s[i], reward=0.5 + 0.1 * i,
            woke=(woke_at == i), wake_time_s=wake_time_s if woke_at == i else math.nan,
            peak_wrist_true_mps2=(peak_true or [0.5] * n)[i],
            peak_wrist_sensed_mps2=(peak_sensed or [0.5] * n)[i],
            collisions=1 if i == 1 else 0, aeb_events=2 if i == 0 else 0,
            min_ttc_s=[4.0, 2.5, math.nan, 3.0][i % 4],
            timeout=False, fallbacks=i % 2, decision_time_s=0.001 * (i + 1),
        )
        rows.append(row)
    return pd.DataFrame(rows, columns=list(SECTION_FIELDS))


def make_record(sections: pd.DataFrame, n_route: int, ticks: dict | None = None) -> TripRecord:
    return TripRecord(sections=sections, ticks=ticks, meta={"n_sections_route": n_route})


def make_ticks(n: int, dt_s: float = 0.01) -> dict[str, np.ndarray]:
    t = np.arange(n) * dt_s
    ticks = {k: np.zeros(n) for k in TICK_FIELDS}
    ticks["time_s"] = t
    ticks["speed_mps"] = np.full(n, 10.0)
    return ticks


def test_late_rate_at_last_checkpoint() -> None:
    # 3 sections; at the last checkpoint ETA 300 s, ATA 450 s -> 0.5 late
    rec = make_record(make_sections([100, 200, 300], [90, 250, 450]), n_route=3)
    m = trip_metrics(rec, THRESH)
    assert m["late_rate"] == pytest.approx(0.5)
    assert set(m) == set(METRIC_KEYS)
    # early at the end: clipped at 0, even if late before
    rec = make_record(make_sections([100, 200, 300], [150, 250, 280]), n_route=3)
    assert trip_metrics(rec, THRESH)["late_rate"] == 0.0


def test_no_wakeup_completed_trip() -> None:
    rec = make_record(make_sections([100, 200, 300, 400], [100, 200, 300, 400]), n_route=4)
    m = trip_metrics(rec, THRESH)
    assert m["woke"] is False
    assert m["wake_section"] == -1
    assert math.isnan(m["wake_time_s"])
    assert m["completed"] is True
    assert m["n_sections"] == 4
    assert m["accumulated_reward"] == pytest.approx(0.5 + 0.6 + 0.7 + 0.8)
    assert m["collisions"] == 1
    assert m["aeb_events"] == 2
    assert m["fallbacks"] == 2
    assert m["min_ttc_s"] == pytest.approx(2.5)  # NaN ignored
    assert m["decision_time_ms_mean"] == pytest.approx(2.5)
    assert m["decision_time_ms_max"] == pytest.approx(4.0)
    for k in ("rms_jerk_mps3", "iso_awv_mps2", "mean_speed_mps"):
        assert math.isnan(m[k])  # no ticks


def test_wakeup_detection_and_partial_trip() -> None:
    sec = make_sections([100, 200], [120, 260], peak_true=[1.0, 2.4], peak_sensed=[0.9, 2.1],
                        woke_at=1, wake_time_s=251.3)
    m = trip_metrics(make_record(sec, n_route=5), THRESH)
    assert m["woke"] is True
    assert m["wake_section"] == 1
    assert m["wake_time_s"] == pytest.approx(251.3)
    assert m["completed"] is False
    assert m["late_rate"] == pytest.approx(0.3)  # judged at the last driven checkpoint
    assert m["rel_max_movement"] == pytest.approx(1.2)
    assert m["rel_max_movement_sensed"] == pytest.approx(1.05)
    # all sections driven but woke in the last one: not completed
    sec = make_sections([100, 200], [100, 200], woke_at=1, wake_time_s=199.0)
    assert trip_metrics(make_record(sec, n_route=2), THRESH)["completed"] is False
    # driven sections short of the route without wake-up: not completed either
    sec = make_sections([100, 200], [100, 200])
    assert trip_metrics(make_record(sec, n_route=3), THRESH)["completed"] is False


def test_rel_max_movement_is_max_over_sections() -> None:
    sec = make_sections([1, 2, 3], [1, 2, 3], peak_true=[0.2, 1.5, 0.7])
    m = trip_metrics(make_record(sec, 3), wake_threshold_mps2=2.5)
    assert m["rel_max_movement"] == pytest.approx(1.5 / 2.5)


@pytest.mark.parametrize(
    ("movement", "late", "expected"),
    [
        (0.39, 0.99, "good"),
        (0.40, 0.5, "acceptable"),  # boundary is not < 0.4
        (0.2, 1.0, "acceptable"),  # boundary is not < 1
        (0.41, 0.2, "acceptable"),
        (0.80, 2.0, "acceptable"),  # boundaries are not > 0.8 / > 2
        (0.81, 0.0, "poor"),
        (0.1, 2.01, "poor"),
        (0.1, 0.0, "good"),
        (0.95, 3.0, "poor"),
    ],
)
def test_comfort_classes_at_and_around_thresholds(movement: float, late: float,
                                                  expected: str) -> None:
    assert comfort_class(movement, late) == expected


def test_comfort_class_rejects_nan() -> None:
    with pytest.raises(ValueError):
        comfort_class(math.nan, 0.3)


def test_metrics_table_adds_class() -> None:
    rows = [
        {"controller": "A", "rel_max_movement": 0.3, "late_rate": 0.2},
        {"controller": "B", "rel_max_movement": 0.9, "late_rate": 0.2},
        {"controller": "C", "rel_max_movement": 0.5, "late_rate": 1.5},
    ]
    df = metrics_table(rows)
    assert list(df["class"]) == ["good", "poor", "acceptable"]
    assert list(df["controller"]) == ["A", "B", "C"]


def test_jerk_of_known_ramp() -> None:
    dt = 0.01
    t = np.arange(0.0, 5.0, dt)
    # accel_long rises at 0.8 m/s³, accel_lat falls at 0.6 m/s³ -> |jerk| = 1.0 m/s³
    assert rms_jerk_mps3(0.8 * t, 1.0 - 0.6 * t, dt) == pytest.approx(1.0, rel=1e-9)
    ticks = make_ticks(len(t), dt)
    ticks["accel_long_mps2"] = 0.8 * t
    ticks["accel_lat_mps2"] = -0.6 * t
    rec = make_record(make_sections([5.0], [5.0]), 1, ticks)
    m = trip_metrics(rec, THRESH, dt_s=dt)
    assert m["rms_jerk_mps3"] == pytest.approx(1.0, rel=1e-9)
    assert m["mean_speed_mps"] == pytest.approx(10.0)
    # a mis-stated tick is caught rather than silently scaling the jerk
    with pytest.raises(ValueError, match="dt_s"):
        trip_metrics(rec, THRESH, dt_s=0.02)


def test_iso_awv_of_pure_sinusoid() -> None:
    """ISO 2631-1 a_v of a single-axis sinusoid = amplitude/√2 x the Table 3 factor."""
    dt = 0.01
    t = np.arange(0.0, 60.0, dt)
    ticks = make_ticks(len(t), dt)
    ticks["accel_vert_mps2"] = 0.6 * np.sin(2 * np.pi * 4.0 * t)  # Wk(4 Hz) = 0.967
    rec = make_record(make_sections([60.0], [60.0]), 1, ticks)
    assert trip_metrics(rec, THRESH)["iso_awv_mps2"] == pytest.approx(
        0.6 / math.sqrt(2) * 0.967, rel=0.01)
    ticks["accel_vert_mps2"] = np.zeros_like(t)
    ticks["accel_lat_mps2"] = 0.6 * np.sin(2 * np.pi * 8.0 * t)  # Wd(8 Hz) = 0.253
    assert trip_metrics(rec, THRESH)["iso_awv_mps2"] == pytest.approx(
        0.6 / math.sqrt(2) * 0.253, rel=0.01)


def test_invalid_inputs() -> None:
    sec = make_sections([1.0], [1.0])
    with pytest.raises(ValueError, match="n_sections_route"):
        trip_metrics(TripRecord(sections=sec, meta={}), THRESH)
    with pytest.raises(ValueError):
        trip_metrics(make_record(sec, 1), 0.0)
    with pytest.raises(ValueError):
        trip_metrics(make_record(sec.iloc[:0], 1), THRESH)


def test_paper_and_whole_route_late_rates_of_a_continued_trip() -> None:
    # continue mode: woke in section 1 and 3 of 4; the paper judges at checkpoint 2 (ETA 200,
    # ATA 300 → 0.5), the whole route at its end (ETA 400, ATA 500 → 0.25)
    sec = make_sections([100, 200, 300, 400], [100, 300, 350, 500], woke_at=1, wake_time_s=150.0)
    sec.loc[3, ["woke", "wake_time_s"]] = [True, 420.0]
    rec = TripRecord(
        sections=sec,
        meta={"n_sections_route": 4, "config": {"sleep": {"on_wake": "continue"}}},
    )
    m = trip_metrics(rec, THRESH)
    assert m["late_rate"] == pytest.approx(0.5)
    assert m["late_rate_route"] == pytest.approx(0.25)
    assert m["wake_count"] == 2
    assert m["first_wake_section"] == m["wake_section"] == 1
    assert m["first_wake_time_s"] == m["wake_time_s"] == 150.0
    assert m["completed"] is False  # the infant woke


def test_whole_route_late_rate_of_a_terminated_trip_is_unknown() -> None:
    # terminate mode (no config in meta = the paper's): woke in section 1 of 4 → NaN
    sec = make_sections([100, 200], [100, 300], woke_at=1, wake_time_s=150.0)
    m = trip_metrics(make_record(sec, n_route=4), THRESH)
    assert m["late_rate"] == pytest.approx(0.5) and math.isnan(m["late_rate_route"])
    assert m["wake_count"] == 1
    # ... unless the wake-up came in the route's last section: the route was driven
    m = trip_metrics(make_record(sec, n_route=2), THRESH)
    assert m["late_rate_route"] == pytest.approx(0.5)
    # no wake-up: both are the late rate at the end
    m = trip_metrics(make_record(make_sections([100, 200], [100, 260]), n_route=2), THRESH)
    assert m["late_rate"] == m["late_rate_route"] == pytest.approx(0.3)


# ------------------------------------------------------------------ the metric table
def test_the_metric_table_gives_the_keys_and_the_trip_metrics() -> None:
    from analysis.metrics import METRICS, metric

    names = [m.name for m in METRICS]
    assert tuple(names) == METRIC_KEYS and len(set(names)) == len(names)
    m = trip_metrics(make_record(make_sections([100, 200], [100, 260]), n_route=2), THRESH)
    assert tuple(m) == METRIC_KEYS  # the dict's order is the table's
    for row in METRICS:
        assert row.unit and row.doc, row.name
        assert row.better in ("lower", "higher", None), row.name
        assert row.summary in ("ci", "rate", "mean", "max", None), row.name
    assert [r.name for r in METRICS if r.required] == ["late_rate", "woke", "rel_max_movement"]
    assert metric("woke").summary == "rate" and metric("woke").rate_name == "wake_rate"
    with pytest.raises(KeyError, match="no metric 'nope'; metrics: late_rate, "):
        metric("nope")


def test_a_row_added_to_the_table_reaches_trip_metrics_and_the_summary(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A new metric is one row (and its function): the trip metrics, a results table and the
    controller summary carry it without another edit."""
    from analysis import metrics
    from analysis.stats import controller_summary

    rows = (
        metrics.Metric("max_level", lambda t: float(t.sections["level"].max()), "1", None,
                       "ci", doc="the highest level of the trip"),
        metrics.Metric("slow", lambda t: bool(t.sections["level"].max() < 5.0), "bool",
                       None, "rate", rate_name="slow_rate", doc="every level below 5"),
        metrics.Metric("n_late_sections",
                       lambda t: int((t.sections["ata_s"] > t.sections["eta_s"]).sum()),
                       "count", "lower", "max", doc="sections arriving after their ETA"),
    )
    monkeypatch.setattr(metrics, "METRICS", (*metrics.METRICS, *rows))
    trips = []
    for k, level in enumerate((3.0, 7.0, 4.0, 6.0)):
        sec = make_sections([100, 200, 300], [90, 250, 450 if k % 2 else 250])
        sec["level"] = [level - 1.0, level, level - 2.0]
        m = trip_metrics(make_record(sec, n_route=3), THRESH)
        assert list(m)[-3:] == ["max_level", "slow", "n_late_sections"]
        assert m["max_level"] == level and m["slow"] is (level < 5.0)
        assert m["n_late_sections"] == (2 if k % 2 else 1)
        trips.append({"controller": "A" if k < 2 else "B", "setting": 0, "seed": k % 2, **m})
    table = metrics.metrics_table(trips)
    assert {"max_level", "slow", "n_late_sections"} <= set(table.columns)

    summary = controller_summary(table, n_boot=200)
    cols = list(summary.columns)
    # the ci row after the table's other ci metrics, the rate row after it, both before the
    # class counts; the max row after the class counts, last
    i = cols.index("early_end_rate_cp_hi")  # the table's last ci / rate metric
    assert cols[i + 1:i + 12] == [
        "max_level_mean", "max_level_lo", "max_level_hi", "n_slow", "slow_rate",
        "slow_rate_lo", "slow_rate_hi", "slow_rate_cluster_lo", "slow_rate_cluster_hi",
        "slow_rate_cp_lo", "slow_rate_cp_hi"]
    assert cols[i + 12] == "n_good" and cols[-1] == "n_late_sections"
    a, b = summary.set_index("controller").loc["A"], summary.set_index("controller").loc["B"]
    assert a["max_level_mean"] == 5.0 and b["max_level_mean"] == 5.0
    assert a["n_slow"] == 1 and a["slow_rate"] == 0.5 and b["n_slow"] == 1
    assert a["n_late_sections"] == 2 and b["n_late_sections"] == 2
