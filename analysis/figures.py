"""Every figure of the toolkit, drawn from saved results only (DESIGN.md §2: never simulate).

Paper figures (arXiv 2506.06459): Fig. 2 reward function (:func:`fig_reward`), Fig. 4
movement-vs-late-rate cloud (:func:`fig_cloud`), Fig. 5 mean late rate
(:func:`fig_late_rate`), Fig. 6 wake-up rate (:func:`fig_wakeup_rate`). Beyond the
paper: route map (:func:`fig_route`), one trip's time series
(:func:`fig_trip_timeseries`) and the controllers' trade-off with confidence crosses
(:func:`fig_tradeoff`).

Each function writes ``<out_stem>.png`` (300 dpi) and ``<out_stem>.pdf``, sized for one
paper column (3.5 in wide, 8-pt text), and returns their paths. Both files are rendered
to temporary files in the target folder and only then moved into place with
:func:`os.replace`, so an interrupted or failed render leaves neither a partial file
nor a stray temporary one. Controllers appear in :func:`analysis.stats.sorted_controllers`
order and take colours from the fixed :data:`PALETTE` in that order, so all figures of
one results table agree.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402  (backend must be chosen first)
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from analysis.metrics import (  # noqa: E402
    GOOD_LATE_RATE_BELOW,
    GOOD_MOVEMENT_BELOW,
    POOR_LATE_RATE_ABOVE,
    POOR_MOVEMENT_ABOVE,
    comfort_class,
)
from analysis.stats import bootstrap_mean_ci, sorted_controllers  # noqa: E402
from envs.io import atomic_path  # noqa: E402
from envs.record import TripRecord  # noqa: E402

#: One paper column (in).
COLUMN_WIDTH_IN = 3.5

#: Fixed controller palette: Okabe–Ito colour-blind-safe colours (yellow left out: too
#: pale on white), then further distinct colours; assigned in sorted controller order.
PALETTE = (
    "#0072B2",  # blue
    "#D55E00",  # vermilion
    "#009E73",  # bluish green
    "#CC79A7",  # reddish purple
    "#E69F00",  # orange
    "#56B4E9",  # sky blue
    "#000000",  # black
    "#8C564B",  # brown
    "#7F7F7F",  # grey
    "#BCBD22",  # olive
)
#: Markers cycle once the palette is used up, so >10 controllers stay distinguishable.
MARKERS = ("o", "s", "^", "D", "v", "P", "X")

#: Bubble areas (pt²) of the paper's Fig. 4 classes: good large, acceptable medium, poor small.
CLASS_SIZES_PT2 = {"good": 70.0, "acceptable": 30.0, "poor": 9.0}

#: Junction control → (marker, label) on the route map (controls of ``envs.route.CONTROLS``).
CONTROL_MARKERS = {
    "signal": ("^", "signal"),
    "stop": ("s", "stop"),
    "yield": ("v", "yield"),
    "none": ("o", "uncontrolled"),
}

_RC = {
    "font.size": 8,
    "axes.labelsize": 8,
    "axes.titlesize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "legend.fontsize": 7,
    "legend.frameon": False,
    "axes.linewidth": 0.6,
    "lines.linewidth": 1.0,
    "xtick.major.width": 0.6,
    "ytick.major.width": 0.6,
    "pdf.fonttype": 42,  # embed TrueType, editable text
    "savefig.bbox": "tight",
    "savefig.pad_inches": 0.02,
}


def controller_colors(names: Iterable[str]) -> dict[str, str]:
    """Colour of each controller: :data:`PALETTE` in sorted-controller order (cycling)."""
    order = sorted_controllers(names)
    return {n: PALETTE[i % len(PALETTE)] for i, n in enumerate(order)}


def controller_markers(names: Iterable[str]) -> dict[str, str]:
    """Marker of each controller: changes each time the palette wraps around."""
    order = sorted_controllers(names)
    return {n: MARKERS[(i // len(PALETTE)) % len(MARKERS)] for i, n in enumerate(order)}


@contextlib.contextmanager
def _figure(
    height_in: float, nrows: int = 1, sharex: bool = False
) -> Iterator[tuple[Figure, list[Axes]]]:
    """A column-wide figure under the 8-pt style; closed on exit, whatever happens."""
    with plt.rc_context(_RC):
        fig, axes = plt.subplots(nrows, 1, figsize=(COLUMN_WIDTH_IN, height_in),
                                 sharex=sharex, squeeze=False)
        try:
            yield fig, list(axes[:, 0])
        finally:
            plt.close(fig)


def _targets(out_stem: str | os.PathLike[str]) -> list[Path]:
    stem = Path(out_stem)
    # append rather than with_suffix, so a stem like "fig4.cloud" keeps its dot
    return [stem.parent / f"{stem.name}.png", stem.parent / f"{stem.name}.pdf"]


def _save(fig: Figure, out_stem: str | os.PathLike[str]) -> list[Path]:
    """Render ``fig`` to ``<out_stem>.png`` and ``.pdf``, atomically: both are rendered to
    temporary files first and moved into place only when both succeeded."""
    png, pdf = _targets(out_stem)
    with atomic_path(png) as png_tmp, atomic_path(pdf) as pdf_tmp:
        with open(png_tmp, "wb") as fh:
            fig.savefig(fh, format="png", dpi=300)
        with open(pdf_tmp, "wb") as fh:
            fig.savefig(fh, format="pdf", metadata={"CreationDate": None})
    return [png, pdf]


def _require(df: pd.DataFrame, cols: Sequence[str], what: str) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise ValueError(f"{what} lacks column(s) {missing}")


def _class_column(results_df: pd.DataFrame) -> pd.Series:
    if "class" in results_df.columns:
        return results_df["class"].astype(str)
    return pd.Series(
        [comfort_class(float(m), float(lr)) for m, lr in
         zip(results_df["rel_max_movement"], results_df["late_rate"], strict=True)],
        index=results_df.index,
    )


def _threshold_guides(ax: Axes) -> None:
    """Dashed lines at the paper's class thresholds (movement 0.4/0.8, late rate 1/2)."""
    for y in (GOOD_MOVEMENT_BELOW, POOR_MOVEMENT_ABOVE):
        ax.axhline(y, color="0.6", lw=0.5, ls="--", zorder=0)
    for x in (GOOD_LATE_RATE_BELOW, POOR_LATE_RATE_ABOVE):
        ax.axvline(x, color="0.6", lw=0.5, ls="--", zorder=0)


def fig_cloud(results_df: pd.DataFrame, out_stem: str | os.PathLike[str]) -> list[Path]:
    """Paper Fig. 4: relative maximum movement vs late rate, one bubble per trip.

    results_df: one row per trip with ``controller``, ``late_rate``, ``rel_max_movement``
    (ratios) and optionally ``class`` (computed with :func:`comfort_class` if absent).
    Colour per controller; bubble area by class (good large, acceptable medium, poor small).
    """
    _require(results_df, ("controller", "late_rate", "rel_max_movement"), "results_df")
    classes = _class_column(results_df)
    names = results_df["controller"].astype(str)
    colors = controller_colors(names)
    markers = controller_markers(names)
    with _figure(2.9) as (fig, (ax,)):
        for name in sorted_controllers(names):
            sel = names == name
            g = results_df[sel]
            sizes = [CLASS_SIZES_PT2[c] for c in classes[sel]]
            ax.scatter(g["late_rate"], g["rel_max_movement"], s=sizes, c=colors[name],
                       marker=markers[name], alpha=0.7, edgecolors="white", linewidths=0.4,
                       label=name, zorder=2)
        _threshold_guides(ax)
        ax.set_xlabel("late rate (ratio)")
        ax.set_ylabel("relative max. movement (ratio)")
        ax.set_xlim(left=0.0)
        ax.set_ylim(bottom=0.0)
        ctrl_handles = [
            Line2D([], [], ls="", marker=markers[n], color=colors[n], markersize=5, label=n)
            for n in sorted_controllers(names)
        ]
        leg = ax.legend(handles=ctrl_handles, loc="lower left", bbox_to_anchor=(0.0, 1.01),
                        ncol=4, handletextpad=0.2, columnspacing=0.8, borderaxespad=0.0)
        ax.add_artist(leg)
        size_handles = [
            Line2D([], [], ls="", marker="o", color="0.5", markersize=np.sqrt(s), label=c)
            for c, s in CLASS_SIZES_PT2.items()
        ]
        ax.legend(handles=size_handles, loc="upper right", handletextpad=0.2,
                  labelspacing=0.5)
        return _save(fig, out_stem)


def _ordered_summary(summary_df: pd.DataFrame) -> pd.DataFrame:
    order = sorted_controllers(summary_df["controller"])
    s = summary_df.assign(controller=summary_df["controller"].astype(str))
    return s.set_index("controller").loc[order].reset_index()


def _bars_with_ci(ax: Axes, s: pd.DataFrame, value: str, lo: str, hi: str,
                  scale: float) -> None:
    names = list(s["controller"])
    colors = controller_colors(names)
    x = np.arange(len(names))
    v = s[value].to_numpy(float) * scale
    ax.bar(x, v, color=[colors[n] for n in names], width=0.65, zorder=2)
    lo_v, hi_v = s[lo].to_numpy(float) * scale, s[hi].to_numpy(float) * scale
    ok = np.isfinite(lo_v) & np.isfinite(hi_v) & np.isfinite(v)
    if ok.any():
        yerr = np.vstack([v[ok] - lo_v[ok], hi_v[ok] - v[ok]])
        ax.errorbar(x[ok], v[ok], yerr=yerr, fmt="none", ecolor="0.15", elinewidth=0.8,
                    capsize=2.5, capthick=0.8, zorder=3)
    ax.set_xticks(x, names, rotation=30 if len(names) > 5 else 0,
                  ha="right" if len(names) > 5 else "center")
    ax.set_ylim(bottom=0.0)
    ax.grid(axis="y", lw=0.4, color="0.85", zorder=0)


def fig_late_rate(summary_df: pd.DataFrame, out_stem: str | os.PathLike[str]) -> list[Path]:
    """Paper Fig. 5: mean late rate per controller with its bootstrap confidence interval.

    summary_df: :func:`analysis.stats.controller_summary` output (``controller``,
    ``late_rate_mean``, ``late_rate_lo``, ``late_rate_hi``). No bar for a NaN interval.
    """
    _require(summary_df, ("controller", "late_rate_mean", "late_rate_lo", "late_rate_hi"),
             "summary_df")
    with _figure(2.2) as (fig, (ax,)):
        _bars_with_ci(ax, _ordered_summary(summary_df), "late_rate_mean", "late_rate_lo",
                      "late_rate_hi", 1.0)
        ax.set_ylabel("mean late rate (ratio)")
        return _save(fig, out_stem)


def fig_wakeup_rate(summary_df: pd.DataFrame, out_stem: str | os.PathLike[str]) -> list[Path]:
    """Paper Fig. 6: wake-up rate (% of trips) per controller with Clopper–Pearson CI.

    summary_df: :func:`analysis.stats.controller_summary` output (``controller``,
    ``wake_rate``, ``wake_rate_lo``, ``wake_rate_hi`` and, if present, ``n_woke`` and
    ``n_trips``, printed as "k/n" above each bar).
    """
    _require(summary_df, ("controller", "wake_rate", "wake_rate_lo", "wake_rate_hi"),
             "summary_df")
    s = _ordered_summary(summary_df)
    with _figure(2.2) as (fig, (ax,)):
        _bars_with_ci(ax, s, "wake_rate", "wake_rate_lo", "wake_rate_hi", 100.0)
        if {"n_woke", "n_trips"} <= set(s.columns):
            top = s["wake_rate_hi"].fillna(s["wake_rate"]).to_numpy(float) * 100.0
            for i, (k, n) in enumerate(zip(s["n_woke"], s["n_trips"], strict=True)):
                ax.text(i, top[i] + 2.0, f"{int(k)}/{int(n)}", ha="center", va="bottom",
                        fontsize=6)
        ax.set_ylim(0.0, 112.0)
        ax.set_ylabel("wake-up rate (%)")
        return _save(fig, out_stem)


def fig_reward(
    eps_threshold: float,
    rise_rate: float,
    out_stem: str | os.PathLike[str],
    reward_fn: Callable[[np.ndarray], np.ndarray],
) -> list[Path]:
    """Paper Fig. 2: the reward R(ε) over ε = ETA/ATA, marking ε_th and ε = 1.

    reward_fn: the env's reward, vectorised (``reward_fn(eps_array) -> array``), passed in
    so this module does not depend on the env; ``eps_threshold`` (ε_th) and ``rise_rate``
    are the settings it was built with (``rise_rate`` is shown in the legend).
    """
    if not 0.0 < eps_threshold < 1.0:
        raise ValueError(f"eps_threshold must lie in (0, 1), got {eps_threshold}")
    eps = np.linspace(max(0.0, eps_threshold - 0.25), 1.2, 600)
    r = np.asarray(reward_fn(eps), dtype=float)
    if r.shape != eps.shape:
        raise ValueError(f"reward_fn returned shape {r.shape} for input shape {eps.shape}")
    with _figure(2.0) as (fig, (ax,)):
        ax.plot(eps, r, color=PALETTE[0], label=f"R(ε), rise rate {rise_rate:g}")
        ax.axvline(eps_threshold, color="0.4", ls="--", lw=0.7)
        ax.axvline(1.0, color="0.4", ls=":", lw=0.7)
        ax.annotate("ε$_{th}$", (eps_threshold, 0.5), xytext=(3, 0),
                    textcoords="offset points", ha="left", va="center")
        ax.set_xlabel("ε = ETA / ATA")
        ax.set_ylabel("reward R(ε)")
        ax.set_xlim(eps[0], eps[-1])
        ax.set_ylim(-0.05, 1.1)
        ax.legend(loc="upper left")
        return _save(fig, out_stem)


def fig_route(
    polyline_xy_m: np.ndarray,
    checkpoints_xy_m: np.ndarray,
    junctions_xy_m: np.ndarray,
    junction_controls: Sequence[str],
    out_stem: str | os.PathLike[str],
) -> list[Path]:
    """Route map: the route's polyline (m), numbered checkpoints, junctions by control.

    polyline_xy_m: (n, 2) route geometry; checkpoints_xy_m: (k, 2); junctions_xy_m:
    (j, 2) with ``junction_controls`` (length j) from ``envs.route.CONTROLS``
    ("signal", "stop", "yield", "none").
    """
    line = np.asarray(polyline_xy_m, dtype=float).reshape(-1, 2)
    cps = np.asarray(checkpoints_xy_m, dtype=float).reshape(-1, 2)
    jct = np.asarray(junctions_xy_m, dtype=float).reshape(-1, 2)
    controls = [str(c) for c in junction_controls]
    if len(controls) != len(jct):
        raise ValueError(f"{len(jct)} junctions but {len(controls)} controls")
    unknown = sorted(set(controls) - set(CONTROL_MARKERS))
    if unknown:
        raise ValueError(f"unknown junction control(s) {unknown}; known {list(CONTROL_MARKERS)}")
    with _figure(3.3) as (fig, (ax,)):
        ax.plot(line[:, 0], line[:, 1], color="0.35", lw=1.2, zorder=1, label="route")
        colors = dict(zip(CONTROL_MARKERS, PALETTE[1:], strict=False))
        for control, (marker, label) in CONTROL_MARKERS.items():
            sel = np.array([c == control for c in controls], dtype=bool)
            if sel.any():
                ax.scatter(jct[sel, 0], jct[sel, 1], marker=marker, s=22,
                           facecolors="none" if control == "none" else colors[control],
                           edgecolors=colors[control], linewidths=0.8, zorder=3, label=label)
        if len(cps):
            ax.scatter(cps[:, 0], cps[:, 1], marker="o", s=14, color=PALETTE[0], zorder=4,
                       label="checkpoint")
            for i, (x, y) in enumerate(cps):
                ax.annotate(str(i), (x, y), xytext=(2.5, 2.5), textcoords="offset points",
                            fontsize=6, color=PALETTE[0])
        if len(line):
            ax.plot(*line[0], marker=">", color="0.1", ms=5, ls="", zorder=5, label="start")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.01), ncol=3, borderaxespad=0.0,
                  handletextpad=0.3, columnspacing=0.8)
        return _save(fig, out_stem)


def _legend_headroom(ax: Axes) -> None:
    """Raise the top of ``ax`` by 45 % and put a one-row legend into that free band."""
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi + 0.45 * (hi - lo))
    ax.legend(loc="upper left", ncol=3, handlelength=1.2, columnspacing=0.8,
              borderaxespad=0.2)


def _section_boundaries_s(record: TripRecord, t: np.ndarray) -> np.ndarray:
    ticks = record.ticks or {}
    if "section" in ticks and len(ticks["section"]) == len(t) and len(t) > 1:
        sec = np.asarray(ticks["section"])
        return t[1:][np.diff(sec) != 0]
    if "ata_s" in record.sections.columns and len(record.sections) > 1:
        return np.asarray(record.sections["ata_s"], dtype=float)[:-1]
    return np.array([])


def fig_trip_timeseries(
    record: TripRecord, wake_threshold_mps2: float, out_stem: str | os.PathLike[str]
) -> list[Path]:
    """One trip over time: stacked panels sharing the time axis (s).

    1. speed (m/s); 2. car acceleration, longitudinal / lateral / vertical (m/s²);
    3. wrist acceleration magnitude, true and Kalman-estimated, with the wake threshold
    (m/s²); 4. aggressiveness level. Section boundaries are thin vertical lines on every
    panel; a wake-up is marked in red. Needs the record's ticks.
    """
    if record.ticks is None:
        raise ValueError("fig_trip_timeseries needs a record with ticks")
    tk = record.ticks
    need = ("time_s", "speed_mps", "accel_long_mps2", "accel_lat_mps2", "accel_vert_mps2",
            "wrist_true_mps2", "wrist_sensed_mps2", "level")
    missing = [k for k in need if k not in tk]
    if missing:
        raise ValueError(f"record ticks lack {missing}")
    t = np.asarray(tk["time_s"], dtype=float)
    bounds = _section_boundaries_s(record, t)
    wake_t = np.nan
    sec = record.sections
    if len(sec) and np.asarray(sec["woke"], dtype=bool).any():
        wake_t = float(sec.loc[np.asarray(sec["woke"], dtype=bool), "wake_time_s"].iloc[0])
    with _figure(4.6, nrows=4, sharex=True) as (fig, axes):
        ax_v, ax_a, ax_w, ax_l = axes
        ax_v.plot(t, tk["speed_mps"], color=PALETTE[0])
        ax_v.set_ylabel("speed\n(m/s)")
        for key, label, color in (("accel_long_mps2", "long.", PALETTE[0]),
                                  ("accel_lat_mps2", "lat.", PALETTE[1]),
                                  ("accel_vert_mps2", "vert.", PALETTE[2])):
            ax_a.plot(t, tk[key], color=color, lw=0.7, label=label)
        ax_a.set_ylabel("car acc.\n(m/s²)")
        _legend_headroom(ax_a)
        ax_w.plot(t, tk["wrist_true_mps2"], color="0.2", lw=0.7, label="true")
        ax_w.plot(t, tk["wrist_sensed_mps2"], color=PALETTE[4], lw=0.7, label="estimated")
        ax_w.axhline(wake_threshold_mps2, color=PALETTE[1], ls="--", lw=0.8, label="wake thr.")
        ax_w.set_ylabel("wrist acc.\n(m/s²)")
        ax_w.set_ylim(bottom=0.0)
        _legend_headroom(ax_w)
        ax_l.step(t, tk["level"], where="post", color=PALETTE[3])
        ax_l.set_ylabel("level")
        ax_l.set_ylim(-0.5, 10.5)
        ax_l.set_yticks([0, 5, 10])
        ax_l.set_xlabel("time (s)")
        for ax in axes:
            for b in bounds:
                ax.axvline(b, color="0.75", lw=0.4, zorder=0)
            if np.isfinite(wake_t):
                ax.axvline(wake_t, color=PALETTE[1], lw=0.9, zorder=1)
        if np.isfinite(wake_t):
            ax_v.annotate("wake-up", (wake_t, 1.0), xycoords=("data", "axes fraction"),
                          xytext=(-2, -2), textcoords="offset points", ha="right", va="top",
                          color=PALETTE[1], fontsize=7)
        if len(t):
            ax_l.set_xlim(t[0], t[-1])
        fig.align_ylabels(axes)
        return _save(fig, out_stem)


def fig_tradeoff(
    results_df: pd.DataFrame,
    out_stem: str | os.PathLike[str],
    curves: dict[str, list[str]] | None = None,
    *,
    level: float = 0.95,
    n_boot: int = 10_000,
    seed: int = 0,
) -> list[Path]:
    """Each controller's mean relative movement vs mean late rate, with CI crosses.

    results_df: one row per trip (``controller``, ``late_rate``, ``rel_max_movement``).
    The cross arms are percentile-bootstrap intervals of the two means
    (:func:`analysis.stats.bootstrap_mean_ci`, seeded). ``curves`` names polylines that
    join controllers' means in the given order (e.g. the fixed levels 0..10); every
    controller named in a curve must be present in ``results_df``.
    """
    _require(results_df, ("controller", "late_rate", "rel_max_movement"), "results_df")
    names = results_df["controller"].astype(str)
    order = sorted_controllers(names)
    colors, markers = controller_colors(order), controller_markers(order)
    pts: dict[str, tuple[float, float, float, float, float, float]] = {}
    for name in order:
        g = results_df[names == name]
        pts[name] = (*bootstrap_mean_ci(g["late_rate"], level, n_boot, seed),
                     *bootstrap_mean_ci(g["rel_max_movement"], level, n_boot, seed))
    curves = curves or {}
    for cname, members in curves.items():
        missing = [m for m in members if m not in pts]
        if missing:
            raise ValueError(f"curve {cname!r} names controllers without trips: {missing}")
    with _figure(2.9) as (fig, (ax,)):
        for i, (cname, members) in enumerate(curves.items()):
            xs = [pts[m][0] for m in members]
            ys = [pts[m][3] for m in members]
            ax.plot(xs, ys, color="0.55", lw=0.8, ls=("-", "--", ":", "-.")[i % 4], zorder=1,
                    label=cname)
        for name in order:
            x, xlo, xhi, y, ylo, yhi = pts[name]
            xerr = None if np.isnan(xlo) else [[x - xlo], [xhi - x]]
            yerr = None if np.isnan(ylo) else [[y - ylo], [yhi - y]]
            ax.errorbar([x], [y], xerr=xerr, yerr=yerr, fmt=markers[name], color=colors[name],
                        ms=4, elinewidth=0.8, capsize=1.5, label=name, zorder=3)
        _threshold_guides(ax)
        ax.set_xlabel("mean late rate (ratio)")
        ax.set_ylabel("mean rel. max. movement (ratio)")
        ax.set_xlim(left=0.0)
        ax.set_ylim(bottom=0.0)
        ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.01), ncol=4, borderaxespad=0.0,
                  handletextpad=0.2, columnspacing=0.8)
        return _save(fig, out_stem)
