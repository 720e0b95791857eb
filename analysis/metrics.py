"""Per-trip metrics from a :class:`envs.gym.record.TripRecord` (docs/evaluation.md).

The paper's two measures (arXiv 2506.06459, "Result Discussion"):

* **late rate** ``max((t_I^A - t_I^E) / t_I^E, 0)`` with I the final checkpoint of the
  trip — here the checkpoint that ends the first waking section (where the paper's episode
  terminates), else the last *driven* checkpoint, so a trip ended by a wake-up is judged at
  the checkpoint where it ended (``late_rate``). Trips driven on after a wake-up
  (``sleep.on_wake = "continue"``) also get the whole route's (``late_rate_route``,
  docs/evaluation.md#whole-route-lateness);
* **relative maximum movement**: the trip's peak wrist acceleration divided by the
  wake threshold (both m/s²), so 1.0 means "just reached the wake-up level".

Comfort classes of the paper's Fig. 4: *good* if movement < 0.4 and late rate < 1;
*poor* if movement > 0.8 or late rate > 2; otherwise *acceptable*.

Every per-trip metric is one row of :data:`METRICS` (name, function, unit, direction, how
the controller summary treats it); :data:`METRIC_KEYS`, :func:`trip_metrics` and
:func:`analysis.stats.controller_summary` follow from that table.

This module is the single source of both: :func:`late_rate` and :func:`comfort_class`
(vectorised as :func:`comfort_classes` and :func:`class_column`) are what the runner,
the summaries, the claims and the figures use.

Beyond the paper (docs/evaluation.md): accumulated reward, RMS jerk, ISO 2631-1
vibration total value, safety (collisions, minimum time-to-collision), compute
cost (decision time per checkpoint) and the sections that ended early (a deadlock or the
time wall, docs/robustness.md#no-silent-cut-off).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd

from analysis.iso2631 import overall_vibration_total_mps2
from envs.gym.record import TripRecord
from envs.gym.reward import (
    DEFAULT_WAKE_PENALTY,
    late_rate,  # noqa: F401  (the one definition; re-exported here)
    objective_return,
)

ComfortClass = Literal["good", "acceptable", "poor"]

#: Paper Fig. 4 class thresholds (ratios).
GOOD_MOVEMENT_BELOW = 0.4
GOOD_LATE_RATE_BELOW = 1.0
POOR_MOVEMENT_ABOVE = 0.8
POOR_LATE_RATE_ABOVE = 2.0

_NAN = float("nan")


def _nan_reduce(values: np.ndarray | pd.Series, how: str) -> float:
    arr = np.asarray(values, dtype=float)
    arr = arr[~np.isnan(arr)]
    if arr.size == 0:
        return _NAN
    return float({"min": np.min, "max": np.max, "mean": np.mean}[how](arr))


def rms_jerk_mps3(accel_long_mps2: np.ndarray, accel_lat_mps2: np.ndarray, dt_s: float) -> float:
    """RMS of the combined longitudinal and lateral jerk, ``sqrt(mean(jx² + jy²))`` (m/s³).

    Jerk is the forward difference of the acceleration samples over the tick ``dt_s``
    (s), so n samples give n - 1 jerk values; NaN for fewer than two samples.
    """
    ax = np.asarray(accel_long_mps2, dtype=float)
    ay = np.asarray(accel_lat_mps2, dtype=float)
    if ax.shape != ay.shape:
        raise ValueError(f"accel arrays differ in shape: {ax.shape} vs {ay.shape}")
    if ax.size < 2:
        return _NAN
    jx = np.diff(ax) / dt_s
    jy = np.diff(ay) / dt_s
    return float(np.sqrt(np.mean(jx**2 + jy**2)))


def _check_tick(ticks: dict[str, np.ndarray], dt_s: float) -> None:
    t = ticks.get("time_s")
    if t is None or len(t) < 2:
        return
    step = np.diff(np.asarray(t, dtype=float))
    if not np.allclose(step, dt_s, rtol=1e-6, atol=1e-9):
        raise ValueError(
            f"ticks['time_s'] steps ({np.min(step):g}..{np.max(step):g} s) do not match "
            f"dt_s = {dt_s:g} s; pass the record's tick as dt_s"
        )


def paper_episode_length(sections: pd.DataFrame) -> int:
    """Sections of the paper's episode: up to and including the first section in which the
    infant woke (where the paper's episode terminates, §III-F), else every driven section."""
    woke = np.asarray(sections["woke"], dtype=bool)
    return int(np.argmax(woke)) + 1 if woke.any() else len(woke)


def episode_return(sections: pd.DataFrame) -> float:
    """The paper's episode return (§III-D): the sum of the section rewards over the paper's
    episode (:func:`paper_episode_length`), so driving on after a wake-up earns nothing."""
    end = paper_episode_length(sections)
    return float(np.sum(np.asarray(sections["reward"], dtype=float)[:end]))


class Trip:
    """One trip record as the metric functions read it: the sections, the paper's episode,
    the first wake-up and the ticks, each worked out once (SI units)."""

    def __init__(self, record: TripRecord, wake_threshold_mps2: float, dt_s: float) -> None:
        self.record = record
        self.sections = record.sections
        self.n_route = int(record.meta["n_sections_route"])
        self.wake_threshold_mps2 = wake_threshold_mps2
        self.dt_s = dt_s
        self.woke_mask = np.asarray(self.sections["woke"], dtype=bool)
        self.woke = bool(self.woke_mask.any())
        if self.woke:
            first = self.sections.iloc[int(np.argmax(self.woke_mask))]
            self.wake_section, self.wake_time_s = int(first["section"]), float(first["wake_time_s"])
        else:
            self.wake_section, self.wake_time_s = -1, _NAN
        #: the sections of the paper's episode (:func:`paper_episode_length`)
        self.paper = self.sections.iloc[: paper_episode_length(self.sections)]
        self.decision_ms = np.asarray(self.sections["decision_time_s"], dtype=float) * 1000.0

    def tick(self, name: str) -> np.ndarray | None:
        """The tick column ``name`` as floats, or None for a record without ticks."""
        ticks = self.record.ticks
        return None if ticks is None else np.asarray(ticks[name], dtype=float)

    def peak_ratio(self, rows: pd.DataFrame, column: str) -> float:
        """The max of ``column`` (m/s²) over ``rows`` divided by the wake threshold."""
        return _nan_reduce(rows[column], "max") / self.wake_threshold_mps2

    def total(self, column: str) -> int:
        """The sum of an integer column over the driven sections."""
        return int(np.sum(np.asarray(self.sections[column], dtype=np.int64)))


def _late_rate_route(t: Trip) -> float:
    on_wake = (t.record.meta.get("config") or {}).get("sleep", {}).get("on_wake", "terminate")
    cut_by_wake = t.woke and on_wake == "terminate" and len(t.sections) < t.n_route
    return _NAN if cut_by_wake else late_rate(t.record.end_eta_s, t.record.end_ata_s)


def _whole_route_return(t: Trip) -> float:
    """The whole-route objective's return (envs.gym.reward, λ = DEFAULT_WAKE_PENALTY); NaN
    when the route was not driven to its end (a wake-up or a cut ended it)."""
    if len(t.sections) < t.n_route:
        return _NAN
    return objective_return(t.sections["reward"], t.sections["woke"], "whole_route",
                            DEFAULT_WAKE_PENALTY)


def whole_route_return(results: pd.DataFrame,
                       wake_penalty: float = DEFAULT_WAKE_PENALTY) -> pd.Series:
    """The whole-route objective's return of each trip of a results table, for any λ
    (``wake_penalty``): Σ of every section's reward − λ × waking sections
    (``accumulated_reward_route − λ · wake_count``; envs.gym.reward.objective_return), NaN
    where the whole route's late rate is NaN (the route not driven to its end)."""
    value = (results["accumulated_reward_route"].astype(float)
             - float(wake_penalty) * results["wake_count"].astype(float))
    return value.where(results["late_rate_route"].notna())


def _rms_jerk(t: Trip) -> float:
    ax, ay = t.tick("accel_long_mps2"), t.tick("accel_lat_mps2")
    return _NAN if ax is None or ay is None else rms_jerk_mps3(ax, ay, t.dt_s)


def _iso_awv(t: Trip) -> float:
    ax = t.tick("accel_long_mps2")
    if ax is None or not ax.size:
        return _NAN
    ay, az = t.tick("accel_lat_mps2"), t.tick("accel_vert_mps2")
    return overall_vibration_total_mps2(ax, ay, az, 1.0 / t.dt_s)


def _mean_speed(t: Trip) -> float:
    speed = t.tick("speed_mps")
    return float(np.mean(speed)) if speed is not None and speed.size else _NAN


Summary = Literal["ci", "rate", "mean", "max"]
Better = Literal["lower", "higher"]


def _shield_total(t: Trip, column: str) -> float:
    """Sum of a shield counter over the driven sections; NaN for a record without it."""
    if column not in t.sections.columns:
        return _NAN
    return float(np.sum(np.asarray(t.sections[column], dtype=float)))


def _shield_intervention_rate(t: Trip) -> float:
    """Interventions / decisions of the comfort shield over the trip; NaN without it."""
    decisions = _shield_total(t, "shield_decisions")
    if not decisions > 0:
        return _NAN
    return _shield_total(t, "shield_interventions") / decisions


@dataclass(frozen=True)
class Metric:
    """One row of the metric table :data:`METRICS`: a per-trip metric, how it is computed and
    how :func:`analysis.stats.controller_summary` summarises it.

    ``summary``: ``"ci"`` — the mean over trips with a two-way cluster bootstrap interval
    (columns ``NAME_mean``, ``NAME_lo``, ``NAME_hi``); ``"rate"`` — a 0/1 metric's count and
    rate with both the cluster-bootstrap and the Clopper–Pearson interval (``n_NAME``,
    ``RATE``, ``RATE_lo/_hi``, ``RATE_cluster_lo/_hi``, ``RATE_cp_lo/_hi``, RATE being
    ``rate_name``); ``"mean"`` / ``"max"`` — the mean / max over trips of the per-trip value
    (column ``NAME``); None — not summarised. The summary lays out the ``headline`` metrics
    first, then the other ``ci`` and ``rate`` metrics, then the comfort-class counts, then the
    ``mean`` and ``max`` ones, each group in table order.
    """

    name: str  # the results-table column (unit in the name; a ratio otherwise)
    compute: Callable[[Trip], float | int | bool]
    unit: str  # "1" for a ratio, "bool", "count", "index", or an SI unit
    better: Better | None  # the direction of a better value (None: neither)
    summary: Summary | None = None
    headline: bool = False  # summarised before the other metrics
    required: bool = False  # controller_summary refuses a results table without it
    rate_name: str = ""  # a "rate" metric's summary name (woke → wake_rate)
    doc: str = ""


#: The metric table: one row per metric of :func:`trip_metrics`, in column order. A new
#: metric is one row here (and its function of a :class:`Trip`); the results tables, the
#: trip metrics, :data:`METRIC_KEYS` and the controller summary follow from it.
METRICS: tuple[Metric, ...] = (
    Metric("late_rate", lambda t: late_rate(t.record.final_eta_s, t.record.final_ata_s),
           "1", "lower", "ci", headline=True, required=True,
           doc="paper late rate: at the checkpoint ending the first waking section, else at "
               "the last driven checkpoint"),
    Metric("late_rate_route", _late_rate_route, "1", "lower", "ci",
           doc="whole-route late rate at the last driven checkpoint; NaN when a wake-up "
               "terminated the trip before the route's end"),
    Metric("woke", lambda t: t.woke, "bool", "lower", "rate", headline=True, required=True,
           rate_name="wake_rate", doc="the infant woke in some section"),
    Metric("wake_section", lambda t: t.wake_section, "index", None,
           doc="section index of the first wake-up, -1 if none"),
    Metric("wake_time_s", lambda t: t.wake_time_s, "s", None,
           doc="time of the first wake-up from the trip's start, NaN if none"),
    Metric("wake_count", lambda t: int(t.woke_mask.sum()), "count", "lower",
           doc="sections in which the (asleep at its start) infant woke"),
    Metric("first_wake_time_s", lambda t: t.wake_time_s, "s", None, doc="= wake_time_s"),
    Metric("first_wake_section", lambda t: t.wake_section, "index", None,
           doc="= wake_section"),
    Metric("rel_max_movement",
           lambda t: t.peak_ratio(t.paper, "peak_wrist_true_mps2"), "1", "lower", "ci",
           required=True, doc="paper: peak true wrist acceleration over the paper's episode "
                              "/ wake threshold"),
    Metric("rel_max_movement_sensed",
           lambda t: t.peak_ratio(t.paper, "peak_wrist_sensed_mps2"), "1", "lower",
           doc="as rel_max_movement, of the sensed wrist acceleration"),
    Metric("rel_max_movement_route",
           lambda t: t.peak_ratio(t.sections, "peak_wrist_true_mps2"), "1", "lower",
           doc="as rel_max_movement, over every driven section"),
    Metric("accumulated_reward", lambda t: episode_return(t.sections), "1", "higher", "ci",
           doc="paper episode return (rewards up to and including the first waking section)"),
    Metric("accumulated_reward_route",
           lambda t: float(np.sum(np.asarray(t.sections["reward"], dtype=float))), "1",
           "higher", doc="every driven section's reward"),
    Metric("whole_route_return", _whole_route_return, "1", "higher", "ci",
           doc="whole-route objective's return: every section's reward − 1.5 per waking "
               "section (envs.gym.reward; NaN unless the whole route was driven)"),
    Metric("n_sections", lambda t: len(t.sections), "count", None, doc="sections driven"),
    Metric("completed", lambda t: bool(len(t.sections) >= t.n_route and not t.woke), "bool",
           "higher", doc="every route section driven without a wake-up"),
    Metric("collisions", lambda t: t.total("collisions"), "count", "lower",
           doc="collisions of the ego"),
    Metric("aeb_events",
           lambda t: t.total("aeb_events") if "aeb_events" in t.sections.columns else _NAN,
           "count", "lower", doc="automatic emergency braking events; NaN for records "
                                 "without that column"),
    Metric("min_ttc_s", lambda t: _nan_reduce(t.sections["min_ttc_s"], "min"), "s", "higher",
           doc="minimum time-to-collision (NaN-ignoring)"),
    Metric("decision_time_ms_mean", lambda t: _nan_reduce(t.decision_ms, "mean"), "ms",
           "lower", "mean", doc="controller compute time per decision, mean"),
    Metric("decision_time_ms_max", lambda t: _nan_reduce(t.decision_ms, "max"), "ms",
           "lower", "max", doc="controller compute time per decision, max"),
    Metric("fallbacks", lambda t: t.total("fallbacks"), "count", "lower",
           doc="low-level fallbacks to the autopilot"),
    Metric("rms_jerk_mps3", _rms_jerk, "m/s^3", "lower", "ci",
           doc="RMS of the combined jerk (rms_jerk_mps3); NaN without ticks"),
    Metric("iso_awv_mps2", _iso_awv, "m/s^2", "lower", "ci",
           doc="ISO 2631-1 vibration total value of accel_long/lat/vert; NaN without ticks"),
    Metric("mean_speed_mps", _mean_speed, "m/s", None,
           doc="time-averaged speed; NaN without ticks"),
    Metric("shield_decisions", lambda t: _shield_total(t, "shield_decisions"), "count", None,
           doc="the comfort shield's decisions (0 without the shield; NaN for records "
               "without the column)"),
    Metric("shield_intervention_rate", _shield_intervention_rate, "1", None, "mean",
           doc="share of the comfort shield's decisions that changed the command (NaN "
               "without the shield)"),
    Metric("shield_infeasible", lambda t: _shield_total(t, "shield_infeasible"), "count",
           "lower", "mean", doc="the shield's decisions where no command met the comfort "
                                "bound (the least violation applied)"),
    Metric("early_ends", lambda t: t.record.early_ends, "count", "lower",
           doc="sections cut before their checkpoint (end_reason deadlock or time_wall; "
               "their ATA is no arrival)"),
    Metric("early_end", lambda t: t.record.early_ends > 0, "bool", "lower", "rate",
           rate_name="early_end_rate", doc="some section of the trip ended early "
                                           "(early_ends > 0)"),
)

#: Keys of :func:`trip_metrics`, in order (the names of :data:`METRICS`).
METRIC_KEYS: tuple[str, ...] = tuple(m.name for m in METRICS)


def metric(name: str) -> Metric:
    """The row of :data:`METRICS` named ``name`` (KeyError listing the names if none)."""
    for row in METRICS:
        if row.name == name:
            return row
    raise KeyError(f"no metric {name!r}; metrics: {', '.join(m.name for m in METRICS)}")


def trip_metrics(
    record: TripRecord, wake_threshold_mps2: float, dt_s: float = 0.01
) -> dict[str, float | int | bool]:
    """All per-trip metrics of one record: every row of :data:`METRICS`, in order.

    record: a trip record (``envs/gym/record.py`` contract); ``record.meta["n_sections_route"]``
        must give the number of sections of the whole route.
    wake_threshold_mps2: the wake-up threshold on the wrist acceleration magnitude
        (m/s², 2.0 in the paper) that normalises the movement.
    dt_s: the tick of ``record.ticks`` (s); checked against ``ticks["time_s"]``.

    Returns (units in the key names; ratios otherwise; each row's ``doc`` says more):

    * ``late_rate`` — **paper** late rate: at the checkpoint ending the first waking section
      (where the paper's episode terminates), else at the last driven checkpoint;
    * ``late_rate_route`` — **whole-route** late rate: at the last driven checkpoint (the
      route's end, unless a timeout, a failed controller or a section cap cut the trip);
      NaN when a wake-up terminated the trip before the route's end (``on_wake="terminate"``);
    * ``woke``, ``wake_section`` (section index of the first wake-up, −1 if none),
      ``wake_time_s`` (s from trip start, NaN if none); the same two as
      ``first_wake_section`` / ``first_wake_time_s``; ``wake_count`` — sections in which the
      (asleep at its start) infant woke (docs/model.md#sleep-and-wake; ≤ 1 when terminating);
    * ``rel_max_movement`` / ``rel_max_movement_sensed`` — **paper**: max over the paper's
      episode (:func:`paper_episode_length`) of ``peak_wrist_true_mps2`` /
      ``peak_wrist_sensed_mps2`` over the threshold; ``rel_max_movement_route`` over every
      driven section;
    * ``accumulated_reward`` — **paper** episode return (:func:`episode_return`: rewards up to
      and including the first waking section); ``accumulated_reward_route`` — every driven
      section's reward;
    * ``n_sections`` driven; ``completed`` — every route section driven without wake-up;
    * ``collisions`` (sum), ``aeb_events`` (sum of automatic emergency braking events;
      NaN for records without that column), ``min_ttc_s`` (min, NaN-ignoring),
      ``fallbacks`` (sum);
    * ``decision_time_ms_mean`` / ``_max`` — controller compute time per decision (ms);
    * from the ticks, NaN without them: ``rms_jerk_mps3`` (:func:`rms_jerk_mps3`),
      ``iso_awv_mps2`` (ISO 2631-1 vibration total value of accel_long/lat/vert, x/y/z),
      ``mean_speed_mps`` (time average);
    * ``early_ends`` — sections cut before their checkpoint (``end_reason`` ``deadlock`` or
      ``time_wall``; :attr:`envs.gym.record.TripRecord.early_ends`), ``early_end`` — whether
      any was (summarised as ``n_early_end`` / ``early_end_rate``).
    """
    if not wake_threshold_mps2 > 0:
        raise ValueError(f"wake_threshold_mps2 must be positive, got {wake_threshold_mps2}")
    if not dt_s > 0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")
    if "n_sections_route" not in record.meta:
        raise ValueError("record.meta lacks 'n_sections_route' (the route's section count)")
    if len(record.sections) == 0:
        raise ValueError("trip record has no driven sections")
    if record.ticks is not None:
        _check_tick(record.ticks, dt_s)
    trip = Trip(record, wake_threshold_mps2, dt_s)
    return {m.name: m.compute(trip) for m in METRICS}


def comfort_class(rel_max_movement: float, late_rate: float) -> ComfortClass:
    """Paper Fig. 4 bubble class of a trip (both arguments are ratios).

    ``"good"`` if movement < 0.4 and late rate < 1; ``"poor"`` if movement > 0.8 or
    late rate > 2; ``"acceptable"`` otherwise (boundaries 0.4, 0.8, 1 and 2 themselves
    are acceptable). NaN inputs raise ``ValueError``: no class can be given.
    """
    if math.isnan(rel_max_movement) or math.isnan(late_rate):
        raise ValueError(f"cannot classify NaN (movement={rel_max_movement}, late={late_rate})")
    if rel_max_movement > POOR_MOVEMENT_ABOVE or late_rate > POOR_LATE_RATE_ABOVE:
        return "poor"
    if rel_max_movement < GOOD_MOVEMENT_BELOW and late_rate < GOOD_LATE_RATE_BELOW:
        return "good"
    return "acceptable"


def comfort_classes(
    rel_max_movement: Iterable[float], late_rate: Iterable[float]
) -> list[ComfortClass]:
    """:func:`comfort_class` of each (movement, late rate) pair, in order (ratios)."""
    return [
        comfort_class(float(m), float(lr))
        for m, lr in zip(rel_max_movement, late_rate, strict=True)
    ]


def class_column(results: pd.DataFrame) -> pd.Series:
    """The paper Fig. 4 class of every trip of a results table (one row per trip).

    The table's own ``class`` column if it has one (as strings), else computed from
    ``rel_max_movement`` and ``late_rate`` with :func:`comfort_class`; indexed as ``results``.
    """
    if "class" in results.columns:
        return results["class"].astype(str)
    for col in ("rel_max_movement", "late_rate"):
        if col not in results.columns:
            raise ValueError(f"results lack the {col!r} metric")
    return pd.Series(
        comfort_classes(results["rel_max_movement"], results["late_rate"]),
        index=results.index, dtype=object,
    )


def metrics_table(rows: list[dict]) -> pd.DataFrame:
    """One row per trip, as given (metric dicts, possibly with ``controller``, ``setting``,
    ``seed`` and other identifying keys), plus a ``class`` column from :func:`comfort_class`.
    """
    df = pd.DataFrame(list(rows))
    if df.empty:
        df["class"] = pd.Series(dtype=object)
        return df
    for col in ("rel_max_movement", "late_rate"):
        if col not in df.columns:
            raise ValueError(f"rows lack the {col!r} metric")
    df["class"] = comfort_classes(df["rel_max_movement"], df["late_rate"])
    return df
