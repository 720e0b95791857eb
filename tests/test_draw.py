"""``draw_*`` functions draw onto a given Axes of a multi-panel figure (and only onto it),
with exactly the input data; the ``fig_*`` savers are those drawings saved."""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import PathCollection  # noqa: E402
from test_figures import record_with_ticks, reward, route_args  # noqa: E402

from analysis import figures  # noqa: E402
from analysis.convergence import mean_band, running_mean  # noqa: E402
from analysis.metrics import comfort_class  # noqa: E402
from analysis.stats import bootstrap_mean_ci, controller_summary, sorted_controllers  # noqa: E402


@pytest.fixture(scope="module")
def results() -> pd.DataFrame:
    rng = np.random.default_rng(7)
    rows = []
    for ctrl, late, move in (("Actn8", 0.3, 0.9), ("Actn2", 1.8, 0.3), ("Rand", 0.9, 0.6),
                             ("fixed10", 0.1, 1.1)):
        for seed in range(6):
            m = max(0.0, move + 0.15 * rng.normal())
            rows.append({"controller": ctrl, "setting": 0, "seed": seed,
                         "late_rate": max(0.0, late + 0.3 * rng.normal()),
                         "rel_max_movement": m, "woke": m > 1.0})
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def summary(results: pd.DataFrame) -> pd.DataFrame:
    return controller_summary(results, n_boot=200)


@pytest.fixture()
def grid():
    fig, axes = plt.subplots(2, 3, figsize=(9, 5))
    yield fig, axes
    plt.close(fig)


def _untouched(axes, used) -> None:
    for ax in np.ravel(axes):
        if ax not in used:
            assert not ax.lines and not ax.collections and not ax.patches and not ax.texts


def test_draw_cloud_plots_every_trip_on_the_given_axes(results, grid) -> None:
    fig, axes = grid
    ax = axes[1, 2]
    assert figures.draw_cloud(ax, results) is ax
    scatters = [c for c in ax.collections if isinstance(c, PathCollection)]
    assert len(scatters) == results.controller.nunique()
    for name, coll in zip(sorted_controllers(results.controller), scatters, strict=True):
        g = results[results.controller == name]
        np.testing.assert_allclose(coll.get_offsets(), g[["late_rate", "rel_max_movement"]])
        # bubble size by the single comfort-class definition
        want = [figures.CLASS_SIZES_PT2[comfort_class(m, lr)]
                for m, lr in zip(g.rel_max_movement, g.late_rate, strict=True)]
        np.testing.assert_allclose(coll.get_sizes(), want)
        assert coll.get_label() == name
    _untouched(axes, {ax})


def test_draw_bars_heights_equal_summary(summary, grid) -> None:
    fig, axes = grid
    ax_l, ax_w = axes[0, 0], axes[0, 1]
    figures.draw_late_rate(ax_l, summary)
    figures.draw_wakeup_rate(ax_w, summary)
    s = summary.set_index("controller").loc[sorted_controllers(summary.controller)]
    np.testing.assert_allclose([p.get_height() for p in ax_l.patches], s.late_rate_mean)
    np.testing.assert_allclose([p.get_height() for p in ax_w.patches], 100 * s.wake_rate)
    assert [t.get_text() for t in ax_l.get_xticklabels()] == list(s.index)
    assert [t.get_text() for t in ax_w.texts] == [
        f"{int(k)}/{int(n)}" for k, n in zip(s.n_woke, s.n_trips, strict=True)]
    _untouched(axes, {ax_l, ax_w})


def test_draw_tradeoff_uses_the_summary_not_a_new_bootstrap(results, summary, grid) -> None:
    fig, axes = grid
    ax = axes[1, 0]
    curve = ["Actn2", "Actn8", "fixed10"]
    figures.draw_tradeoff(ax, summary, {"fixed": curve})
    s = summary.set_index("controller")
    # the curve joins the summary's means in the given order
    line = ax.lines[0]
    np.testing.assert_allclose(line.get_xdata(), s.loc[curve, "late_rate_mean"])
    np.testing.assert_allclose(line.get_ydata(), s.loc[curve, "rel_max_movement_mean"])
    # one marker per controller at its means
    crosses = list(ax.containers)
    assert [c.get_label() for c in crosses] == sorted_controllers(s.index)
    for c in crosses:
        point = c.lines[0]
        want = s.loc[c.get_label(), ["late_rate_mean", "rel_max_movement_mean"]]
        np.testing.assert_allclose([point.get_xdata()[0], point.get_ydata()[0]], want)
    # the summary's intervals are the ones the old per-trip re-bootstrap gave (same seed)
    g = results[results.controller == "Rand"]
    assert bootstrap_mean_ci(g.late_rate, 0.95, 200, 0) == pytest.approx(
        tuple(s.loc["Rand", ["late_rate_mean", "late_rate_lo", "late_rate_hi"]]))
    _untouched(axes, {ax})


def test_draw_reward_route_timeseries_and_convergence_data(grid) -> None:
    fig, axes = grid
    figures.draw_reward(axes[0, 2], 0.7, 5.0, reward)
    ln = axes[0, 2].lines[0]
    np.testing.assert_allclose(ln.get_ydata(), reward(ln.get_xdata()))

    line, cps, jct, controls = route_args()
    figures.draw_route(axes[1, 1], line, cps, jct, controls)
    np.testing.assert_allclose(axes[1, 1].lines[0].get_xydata(), line)
    assert len(axes[1, 1].texts) == len(cps)  # numbered checkpoints

    curves = {"lstm": np.vstack([np.linspace(0, 1, 40), np.linspace(0, 1.2, 40)])}
    figures.draw_convergence(axes[1, 0], curves, {"lstm": 30}, 5, {"lstm": "LSTM"})
    mean, _, _ = mean_band(np.vstack([running_mean(r, 5) for r in curves["lstm"]]))
    np.testing.assert_allclose(axes[1, 0].lines[0].get_ydata(), mean)
    assert axes[1, 0].lines[0].get_label().startswith("LSTM (n=2, conv. 30")
    _untouched(axes, {axes[0, 2], axes[1, 1], axes[1, 0]})


def test_draw_trip_timeseries_onto_a_column_of_a_larger_figure() -> None:
    rec = record_with_ticks()
    fig, axes = plt.subplots(4, 2, sharex="col")
    try:
        col = list(axes[:, 1])
        assert figures.draw_trip_timeseries(col, rec, 2.0) is col
        np.testing.assert_allclose(col[0].lines[0].get_ydata(), rec.ticks["speed_mps"])
        np.testing.assert_allclose(col[2].lines[0].get_ydata(), rec.ticks["wrist_true_mps2"])
        _untouched(axes, set(col))
        with pytest.raises(ValueError, match="4 axes"):
            figures.draw_trip_timeseries(col[:3], rec, 2.0)
    finally:
        plt.close(fig)


def test_fig_savers_render_the_draw_functions(summary, tmp_path, monkeypatch) -> None:
    """A saver is make figure → draw_* → save: the drawn Axes is the saved figure's."""
    seen = {}
    real = figures.draw_late_rate

    def spy(ax, df):
        seen["ax"] = ax
        return real(ax, df)

    monkeypatch.setattr(figures, "draw_late_rate", spy)
    paths = figures.fig_late_rate(summary, tmp_path / "f5")
    assert [p.name for p in paths] == ["f5.png", "f5.pdf"]
    assert seen["ax"].figure.get_size_inches()[0] == pytest.approx(figures.COLUMN_WIDTH_IN)


def test_fig_convergence_writes_png_and_pdf(tmp_path) -> None:
    c = {"lstm": np.vstack([1 - np.exp(-np.arange(1, 61) / 10.0)] * 2),
         "transformer": np.vstack([np.full(60, 0.5), np.full(60, math.nan)])}
    paths = figures.fig_convergence(c, {"lstm": 25, "transformer": None}, 5,
                                    tmp_path / "fig3", {"lstm": "LSTM"})
    assert all(p.stat().st_size > 1000 for p in paths)


def test_tradeoff_curves_order_each_sweep_by_level() -> None:
    """Fixed levels and each MPC family's level sweep, in increasing level (not the string
    order that put level=10 before level=2); single points and labelled specs draw no line."""
    names = ["actn:10", "actn:2", "mpc-osqp:level=10", "mpc-osqp:level=2", "mpc-osqp:level=5",
             "mpc-casadi:level=8", "mpc-casadi:level=2", "mpc-casadi:level=5,horizon=6",
             "rand", "BestFixed3", "X=mpc-osqp:level=3"]
    assert figures.tradeoff_curves(names) == {
        "fixed levels": ["actn:2", "actn:10"],
        "mpc-osqp": ["mpc-osqp:level=2", "mpc-osqp:level=5", "mpc-osqp:level=10"],
        "mpc-casadi": ["mpc-casadi:level=2", "mpc-casadi:level=8"],
    }
