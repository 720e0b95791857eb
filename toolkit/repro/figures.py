"""The paper's Figs. 2, 4, 5, 6, the route map and trip time series, drawn by
:mod:`analysis.figures` from the saved results."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from analysis import figures
from analysis.stats import controller_summary
from toolkit.repro import options, results
from toolkit.repro.options import ReproOptions


def fig4(opts: ReproOptions) -> list[Path]:
    """Paper Fig. 4: movement vs late rate over the sampled trips."""
    df = results.ensure_results(opts)
    sample = results.sampled_trips(df, options.scale(opts.quick, opts.map_kind)["cloud_trips"])
    return figures.fig_cloud(sample, opts.figure_stem("fig4_cloud"))


def fig5(opts: ReproOptions) -> list[Path]:
    """Paper Fig. 5: mean late rate per controller (95 % two-way cluster bootstrap CI)."""
    summary = controller_summary(results.ensure_results(opts))
    return figures.fig_late_rate(summary, opts.figure_stem("fig5_late_rate"))


def fig6(opts: ReproOptions) -> list[Path]:
    """Paper Fig. 6: wake-up rate per controller (95 % CI: cluster bootstrap ∪ Clopper–Pearson)."""
    summary = controller_summary(results.ensure_results(opts))
    return figures.fig_wakeup_rate(summary, opts.figure_stem("fig6_wakeup_rate"))


def fig_reward(opts: ReproOptions) -> list[Path]:
    """Paper Fig. 2: the reward R(ε) at the configured ε_th and rise rate."""
    from envs.config import RewardConfig
    from envs.gym.reward import reward

    cfg = RewardConfig()
    return figures.fig_reward(
        cfg.eps_threshold,
        cfg.rise_rate,
        opts.figure_stem("fig_reward"),
        lambda e: reward(e, cfg.eps_threshold, cfg.rise_rate),
    )


def route_geometry(quick: bool, map_kind: str = options.REPRO_MAP
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """The default route of the scale's env config: polyline, checkpoint and junction
    positions (m, x/y) and junction controls, as :func:`analysis.figures.draw_route` takes."""
    from envs.config import make_env_config
    from envs.maps.planner import build_route

    cfg = make_env_config(options.scale(quick, map_kind)["env"])
    _, route = build_route(cfg, 0)
    poly = route.polyline_xy_m
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))])
    ratio = cum[-1] / route.length_m  # the drawn polyline is approximate at junction corners

    def xy(s: Sequence[float]) -> np.ndarray:
        s = np.asarray(s) * ratio
        return np.column_stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])])

    return (poly, xy(route.checkpoints_m), xy([j.s_m for j in route.junctions]),
            [j.control for j in route.junctions])


def fig_route(opts: ReproOptions) -> list[Path]:
    """The default route on the reproduction's map, with checkpoints and junction controls."""
    return figures.fig_route(*route_geometry(opts.quick, opts.map_kind),
                             opts.figure_stem("fig_route"))


def fig_timeseries(opts: ReproOptions, ctrls: Sequence[str] = ("actn:2", "actn:8")) -> list[Path]:
    """One trip's time series per baseline (the first trip by setting and seed)."""
    from toolkit.runner import TripKey, load_record

    df = results.ensure_results(opts)
    first = df.sort_values(["setting", "seed"]).iloc[0]
    setting = None if first.setting != first.setting else int(first.setting)  # NaN: none
    paths: list[Path] = []
    for ctrl in ctrls:
        key = TripKey(ctrl, setting, int(first.seed))
        rec = load_record(opts.results_dir, key)
        paths += figures.fig_trip_timeseries(
            rec,
            rec.meta["wake_threshold_mps2"],
            opts.figure_stem(f"fig_timeseries_{ctrl.replace(':', '')}"),
        )
    return paths
