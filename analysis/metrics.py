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

This module is the single source of both: :func:`late_rate` and :func:`comfort_class`
(vectorised as :func:`comfort_classes` and :func:`class_column`) are what the runner,
the summaries, the claims and the figures use.

Beyond the paper (docs/evaluation.md): accumulated reward, RMS jerk, ISO 2631-1
vibration total value, safety (collisions, minimum time-to-collision) and compute
cost (decision time per checkpoint).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Literal

import numpy as np
import pandas as pd

from analysis.iso2631 import overall_vibration_total_mps2
from envs.gym.record import TripRecord
from envs.gym.reward import late_rate  # noqa: F401  (the one definition; re-exported here)

ComfortClass = Literal["good", "acceptable", "poor"]

#: Paper Fig. 4 class thresholds (ratios).
GOOD_MOVEMENT_BELOW = 0.4
GOOD_LATE_RATE_BELOW = 1.0
POOR_MOVEMENT_ABOVE = 0.8
POOR_LATE_RATE_ABOVE = 2.0

#: Keys of :func:`trip_metrics`, in order.
METRIC_KEYS = (
    "late_rate",
    "late_rate_route",
    "woke",
    "wake_section",
    "wake_time_s",
    "wake_count",
    "first_wake_time_s",
    "first_wake_section",
    "rel_max_movement",
    "rel_max_movement_sensed",
    "rel_max_movement_route",
    "accumulated_reward",
    "accumulated_reward_route",
    "n_sections",
    "completed",
    "collisions",
    "aeb_events",
    "min_ttc_s",
    "decision_time_ms_mean",
    "decision_time_ms_max",
    "fallbacks",
    "rms_jerk_mps3",
    "iso_awv_mps2",
    "mean_speed_mps",
)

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


def trip_metrics(
    record: TripRecord, wake_threshold_mps2: float, dt_s: float = 0.01
) -> dict[str, float | int | bool]:
    """All per-trip metrics of one record (keys :data:`METRIC_KEYS`).

    record: a trip record (``envs/gym/record.py`` contract); ``record.meta["n_sections_route"]``
        must give the number of sections of the whole route.
    wake_threshold_mps2: the wake-up threshold on the wrist acceleration magnitude
        (m/s², 2.0 in the paper) that normalises the movement.
    dt_s: the tick of ``record.ticks`` (s); checked against ``ticks["time_s"]``.

    Returns (units in the key names; ratios otherwise):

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
      ``mean_speed_mps`` (time average).
    """
    if not wake_threshold_mps2 > 0:
        raise ValueError(f"wake_threshold_mps2 must be positive, got {wake_threshold_mps2}")
    if not dt_s > 0:
        raise ValueError(f"dt_s must be positive, got {dt_s}")
    if "n_sections_route" not in record.meta:
        raise ValueError("record.meta lacks 'n_sections_route' (the route's section count)")
    n_route = int(record.meta["n_sections_route"])
    sec = record.sections
    n = len(sec)
    if n == 0:
        raise ValueError("trip record has no driven sections")

    woke_mask = np.asarray(sec["woke"], dtype=bool)
    woke = bool(woke_mask.any())
    if woke:
        first = sec.iloc[int(np.argmax(woke_mask))]
        wake_section = int(first["section"])
        wake_time_s = float(first["wake_time_s"])
    else:
        wake_section, wake_time_s = -1, _NAN
    on_wake = (record.meta.get("config") or {}).get("sleep", {}).get("on_wake", "terminate")
    cut_by_wake = woke and on_wake == "terminate" and n < n_route
    late_route = _NAN if cut_by_wake else late_rate(record.end_eta_s, record.end_ata_s)

    paper = sec.iloc[: paper_episode_length(sec)]
    decision_ms = np.asarray(sec["decision_time_s"], dtype=float) * 1000.0
    out: dict[str, float | int | bool] = {
        "late_rate": late_rate(record.final_eta_s, record.final_ata_s),
        "late_rate_route": late_route,
        "woke": woke,
        "wake_section": wake_section,
        "wake_time_s": wake_time_s,
        "wake_count": int(woke_mask.sum()),
        "first_wake_time_s": wake_time_s,
        "first_wake_section": wake_section,
        "rel_max_movement": _nan_reduce(paper["peak_wrist_true_mps2"], "max")
        / wake_threshold_mps2,
        "rel_max_movement_sensed": _nan_reduce(paper["peak_wrist_sensed_mps2"], "max")
        / wake_threshold_mps2,
        "rel_max_movement_route": _nan_reduce(sec["peak_wrist_true_mps2"], "max")
        / wake_threshold_mps2,
        "accumulated_reward": episode_return(sec),
        "accumulated_reward_route": float(np.sum(np.asarray(sec["reward"], dtype=float))),
        "n_sections": n,
        "completed": bool(n >= n_route and not woke),
        "collisions": int(np.sum(np.asarray(sec["collisions"], dtype=np.int64))),
        "aeb_events": int(np.sum(np.asarray(sec["aeb_events"], dtype=np.int64)))
        if "aeb_events" in sec.columns else _NAN,
        "min_ttc_s": _nan_reduce(sec["min_ttc_s"], "min"),
        "decision_time_ms_mean": _nan_reduce(decision_ms, "mean"),
        "decision_time_ms_max": _nan_reduce(decision_ms, "max"),
        "fallbacks": int(np.sum(np.asarray(sec["fallbacks"], dtype=np.int64))),
        "rms_jerk_mps3": _NAN,
        "iso_awv_mps2": _NAN,
        "mean_speed_mps": _NAN,
    }

    ticks = record.ticks
    if ticks is not None:
        _check_tick(ticks, dt_s)
        ax = np.asarray(ticks["accel_long_mps2"], dtype=float)
        ay = np.asarray(ticks["accel_lat_mps2"], dtype=float)
        az = np.asarray(ticks["accel_vert_mps2"], dtype=float)
        out["rms_jerk_mps3"] = rms_jerk_mps3(ax, ay, dt_s)
        if ax.size:
            out["iso_awv_mps2"] = overall_vibration_total_mps2(ax, ay, az, 1.0 / dt_s)
        speed = np.asarray(ticks["speed_mps"], dtype=float)
        out["mean_speed_mps"] = float(np.mean(speed)) if speed.size else _NAN
    return out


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
