"""Every figure renders PNG + PDF from hand-built saved results, and writes atomically."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from analysis import figures
from analysis.stats import controller_summary
from envs.gym.record import SECTION_FIELDS, TICK_FIELDS, TripRecord


@pytest.fixture(scope="module")
def results() -> pd.DataFrame:
    rng = np.random.default_rng(1)
    rows = []
    for ctrl, late, move in (("Actn8", 0.3, 0.9), ("Actn2", 1.8, 0.3), ("Rand", 0.9, 0.6),
                             ("LSTM", 0.6, 0.35), ("TF", 0.6, 0.5), ("fixed0", 2.5, 0.1),
                             ("fixed10", 0.1, 1.1)):
        for seed in range(5):
            m = max(0.0, move + 0.15 * rng.normal())
            rows.append({"controller": ctrl, "setting": 0, "seed": seed,
                         "late_rate": max(0.0, late + 0.3 * rng.normal()),
                         "rel_max_movement": m, "woke": m > 1.0})
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def summary(results: pd.DataFrame) -> pd.DataFrame:
    return controller_summary(results, n_boot=300)


def record_with_ticks() -> TripRecord:
    dt = 0.01
    t = np.arange(0.0, 30.0, dt)
    n = len(t)
    ticks = {k: np.zeros(n) for k in TICK_FIELDS}
    section = (t // 10).astype(np.int64)
    ticks |= {
        "time_s": t, "speed_mps": 10 + 2 * np.sin(t / 5), "section": section,
        "accel_long_mps2": 0.4 * np.cos(t / 5), "accel_lat_mps2": 0.3 * np.sin(t),
        "accel_vert_mps2": 0.1 * np.sin(2 * np.pi * 3 * t),
        "wrist_true_mps2": 1.0 + 0.8 * np.abs(np.sin(t)),
        "wrist_sensed_mps2": 1.0 + 0.8 * np.abs(np.sin(t)) + 0.05,
        "level": np.array([3.0, 6.0, 8.0])[section],
    }
    rows = []
    for i in range(3):
        row = {f: 0.0 for f in SECTION_FIELDS}
        row.update(section=i, level=[3, 6, 8][i], eta_s=9.0 * (i + 1), ata_s=10.0 * (i + 1),
                   woke=(i == 2), wake_time_s=27.5 if i == 2 else math.nan)
        rows.append(row)
    return TripRecord(sections=pd.DataFrame(rows), ticks=ticks, meta={"n_sections_route": 4})


def reward(eps: np.ndarray, eps_th: float = 0.7, rate: float = 5.0) -> np.ndarray:
    x = np.clip((eps - eps_th) / (1 - eps_th), 0.0, 1.0)
    return np.where(eps <= eps_th, 0.0, (np.exp(rate * x) - 1) / (np.exp(rate) - 1))


def route_args() -> tuple:
    s = np.linspace(0, 2 * np.pi, 200)
    line = np.c_[150 * np.cos(s), 200 * np.sin(s)]
    cps = line[::40]
    jct = line[[20, 60, 100, 140]]
    return line, cps, jct, ["signal", "stop", "yield", "none"]


def all_figure_calls(results: pd.DataFrame, summary: pd.DataFrame):
    rec = record_with_ticks()
    return {
        "cloud": lambda stem: figures.fig_cloud(results, stem),
        "late": lambda stem: figures.fig_late_rate(summary, stem),
        "wake": lambda stem: figures.fig_wakeup_rate(summary, stem),
        "reward": lambda stem: figures.fig_reward(0.7, 5.0, stem, reward),
        "route": lambda stem: figures.fig_route(*route_args(), stem),
        "trip": lambda stem: figures.fig_trip_timeseries(rec, 2.0, stem),
        "tradeoff": lambda stem: figures.fig_tradeoff(
            summary, stem, {"fixed levels": ["fixed0", "Actn2", "Actn8", "fixed10"]}),
    }


@pytest.mark.parametrize(
    "name", ["cloud", "late", "wake", "reward", "route", "trip", "tradeoff"])
def test_figure_renders_png_and_pdf(name: str, results: pd.DataFrame, summary: pd.DataFrame,
                                    tmp_path: Path) -> None:
    stem = tmp_path / "out" / f"fig.{name}"  # a dot in the stem must survive
    paths = all_figure_calls(results, summary)[name](stem)
    assert [p.name for p in paths] == [f"fig.{name}.png", f"fig.{name}.pdf"]
    for p in paths:
        assert p.is_file() and p.stat().st_size > 1000
    assert paths[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert paths[1].read_bytes()[:5] == b"%PDF-"
    # column width: 3.5 in at 300 dpi (tight bbox trims a little)
    import matplotlib.image as mpimg
    width_px = mpimg.imread(paths[0]).shape[1]
    assert 0.8 * 3.5 * 300 <= width_px <= 1.1 * 3.5 * 300
    assert sorted(p.name for p in stem.parent.iterdir()) == sorted(p.name for p in paths)


@pytest.mark.parametrize("name", ["cloud", "trip", "reward"])
def test_interrupted_write_leaves_no_partial_file(
    name: str, results: pd.DataFrame, summary: pd.DataFrame, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls = {"n": 0}
    real_savefig = Figure.savefig

    def savefig_then_fail(self: Figure, fname, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 1:
            real_savefig(self, fname, *args, **kwargs)  # PNG written to its temp file ...
            return None
        fname.write(b"%PDF-1.4 partial")  # ... the PDF starts, then the render dies
        raise KeyboardInterrupt("interrupted mid-write")

    monkeypatch.setattr(Figure, "savefig", savefig_then_fail)
    stem = tmp_path / name
    with pytest.raises(KeyboardInterrupt):
        all_figure_calls(results, summary)[name](stem)
    assert calls["n"] == 2
    assert list(tmp_path.iterdir()) == []  # no target, no temporary


def test_interrupted_write_keeps_previous_figure(results: pd.DataFrame, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    stem = tmp_path / "cloud"
    old = figures.fig_cloud(results, stem)
    before = [p.read_bytes() for p in old]

    def fail(self: Figure, *args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(Figure, "savefig", fail)
    with pytest.raises(OSError):
        figures.fig_cloud(results.iloc[:5], stem)
    assert [p.read_bytes() for p in old] == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cloud.pdf", "cloud.png"]


def test_stable_colours_and_order() -> None:
    c1 = figures.controller_colors(["TF", "LSTM", "Actn8"])
    c2 = figures.controller_colors(["Actn8", "TF", "LSTM", "LSTM"])
    assert c1 == c2
    assert list(c1) == ["Actn8", "LSTM", "TF"]
    assert c1["Actn8"] == figures.PALETTE[0]


def test_figure_input_errors(results: pd.DataFrame, summary: pd.DataFrame,
                             tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="ticks"):
        figures.fig_trip_timeseries(TripRecord(sections=pd.DataFrame()), 2.0, tmp_path / "t")
    with pytest.raises(ValueError, match="curve"):
        figures.fig_tradeoff(summary, tmp_path / "t", {"levels": ["fixed0", "fixed5"]})
    with pytest.raises(ValueError, match="controller_summary"):  # a per-trip table is refused
        figures.fig_tradeoff(results, tmp_path / "t")
    with pytest.raises(ValueError, match="control"):
        line, cps, jct, _ = route_args()
        figures.fig_route(line, cps, jct, ["signal", "stop", "roundabout", "none"],
                          tmp_path / "t")
    assert list(tmp_path.iterdir()) == []


def _summary_of(names: list[str]) -> pd.DataFrame:
    rows = [{"controller": c, "setting": s, "seed": k, "late_rate": 2.0 - 0.15 * i + 0.05 * k,
             "rel_max_movement": 0.1 + 0.07 * i + 0.02 * s, "woke": False}
            for i, c in enumerate(names) for s in (0, 1) for k in range(3)]
    return controller_summary(pd.DataFrame(rows), n_boot=100)


def test_tradeoff_gives_every_entry_its_own_colour_and_marker() -> None:
    """13 entries (fixed levels 0..10, rand, an MPC): 13 distinct (colour, marker) pairs in
    the drawn figure; the fixed levels run along the sequential colormap by level."""
    from matplotlib.colors import to_hex

    levels = [f"actn:{k}" for k in range(11)]
    names = [*levels, "rand", "mpc-osqp:level=5"]
    styles = figures.controller_styles(names)
    assert len(set(styles.values())) == 13
    assert styles["actn:0"][0] != styles["actn:10"][0]
    assert all(styles[n][1] == figures.FIXED_LEVEL_MARKER for n in levels)
    assert all(styles[n][1] != figures.FIXED_LEVEL_MARKER for n in ("rand", "mpc-osqp:level=5"))
    with figures.paper_style():
        fig = Figure()
        ax = fig.add_subplot()
        figures.draw_tradeoff(ax, _summary_of(names), {"fixed levels": levels})
    drawn = {(to_hex(c.lines[0].get_color()), c.lines[0].get_marker()) for c in ax.containers}
    assert len(drawn) == 13 and drawn == {(c.lower(), m) for c, m in styles.values()}
    # many other controllers and a repeated level stay distinct too
    many = [f"ctrl{i}" for i in range(25)] + ["actn:5", "actn:5.0"]
    assert len(set(figures.controller_styles(many).values())) == len(many)


def test_fig4_guides_are_explained(results: pd.DataFrame) -> None:
    with figures.paper_style():
        fig = Figure()
        ax = fig.add_subplot()
        figures.draw_cloud(ax, results)
    texts = {t.get_text() for t in ax.texts}
    assert {"good < 0.4", "poor > 0.8", "good < 1", "poor > 2"} <= texts
    legend_labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert figures.GUIDE_LABEL in legend_labels
    assert "wake threshold" in ax.get_ylabel() and "ETA" in ax.get_xlabel()
