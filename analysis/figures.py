"""Every figure of the toolkit, drawn from saved results only (never simulates;
docs/architecture.md: analysis reads results, it does not produce them).

Paper figures (arXiv 2506.06459): Fig. 2 reward function (:func:`draw_reward`), Fig. 3 PPO
convergence (:func:`draw_convergence`), Fig. 4 movement-vs-late-rate cloud
(:func:`draw_cloud`), Fig. 5 mean late rate (:func:`draw_late_rate`), Fig. 6 wake-up rate
(:func:`draw_wakeup_rate`). Beyond the paper: route map (:func:`draw_route`), one trip's
time series (:func:`draw_trip_timeseries`) and the controllers' trade-off with confidence
crosses (:func:`draw_tradeoff`).

Two layers:

* ``draw_*(ax, data, ...)`` draw onto a given matplotlib :class:`~matplotlib.axes.Axes`
  (the time series onto four) and return it, so a figure can be a panel of a larger one or
  live in a notebook; wrap them in :func:`paper_style` for the paper's 8-pt look.
* ``fig_*(data, ..., out_stem)`` are thin savers: a one-column figure (3.5 in wide, 8-pt
  text) → ``draw_*`` → :func:`save_figure`, which writes ``<out_stem>.png`` (300 dpi) and
  ``<out_stem>.pdf`` and returns their paths. Both files are rendered to temporary files
  in the target folder and only then moved into place (``envs.io.atomic_path``), so an
  interrupted or failed render leaves neither a partial file nor a stray temporary one.

Controllers appear in :func:`analysis.stats.sorted_controllers` order and take their style
from :func:`controller_styles`: fixed-level controllers (``actn:<level>``) a colour of the
sequential :data:`FIXED_LEVEL_CMAP` by level (0 light … 10 dark) and a circle, every other
controller a colour of the fixed :data:`PALETTE` in that order and a non-circle marker, so
every entry of a figure has its own (colour, marker) pair and all figures of one results
table agree.
Comfort classes come from :func:`analysis.metrics.class_column` (the single definition).
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402  (backend must be chosen first)
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from analysis.convergence import mean_band, running_mean  # noqa: E402
from analysis.metrics import (  # noqa: E402
    GOOD_LATE_RATE_BELOW,
    GOOD_MOVEMENT_BELOW,
    POOR_LATE_RATE_ABOVE,
    POOR_MOVEMENT_ABOVE,
    class_column,
)
from analysis.stats import sorted_controllers  # noqa: E402
from envs.gym.record import TripRecord  # noqa: E402
from envs.io import atomic_path  # noqa: E402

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
#: Sequential colormap of the fixed levels: ``actn:<level>`` coloured by level over
#: :data:`FIXED_LEVEL_RANGE` of the map (its palest end left out: too pale on white).
FIXED_LEVEL_CMAP = "viridis_r"
FIXED_LEVEL_RANGE = (0.12, 1.0)
#: Marker of the fixed levels (other controllers never get it).
FIXED_LEVEL_MARKER = "o"
#: A fixed-level controller's name: the spec ``actn:<level>`` (level 0..10).
_FIXED_LEVEL = re.compile(r"actn:(?:level=)?(\d+(?:\.\d*)?)")

#: Bubble areas (pt²) of the paper's Fig. 4 classes: good large, acceptable medium, poor small.
CLASS_SIZES_PT2 = {"good": 70.0, "acceptable": 30.0, "poor": 9.0}

#: Junction control → (marker, label) on the route map (controls of ``envs.maps.route.CONTROLS``).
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


def fixed_level(name: str) -> float | None:
    """The level of a fixed-level controller name (``actn:<level>``, 0..10), else None."""
    m = _FIXED_LEVEL.fullmatch(str(name).strip())
    if m is None:
        return None
    level = float(m.group(1))
    return level if 0.0 <= level <= 10.0 else None


def controller_styles(names: Iterable[str]) -> dict[str, tuple[str, str]]:
    """(colour hex, marker) of each controller, in sorted-controller order; every pair is
    distinct.

    Fixed levels (:func:`fixed_level`): :data:`FIXED_LEVEL_CMAP` at their level, marker
    :data:`FIXED_LEVEL_MARKER`. Others: :data:`PALETTE` in order, with the markers other
    than the fixed levels' (the next one each time the palette wraps). A pair already taken
    (e.g. ``actn:5`` and ``actn:5.0``) moves on to the next marker.
    """
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    cmap = colormaps[FIXED_LEVEL_CMAP]
    lo, hi = FIXED_LEVEL_RANGE
    other_markers = [m for m in MARKERS if m != FIXED_LEVEL_MARKER]
    styles: dict[str, tuple[str, str]] = {}
    taken: set[tuple[str, str]] = set()
    n_other = 0
    for name in sorted_controllers(names):
        level = fixed_level(name)
        if level is not None:
            color, k = to_hex(cmap(lo + (hi - lo) * level / 10.0)), 0
            ring = [FIXED_LEVEL_MARKER, *other_markers]
        else:
            color = PALETTE[n_other % len(PALETTE)]
            k = (n_other // len(PALETTE)) % len(other_markers)
            ring = other_markers
            n_other += 1
        for step in range(len(ring)):
            marker = ring[(k + step) % len(ring)]
            if (color, marker) not in taken:
                break
        styles[name] = (color, marker)
        taken.add((color, marker))
    return styles


def controller_colors(names: Iterable[str]) -> dict[str, str]:
    """Colour of each controller (:func:`controller_styles`)."""
    return {n: c for n, (c, _) in controller_styles(names).items()}


def controller_markers(names: Iterable[str]) -> dict[str, str]:
    """Marker of each controller (:func:`controller_styles`)."""
    return {n: m for n, (_, m) in controller_styles(names).items()}


def paper_style() -> contextlib.AbstractContextManager:
    """The paper's 8-pt matplotlib style as a context (draw and save inside it)."""
    return plt.rc_context(_RC)


@contextlib.contextmanager
def _figure(
    height_in: float, nrows: int = 1, sharex: bool = False
) -> Iterator[tuple[Figure, list[Axes]]]:
    """A column-wide figure under the 8-pt style; closed on exit, whatever happens."""
    with paper_style():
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


def save_figure(fig: Figure, out_stem: str | os.PathLike[str]) -> list[Path]:
    """Render ``fig`` to ``<out_stem>.png`` (300 dpi) and ``.pdf``, atomically: both are
    rendered to temporary files first and moved into place only when both succeeded."""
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


#: Axis labels of the movement / late-rate plane (Figs. 4 and the trade-off): both are
#: ratios, movement to the wake threshold, lateness to the ETA (docs/evaluation.md).
MOVEMENT_LABEL = "rel. max. movement\n(peak wrist accel. / wake threshold)"
LATE_LABEL = "late rate ((ATA − ETA) / ETA)"
#: Legend entry of the class-bound guide lines.
GUIDE_LABEL = "class bounds"


def _threshold_guides(ax: Axes) -> None:
    """Dashed lines at the paper's Fig. 4 class thresholds (movement 0.4/0.8, late rate 1/2;
    the constants of :mod:`analysis.metrics`), each labelled with what it bounds: a trip is
    *good* below both good bounds, *poor* above either poor bound, else *acceptable*."""
    style = {"color": "0.6", "lw": 0.5, "ls": "--", "zorder": 0}
    text = {"color": "0.4", "fontsize": 5.5, "zorder": 1}
    for y, word in ((GOOD_MOVEMENT_BELOW, "good <"), (POOR_MOVEMENT_ABOVE, "poor >")):
        ax.axhline(y, **style)
        ax.text(0.995, y, f"{word} {y:g}", transform=ax.get_yaxis_transform(), ha="right",
                va="bottom", **text)
    for x, word in ((GOOD_LATE_RATE_BELOW, "good <"), (POOR_LATE_RATE_ABOVE, "poor >")):
        ax.axvline(x, **style)
        ax.text(x, 0.01, f"{word} {x:g}", transform=ax.get_xaxis_transform(), ha="right",
                va="bottom", rotation=90, **text)


def _guide_handle() -> Line2D:
    return Line2D([], [], color="0.6", lw=0.5, ls="--", label=GUIDE_LABEL)


# ------------------------------------------------------------------------------ Fig. 4 cloud
def draw_cloud(ax: Axes, results_df: pd.DataFrame) -> Axes:
    """Paper Fig. 4 onto ``ax``: relative maximum movement vs late rate, a bubble per trip.

    results_df: one row per trip with ``controller``, ``late_rate``, ``rel_max_movement``
    (ratios) and optionally ``class`` (:func:`analysis.metrics.class_column` if absent).
    Colour per controller; bubble area by class (good large, acceptable medium, poor small).
    """
    _require(results_df, ("controller", "late_rate", "rel_max_movement"), "results_df")
    classes = class_column(results_df)
    names = results_df["controller"].astype(str)
    colors = controller_colors(names)
    markers = controller_markers(names)
    for name in sorted_controllers(names):
        sel = names == name
        g = results_df[sel]
        sizes = [CLASS_SIZES_PT2[c] for c in classes[sel]]
        ax.scatter(g["late_rate"], g["rel_max_movement"], s=sizes, c=colors[name],
                   marker=markers[name], alpha=0.7, edgecolors="white", linewidths=0.4,
                   label=name, zorder=2)
    _threshold_guides(ax)
    ax.set_xlabel(LATE_LABEL)
    ax.set_ylabel(MOVEMENT_LABEL)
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
    ] + [_guide_handle()]
    ax.legend(handles=size_handles, loc="upper right", handletextpad=0.2, labelspacing=0.5)
    return ax


def fig_cloud(results_df: pd.DataFrame, out_stem: str | os.PathLike[str]) -> list[Path]:
    """Paper Fig. 4 saved to ``<out_stem>.png/.pdf`` (:func:`draw_cloud`)."""
    with _figure(2.9) as (fig, (ax,)):
        draw_cloud(ax, results_df)
        return save_figure(fig, out_stem)


# ------------------------------------------------------------------ Figs. 5 and 6: bars + CI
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


def draw_late_rate(ax: Axes, summary_df: pd.DataFrame) -> Axes:
    """Paper Fig. 5 onto ``ax``: mean late rate per controller with its bootstrap CI.

    summary_df: :func:`analysis.stats.controller_summary` output (``controller``,
    ``late_rate_mean``, ``late_rate_lo``, ``late_rate_hi``). No bar for a NaN interval.
    """
    _require(summary_df, ("controller", "late_rate_mean", "late_rate_lo", "late_rate_hi"),
             "summary_df")
    _bars_with_ci(ax, _ordered_summary(summary_df), "late_rate_mean", "late_rate_lo",
                  "late_rate_hi", 1.0)
    ax.set_ylabel("mean late rate (ratio)")
    return ax


def fig_late_rate(summary_df: pd.DataFrame, out_stem: str | os.PathLike[str]) -> list[Path]:
    """Paper Fig. 5 saved to ``<out_stem>.png/.pdf`` (:func:`draw_late_rate`)."""
    with _figure(2.2) as (fig, (ax,)):
        draw_late_rate(ax, summary_df)
        return save_figure(fig, out_stem)


def draw_wakeup_rate(ax: Axes, summary_df: pd.DataFrame) -> Axes:
    """Paper Fig. 6 onto ``ax``: wake-up rate (% of trips) per controller, Clopper–Pearson CI.

    summary_df: :func:`analysis.stats.controller_summary` output (``controller``,
    ``wake_rate``, ``wake_rate_lo``, ``wake_rate_hi`` and, if present, ``n_woke`` and
    ``n_trips``, printed as "k/n" above each bar).
    """
    _require(summary_df, ("controller", "wake_rate", "wake_rate_lo", "wake_rate_hi"),
             "summary_df")
    s = _ordered_summary(summary_df)
    _bars_with_ci(ax, s, "wake_rate", "wake_rate_lo", "wake_rate_hi", 100.0)
    if {"n_woke", "n_trips"} <= set(s.columns):
        top = s["wake_rate_hi"].fillna(s["wake_rate"]).to_numpy(float) * 100.0
        for i, (k, n) in enumerate(zip(s["n_woke"], s["n_trips"], strict=True)):
            ax.text(i, top[i] + 2.0, f"{int(k)}/{int(n)}", ha="center", va="bottom",
                    fontsize=6)
    ax.set_ylim(0.0, 112.0)
    ax.set_ylabel("wake-up rate (%)")
    return ax


def fig_wakeup_rate(summary_df: pd.DataFrame, out_stem: str | os.PathLike[str]) -> list[Path]:
    """Paper Fig. 6 saved to ``<out_stem>.png/.pdf`` (:func:`draw_wakeup_rate`)."""
    with _figure(2.2) as (fig, (ax,)):
        draw_wakeup_rate(ax, summary_df)
        return save_figure(fig, out_stem)


# ----------------------------------------------------------------------------- Fig. 2 reward
def draw_reward(
    ax: Axes,
    eps_threshold: float,
    rise_rate: float,
    reward_fn: Callable[[np.ndarray], np.ndarray],
) -> Axes:
    """Paper Fig. 2 onto ``ax``: the reward R(ε) over ε = ETA/ATA, marking ε_th and ε = 1.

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
    return ax


def fig_reward(
    eps_threshold: float,
    rise_rate: float,
    out_stem: str | os.PathLike[str],
    reward_fn: Callable[[np.ndarray], np.ndarray],
) -> list[Path]:
    """Paper Fig. 2 saved to ``<out_stem>.png/.pdf`` (:func:`draw_reward`)."""
    with _figure(2.0) as (fig, (ax,)):
        draw_reward(ax, eps_threshold, rise_rate, reward_fn)
        return save_figure(fig, out_stem)


# -------------------------------------------------------------------------------- route map
def draw_route(
    ax: Axes,
    polyline_xy_m: np.ndarray,
    checkpoints_xy_m: np.ndarray,
    junctions_xy_m: np.ndarray,
    junction_controls: Sequence[str],
) -> Axes:
    """Route map onto ``ax``: the route's polyline (m), numbered checkpoints, junctions.

    polyline_xy_m: (n, 2) route geometry; checkpoints_xy_m: (k, 2); junctions_xy_m:
    (j, 2) with ``junction_controls`` (length j) from ``envs.maps.route.CONTROLS``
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
    return ax


def fig_route(
    polyline_xy_m: np.ndarray,
    checkpoints_xy_m: np.ndarray,
    junctions_xy_m: np.ndarray,
    junction_controls: Sequence[str],
    out_stem: str | os.PathLike[str],
) -> list[Path]:
    """Route map saved to ``<out_stem>.png/.pdf`` (:func:`draw_route`)."""
    with _figure(3.3) as (fig, (ax,)):
        draw_route(ax, polyline_xy_m, checkpoints_xy_m, junctions_xy_m, junction_controls)
        return save_figure(fig, out_stem)


# ------------------------------------------------------------------------- trip time series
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


#: Panels of :func:`draw_trip_timeseries`, top to bottom.
TIMESERIES_PANELS = ("speed", "car acceleration", "wrist acceleration", "level")


def draw_trip_timeseries(
    axes: Sequence[Axes], record: TripRecord, wake_threshold_mps2: float
) -> Sequence[Axes]:
    """One trip over time onto four stacked ``axes`` (best sharing x; time in s).

    1. speed (m/s); 2. car acceleration, longitudinal / lateral / vertical (m/s²);
    3. wrist acceleration magnitude, true and Kalman-estimated, with the wake threshold
    (m/s²); 4. aggressiveness level. Section boundaries are thin vertical lines on every
    panel; a wake-up is marked in red. Needs the record's ticks. Returns ``axes``.
    """
    if len(axes) != len(TIMESERIES_PANELS):
        raise ValueError(f"draw_trip_timeseries needs {len(TIMESERIES_PANELS)} axes, "
                         f"got {len(axes)}")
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
    ax_v.figure.align_ylabels(list(axes))
    return axes


def fig_trip_timeseries(
    record: TripRecord, wake_threshold_mps2: float, out_stem: str | os.PathLike[str]
) -> list[Path]:
    """One trip's time series saved to ``<out_stem>.png/.pdf`` (:func:`draw_trip_timeseries`;
    four panels sharing the time axis)."""
    if record.ticks is None:
        raise ValueError("fig_trip_timeseries needs a record with ticks")
    with _figure(4.6, nrows=4, sharex=True) as (fig, axes):
        draw_trip_timeseries(axes, record, wake_threshold_mps2)
        return save_figure(fig, out_stem)


# ---------------------------------------------------------------------------------- trade-off
#: Columns of :func:`analysis.stats.controller_summary` that :func:`draw_tradeoff` reads.
TRADEOFF_COLUMNS = ("controller", "late_rate_mean", "late_rate_lo", "late_rate_hi",
                    "rel_max_movement_mean", "rel_max_movement_lo", "rel_max_movement_hi")


def tradeoff_curves(controllers: Iterable[str]) -> dict[str, list[str]]:
    """The polylines of the trade-off figure: the fixed levels (``actn:<k>``) and each level
    sweep of one controller family (``mpc-osqp:level=2``, ``mpc-osqp:level=5`` …, the other
    options equal), each in increasing level; only curves of two or more controllers."""
    curves: dict[str, list[tuple[float, str]]] = {}
    for name in dict.fromkeys(controllers):
        level = fixed_level(name)
        if level is not None:
            curves.setdefault("fixed levels", []).append((level, name))
            continue
        m = re.search(r"(?:^|[:,])level=([0-9]+(?:\.[0-9]+)?)(?=,|$)", name)
        if m is None or "=" in name.split(":", 1)[0]:  # no level, or a labelled spec
            continue
        rest = (name[:m.start()] + name[m.end():]).rstrip(":,").replace(":,", ":")
        curves.setdefault(rest, []).append((float(m.group(1)), name))
    return {k: [n for _, n in sorted(v)] for k, v in curves.items() if len(v) > 1}


def draw_tradeoff(
    ax: Axes, summary_df: pd.DataFrame, curves: Mapping[str, Sequence[str]] | None = None
) -> Axes:
    """Each controller's mean relative movement vs mean late rate onto ``ax``, CI crosses.

    summary_df: :func:`analysis.stats.controller_summary` output; the cross arms are its
    percentile-bootstrap intervals of the two means (``late_rate_lo/_hi``,
    ``rel_max_movement_lo/_hi``). ``curves`` names polylines that join controllers' means
    in the given order (e.g. the fixed levels 0..10); every controller named in a curve
    must be in ``summary_df``.
    """
    _require(summary_df, TRADEOFF_COLUMNS, "summary_df (analysis.stats.controller_summary)")
    s = _ordered_summary(summary_df)
    order = list(s["controller"])
    colors, markers = controller_colors(order), controller_markers(order)
    pts: dict[str, tuple[float, ...]] = {
        r["controller"]: tuple(float(r[c]) for c in TRADEOFF_COLUMNS[1:])
        for _, r in s.iterrows()
    }
    curves = dict(curves or {})
    for cname, members in curves.items():
        missing = [m for m in members if m not in pts]
        if missing:
            raise ValueError(f"curve {cname!r} names controllers without trips: {missing}")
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
    ax.plot([], [], color="0.6", lw=0.5, ls="--", label=GUIDE_LABEL)
    ax.set_xlabel(f"mean {LATE_LABEL}")
    ax.set_ylabel(f"mean {MOVEMENT_LABEL}")
    ax.set_xlim(left=0.0)
    ax.set_ylim(bottom=0.0)
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.01), ncol=4, borderaxespad=0.0,
              handletextpad=0.2, columnspacing=0.8)
    return ax


def fig_tradeoff(
    summary_df: pd.DataFrame,
    out_stem: str | os.PathLike[str],
    curves: Mapping[str, Sequence[str]] | None = None,
) -> list[Path]:
    """Trade-off figure saved to ``<out_stem>.png/.pdf`` (:func:`draw_tradeoff`).

    summary_df: :func:`analysis.stats.controller_summary` output (not the per-trip table:
    the intervals are the summary's, nothing is bootstrapped again here).
    """
    with _figure(2.9) as (fig, (ax,)):
        draw_tradeoff(ax, summary_df, curves)
        return save_figure(fig, out_stem)


# ---------------------------------------------------------------------- Fig. 3 convergence
def draw_convergence(
    ax: Axes,
    curves: Mapping[str, np.ndarray],
    conv: Mapping[str, int | None],
    window: int,
    labels: Mapping[str, str] | None = None,
) -> Axes:
    """Paper Fig. 3 onto ``ax``: running-mean accumulated reward vs training iteration.

    curves: policy → (seeds, iterations) accumulated episode rewards (NaN: no episode ended;
    :func:`analysis.convergence.reward_curve`); conv: policy → convergence iteration of the
    mean curve (:func:`analysis.convergence.convergence_iteration`, None: not converged),
    marked by a dotted line; window: running-mean window (iterations). Per policy the mean
    over seeds with its 95 % Student-t band (:func:`analysis.convergence.mean_band`), the
    lower edge clipped at 0 (R(ε) ≥ 0, so the accumulated reward is too).
    """
    labels = labels or {}
    if not curves:
        raise ValueError("draw_convergence needs at least one policy's curves")
    for i, (policy, c) in enumerate(curves.items()):
        color = PALETTE[i % len(PALETTE)]
        sm = np.vstack([running_mean(row, window) for row in np.atleast_2d(c)])
        mean, lo, hi = mean_band(sm)
        lo = np.maximum(lo, 0.0)
        x = np.arange(1, sm.shape[1] + 1)
        it = conv.get(policy)
        label = f"{labels.get(policy, policy)} (n={len(sm)}, conv. {it if it else '—'})"
        ax.plot(x, mean, color=color, label=label)
        ax.fill_between(x, lo, hi, color=color, alpha=0.25, lw=0)
        if it:
            ax.axvline(it, color=color, ls=":", lw=0.8)
    ax.set_xlabel("training iteration")
    ax.set_ylabel(f"accumulated reward\n(running mean, {window} it.)")
    first = np.atleast_2d(next(iter(curves.values())))
    ax.set_xlim(1, max(first.shape[1], 2))
    ax.legend(loc="lower right")
    return ax


def fig_convergence(
    curves: Mapping[str, np.ndarray],
    conv: Mapping[str, int | None],
    window: int,
    out_stem: str | os.PathLike[str],
    labels: Mapping[str, str] | None = None,
) -> list[Path]:
    """Paper Fig. 3 saved to ``<out_stem>.png/.pdf`` (:func:`draw_convergence`)."""
    with _figure(2.2) as (fig, (ax,)):
        draw_convergence(ax, curves, conv, window, labels)
        return save_figure(fig, out_stem)


#: Verdict → cell colour of the sensitivity grid (n/a and unknown: white).
VERDICT_COLORS = {"holds": "#4daf4a", "refuted": "#e41a1c", "undecided": "#bdbdbd",
                  "n/a": "#ffffff"}


def draw_sensitivity(ax: Axes, table: pd.DataFrame) -> Axes:
    """The claims' sensitivity grid onto ``ax``: one row per claim (``table``'s index), one
    column per variant, each cell coloured and labelled by its verdict (holds / refuted /
    undecided / n/a; ``toolkit.sensitivity.run_sensitivity``)."""
    import textwrap

    from matplotlib.patches import Rectangle

    if table.empty:
        raise ValueError("draw_sensitivity needs at least one claim and one variant")
    n_rows, n_cols = table.shape
    for i, claim in enumerate(table.index):
        for j, variant in enumerate(table.columns):
            verdict = str(table.loc[claim, variant])
            ax.add_patch(Rectangle((j, i), 1, 1, facecolor=VERDICT_COLORS.get(verdict, "#ffffff"),
                                   edgecolor="white", lw=1.0))
            ax.text(j + 0.5, i + 0.5, verdict, ha="center", va="center", fontsize=6)
    ax.set_xlim(0, n_cols)
    ax.set_ylim(n_rows, 0)
    ax.set_xticks(np.arange(n_cols) + 0.5)
    ax.set_xticklabels(list(table.columns), rotation=40, ha="right")
    ax.set_yticks(np.arange(n_rows) + 0.5)
    ax.set_yticklabels([textwrap.fill(str(c), 28) for c in table.index])
    ax.tick_params(length=0)
    for side in ax.spines.values():
        side.set_visible(False)
    ax.set_xlabel("variant (one invented part changed)")
    return ax


def fig_sensitivity(table: pd.DataFrame, out_stem: str | os.PathLike[str]) -> list[Path]:
    """The sensitivity grid (:func:`draw_sensitivity`) saved to ``<out_stem>.png/.pdf``."""
    n_rows, n_cols = table.shape
    with paper_style():
        fig, ax = plt.subplots(figsize=(max(COLUMN_WIDTH_IN, 2.0 + 0.6 * n_cols),
                                        1.2 + 0.45 * n_rows))
        try:
            draw_sensitivity(ax, table)
            fig.tight_layout()
            return save_figure(fig, out_stem)
        finally:
            plt.close(fig)


def draw_regret(ax: Axes, regret_df: pd.DataFrame, column: str = "reward_regret") -> Axes:
    """Regret against the clairvoyant bound onto ``ax``: one horizontal bar per controller
    with its paired cluster-bootstrap interval (:func:`analysis.regret.regret_table` output;
    ``column`` is ``reward_regret`` or ``late_gap``)."""
    _require(regret_df, ("controller", column, f"{column}_lo", f"{column}_hi"), "regret_df")
    df = regret_df.sort_values(column).reset_index(drop=True)
    y = np.arange(len(df))
    val = df[column].to_numpy(float)
    err = np.vstack([val - df[f"{column}_lo"].to_numpy(float),
                     df[f"{column}_hi"].to_numpy(float) - val])
    ax.barh(y, val, xerr=np.clip(err, 0.0, None), color="#4c72b0", capsize=2, height=0.6)
    ax.axvline(0.0, color="black", lw=0.6)
    ax.set_yticks(y)
    ax.set_yticklabels(df["controller"].astype(str))
    ax.set_xlabel("reward regret R(bound) − R(controller)" if column == "reward_regret"
                  else "late-rate gap late(controller) − late(bound)")
    return ax


def fig_regret(regret_df: pd.DataFrame, out_stem: str | os.PathLike[str]) -> list[Path]:
    """Both regrets side by side (:func:`draw_regret`) saved to ``<out_stem>.png/.pdf``."""
    with paper_style():
        fig, axes = plt.subplots(1, 2, figsize=(2 * COLUMN_WIDTH_IN,
                                                1.0 + 0.28 * len(regret_df)), sharey=False)
        try:
            draw_regret(axes[0], regret_df, "reward_regret")
            draw_regret(axes[1], regret_df, "late_gap")
            fig.tight_layout()
            return save_figure(fig, out_stem)
        finally:
            plt.close(fig)


def diagnosis_groups(table: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """The PPO-diagnosis runs (``toolkit.diagnosis`` table: policy, variant, schedule, seed,
    iterations …) grouped as the figure shows them, one x position per (policy, variant,
    schedule), in the table's order; the label names the network, variant and iterations."""
    _require(table, ("policy", "variant", "schedule", "iterations"), "diagnosis table")
    groups = []
    for (policy, variant, _schedule), g in table.groupby(["policy", "variant", "schedule"],
                                                        sort=False):
        its = int(g["iterations"].max())
        net = {"transformer": "TF", "lstm": "LSTM", "mlp": "MLP"}.get(policy, policy)
        name = variant.replace("-", "-\n", 1) if len(variant) > 12 else variant
        groups.append((f"{net}\n{name}\n{its} it", g))
    return groups


def draw_diagnosis(ax: Axes, table: pd.DataFrame, column: str) -> Axes:
    """One dot per seed of ``column`` (``policy_level_mean``, the level the policy chooses on
    the held-out trips, ``mean_level``, or ``raw_mean_median``, the policy's Gaussian mean
    before the clip to [−1, 1], drawn on a symlog axis with the unclipped band shaded) at
    each group of :func:`diagnosis_groups`; collapsed runs (every sample clips to one level)
    in red."""
    groups = diagnosis_groups(table)
    for x, (_, g) in enumerate(groups):
        jitter = np.linspace(-0.15, 0.15, len(g)) if len(g) > 1 else np.zeros(1)
        collapsed = g["collapsed"].to_numpy(bool) if "collapsed" in g else np.zeros(len(g), bool)
        vals = g[column].to_numpy(float)
        ax.scatter(x + jitter[~collapsed], vals[~collapsed], s=14, color="#4c72b0",
                   zorder=3, label="learns a level" if x == 0 else None)
        ax.scatter(x + jitter[collapsed], vals[collapsed], s=14, color="#c44e52", marker="x",
                   zorder=3, label="collapsed (clipped)" if x == 0 else None)
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels([label for label, _ in groups], fontsize=6)
    if column == "raw_mean_median":
        ax.set_yscale("symlog", linthresh=1.0)
        ax.axhspan(-1.0, 1.0, color="0.85", zorder=0, label="inside the clip [−1, 1]")
        ax.set_ylabel("policy mean μ before the clip")
    else:
        ax.set_ylim(-0.5, 10.5)
        ax.set_ylabel({"policy_level_mean": "level the policy chooses"}.get(
            column, column.replace("_", " ")) + " (held-out trips)")
    return ax


def fig_diagnosis(table: pd.DataFrame, out_stem: str | os.PathLike[str]) -> list[Path]:
    """The PPO diagnosis: mean level and raw policy mean per seed and set-up
    (:func:`draw_diagnosis`), saved to ``<out_stem>.png/.pdf``."""
    n = len(diagnosis_groups(table))
    with paper_style():
        fig, axes = plt.subplots(1, 2, figsize=(max(2 * COLUMN_WIDTH_IN, 1.4 * n), 3.0))
        try:
            draw_diagnosis(axes[0], table, "policy_level_mean" if "policy_level_mean" in table
                           else "mean_level")
            draw_diagnosis(axes[1], table, "raw_mean_median")
            axes[1].legend(fontsize=6, loc="best")
            fig.tight_layout()
            return save_figure(fig, out_stem)
        finally:
            plt.close(fig)
