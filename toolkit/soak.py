"""Soak test of the world: many random valid configurations, counted failures.

``sleepcruise soak --trips N --seed S`` draws N random configurations that pass validation
(:func:`draw_overrides`), drives each trip with the built-in autopilot at a random level per
section, and counts what must never happen on a valid configuration: ego collisions,
traffic–traffic collisions, sections that end early (``end_reason`` ``deadlock``: the ego
did not advance 1 m in 300 s; or ``time_wall``), among them the silent cut-offs (a time-wall
end while the ego still made progress), the ego moving backwards within a tick, NaN in any
signal or observation, and exceptions.

The distribution (docs/robustness.md): a third of the trips use the default traffic, a third
a traffic setting index drawn from 0–9,999, a third custom traffic, vehicle and autopilot
values drawn within their validated ranges; dt drawn from {0.01, 0.02, 0.05, 0.1} s (one
trip in five from {0.0125, 0.025, 0.03, 0.04, 0.0625, 0.08} s); routes of 200–1,200 m with
checkpoints every 50–400 m, except one trip in twenty (:data:`LONG_SHARE`) with a long route
of 1.2–10 km and checkpoints every 400 m up to the route's length (sections of several km);
one trip in five with random wearable faults (envs.faults).

The drawn overrides apply to an env config (``soak(..., env_config=...)``; ``sleepcruise
soak --map MAP`` gives its map, default CARLA Town07; the library call's default, None, is
EnvConfig's defaults, the generated map): a drawn field replaces the config's, the others
(the map) stay; the counts record the map (``map``).

Every draw comes from ``numpy.random.default_rng([seed, trip])``, the long-route draw from
``numpy.random.default_rng([seed, trip, LONG_STREAM])`` (so that adding it changed no other
trip): the same (seed, trip) gives the same configuration and trip.
"""

from __future__ import annotations

import math
import time
import traceback
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from envs.config import MAX_LANE_OCCUPANCY, ConfigError, EnvConfig, make_env_config
from envs.gym.env import SleepCruiseEnv
from envs.sim.backend import DEADLOCK_PROGRESS_M, DEADLOCK_WINDOW_S

ROUTE_LENGTH_M = (200.0, 1200.0)
CHECKPOINT_SPACING_M = (50.0, 400.0)
LONG_SHARE = 0.05  # trips with a long route and long sections
LONG_ROUTE_LENGTH_M = (1200.0, 10_000.0)
LONG_SPACING_MIN_M = 400.0  # up to the route's length: one to many sections
LONG_STREAM = 1  # the long-route draw's stream: default_rng([seed, trip, LONG_STREAM])
DT_CHOICES_S = (0.01, 0.02, 0.05, 0.1)  # four in five trips
DT_OTHER_S = (0.0125, 0.025, 0.03, 0.04, 0.0625, 0.08)  # the fifth (a grid: filter designs
# are cached per tick, and each new one costs up to 0.4 s)
REVERSAL_TOLERANCE_M = 0.0  # any decrease of the ego's position within a tick counts


def _range(rng: np.random.Generator, lo: float, hi: float, width: float) -> list[float]:
    a = float(rng.uniform(lo, hi))
    return [round(a, 4), round(a + float(rng.uniform(0.0, width)), 4)]


def _max_brake(rng: np.random.Generator, traffic_decel_hi: float) -> float:
    """One in ten draws anywhere in the field's range (may be refused), else from the safe
    part (docs/robustness.md: at least max(4, 2 × traffic's comfortable deceleration))."""
    lo = 1.0 if rng.uniform() < 0.1 else max(4.0, 2.0 * traffic_decel_hi)
    return round(float(rng.uniform(lo, 12.0)), 3)


def draw_long_route(rng: np.random.Generator) -> dict[str, float] | None:
    """The route of a long trip (one draw in :data:`LONG_SHARE`): length (m) in
    :data:`LONG_ROUTE_LENGTH_M`, checkpoint spacing (m) from :data:`LONG_SPACING_MIN_M` up to
    the length; None for the others."""
    if rng.uniform() >= LONG_SHARE:
        return None
    length = round(float(rng.uniform(*LONG_ROUTE_LENGTH_M)), 1)
    spacing = round(float(rng.uniform(LONG_SPACING_MIN_M, length)), 1)
    return {"length_m": length, "checkpoint_spacing_m": spacing}


def draw_overrides(
    rng: np.random.Generator, long_rng: np.random.Generator | None = None
) -> dict[str, Any]:
    """One random valid configuration (nested overrides of :class:`EnvConfig`); with
    ``long_rng``, its route is a long one for one draw of ``long_rng`` in
    :data:`LONG_SHARE` (:func:`draw_long_route`)."""
    dt = float(rng.choice(DT_CHOICES_S if rng.uniform() < 0.8 else DT_OTHER_S))
    length = float(rng.uniform(*ROUTE_LENGTH_M))
    data: dict[str, Any] = {
        "sim": {"dt_s": round(dt, 5)},
        "route": {
            "length_m": round(length, 1),
            "checkpoint_spacing_m": round(float(rng.uniform(*CHECKPOINT_SPACING_M)), 1),
        },
        "sleep": {"on_wake": "continue"},
    }
    mode = int(rng.integers(3))
    if mode == 1:
        data["traffic"] = {"setting_index": int(rng.integers(0, 10_000))}
    elif mode == 2:
        length_m = round(float(rng.uniform(1.5, 20.0)), 3)
        data["traffic"] = {
            "density_veh_per_km": round(float(rng.uniform(0.0, 60.0)), 3),
            "max_vehicles": int(rng.integers(0, 65)),
            "desired_speed_factor_mean": round(float(rng.uniform(0.31, 1.5)), 3),
            "desired_speed_factor_std": round(float(rng.uniform(0.0, 0.5)), 3),
            "time_headway_s": _range(rng, 0.3, 3.0, 1.0),
            "standstill_gap_m": _range(rng, 0.5, 5.0, 2.0),
            "max_accel_mps2": _range(rng, 0.3, 4.0, 1.0),
            "comfort_decel_mps2": _range(rng, 0.5, 4.0, 1.0),
            "politeness": round(float(rng.uniform(0.0, 1.0)), 3),
            "lane_change_threshold_mps2": round(float(rng.uniform(0.0, 3.0)), 3),
            "keep_right_bias_mps2": round(float(rng.uniform(0.0, 3.0)), 3),
            "signal_green_s": _range(rng, 5.0, 60.0, 20.0),
            "signal_red_s": _range(rng, 5.0, 60.0, 20.0),
            "signal_yellow_s": round(float(rng.uniform(0.0, 10.0)), 3),
            "stop_wait_s": round(float(rng.uniform(0.0, 10.0)), 3),
            "yield_speed_mps": round(float(rng.uniform(0.5, 15.0)), 3),
            "conflict_probability": round(float(rng.uniform(0.0, 1.0)), 3),
            "conflict_wait_s": _range(rng, 0.5, 10.0, 5.0),
            "turn_lat_accel_mps2": round(float(rng.uniform(0.5, 8.0)), 3),
        }
        if rng.uniform() < 0.9:  # mostly within the lane's room (docs/robustness.md)
            per_vehicle_km = (length_m + data["traffic"]["standstill_gap_m"][1]) / 1000.0
            room = MAX_LANE_OCCUPANCY / per_vehicle_km
            density = float(rng.uniform(0.0, min(room, 60.0)))
            data["traffic"]["density_veh_per_km"] = round(density, 3)
        data["vehicle"] = {
            "actuator_lag_s": round(float(rng.uniform(0.05, 2.0)), 3),
            "max_brake_mps2": _max_brake(rng, data["traffic"]["comfort_decel_mps2"][1]),
            "lane_width_m": round(float(rng.uniform(2.1, 5.0)), 3),
            "length_m": length_m,
            "roughness": str(rng.choice(["none", "A", "B", "C", "D", "E"])),
        }
        data["autopilot"] = {
            "aeb_ttc_s": round(float(rng.uniform(0.1, 5.0)), 3),
            "lookahead_m": round(float(rng.uniform(20.0, 1000.0)), 1),
        }
    long_route = draw_long_route(long_rng) if long_rng is not None else None
    if long_route is not None:
        data["route"] = long_route
    if rng.uniform() < 0.2:  # wearable faults (envs.faults) in one trip in five
        start = float(rng.uniform(0.0, 120.0))
        data["faults"] = {
            "dropout_rate_hz": round(float(rng.uniform(0.0, 2.0)), 3),
            "dropout_burst_s": round(float(rng.uniform(0.0, 5.0)), 3),
            "wrist_latency_s": round(float(rng.uniform(0.0, 0.5)), 3),
            "car_latency_s": round(float(rng.uniform(0.0, 0.5)), 3),
            "bias_drift_mps2_per_sqrt_s": round(float(rng.uniform(0.0, 0.2)), 4),
            "saturation_mps2": round(float(rng.uniform(0.5, 50.0)), 3),
            "disconnect_start_s": round(start, 2),
            "disconnect_duration_s": round(float(rng.uniform(0.0, 60.0)), 2),
            "wrist_param_spread": round(float(rng.uniform(0.0, 0.5)), 3),
        }
    return data


@dataclass
class SoakCounts:
    """Failure counts of a soak run (trips unless named otherwise)."""

    trips: int = 0
    refused: int = 0  # drawn configurations refused at validation (unsafe): not driven
    sections: int = 0
    long_trips: int = 0  # trips driven on a long route (:func:`draw_long_route`)
    max_section_m: float = 0.0  # the longest section driven (m)
    max_section_time_s: float = 0.0  # the longest time a section took (s)
    ego_collisions: int = 0
    traffic_collisions: int = 0
    section_timeouts: int = 0  # sections that ended early: deadlocks + time walls
    deadlocks: int = 0  # sections ended on a deadlock (no progress of 1 m in 300 s)
    time_walls: int = 0  # sections ended at their time wall
    silent_cutoffs: int = 0  # time-wall ends while the ego still made progress
    ego_reversals: int = 0  # ticks in which the ego's position decreased
    max_reversal_m: float = 0.0
    nan_trips: int = 0
    crashes: int = 0
    wall_s: float = 0.0
    map: dict[str, Any] = field(default_factory=dict)  # the map driven (kind, label, …)
    failures: list[dict[str, Any]] = field(default_factory=list)  # first few, to reproduce

    def ok(self) -> bool:
        """True when nothing that must not happen happened."""
        return (
            self.ego_collisions
            + self.traffic_collisions
            + self.section_timeouts
            + self.silent_cutoffs
            + self.ego_reversals
            + self.nan_trips
            + self.crashes
        ) == 0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def still_moving(ticks: Any) -> bool:
    """Whether the ego advanced DEADLOCK_PROGRESS_M (m) within the last DEADLOCK_WINDOW_S
    (s) of a section's ticks (``time_s``, ``position_m``): a cut there is a silent cut-off of
    a moving car, not a deadlock."""
    time_s, pos_m = np.asarray(ticks["time_s"]), np.asarray(ticks["position_m"])
    if len(time_s) == 0:
        return False
    before = time_s <= time_s[-1] - DEADLOCK_WINDOW_S
    start_m = float(pos_m[before][-1]) if before.any() else float(pos_m[0])
    return float(pos_m[-1]) - start_m >= DEADLOCK_PROGRESS_M


def _drive(cfg: EnvConfig, trip_seed: int, rng: np.random.Generator) -> dict[str, Any]:
    """Drive one trip at random levels; its failure counts."""
    env = SleepCruiseEnv(cfg)
    obs, _ = env.reset(options={"trip_seed": trip_seed})
    nan = not np.all(np.isfinite(obs))
    out = {"sections": 0, "ego": 0, "traffic": 0, "timeouts": 0, "deadlocks": 0,
           "time_walls": 0, "silent": 0, "reversals": 0, "rev_m": 0.0, "max_m": 0.0,
           "max_s": 0.0}
    last_s = 0.0
    done = False
    while not done:
        level = float(rng.uniform(0.0, 10.0))
        obs, _, term, trunc, _ = env.step(np.array([level]))
        done = term or trunc
        sec = env._ep["rows"][-1]  # noqa: SLF001 (the row just written)
        out["sections"] += 1
        out["ego"] += int(sec["collisions"])
        out["timeouts"] += int(bool(sec["timeout"]))
        res = env.backend.last_result
        out["deadlocks"] += int(res.end_reason == "deadlock")
        out["time_walls"] += int(res.end_reason == "time_wall")
        out["silent"] += int(res.end_reason == "time_wall" and still_moving(res.ticks))
        out["max_m"] = max(out["max_m"], float(sec["end_m"] - sec["start_m"]))
        if res.ticks.n_ticks:
            t_end = float(res.ticks["time_s"][-1])
            out["max_s"] = max(out["max_s"], t_end - float(res.ticks["time_s"][0]) + cfg.sim.dt_s)
        out["traffic"] += int(res.traffic_collisions)
        ticks = res.ticks
        pos = np.concatenate([[last_s], ticks["position_m"]])
        drop = -np.diff(pos)
        rev = drop > REVERSAL_TOLERANCE_M
        out["reversals"] += int(rev.sum())
        if rev.any():
            out["rev_m"] = max(out["rev_m"], float(drop.max()))
        if len(pos) > 1:
            last_s = float(pos[-1])
        for name, arr in ticks.items():
            if name != "lead_gap_m" and not np.all(np.isfinite(arr)):
                nan = True
        if np.isnan(ticks["lead_gap_m"]).any() or not np.all(np.isfinite(obs)):
            nan = True
        if not math.isfinite(float(sec["ata_s"])) or not math.isfinite(float(sec["reward"])):
            nan = True
    out["nan"] = nan
    return out


def _merged(base: dict[str, Any], drawn: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``drawn`` laid over it, section by section (a drawn field wins)."""
    out = dict(base)
    for key, value in drawn.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merged(out[key], value)
        else:
            out[key] = value
    return out


def trip_overrides(overrides: dict[str, Any],
                   env_config: EnvConfig | dict[str, Any] | None = None) -> dict[str, Any]:
    """The env config data a soak trip drives: the drawn ``overrides`` laid over
    ``env_config`` (an EnvConfig or a dict of overrides such as ``{"map": {"kind":
    "carla-town07"}}``; None: the overrides alone, on EnvConfig's defaults)."""
    if env_config is None:
        return overrides
    base = (env_config.model_dump(mode="json") if isinstance(env_config, EnvConfig)
            else dict(env_config))
    return _merged(base, overrides)


def soak(trips: int, seed: int, max_failures: int = 20,
         env_config: EnvConfig | dict[str, Any] | None = None) -> SoakCounts:
    """Run ``trips`` random trips from ``seed``; the counts (:class:`SoakCounts`).

    ``env_config``: the env config the drawn overrides apply to (:func:`trip_overrides`; its
    map is the soak's map, recorded in ``map``); None: EnvConfig's defaults (the generated
    map). A bad ``env_config`` raises :class:`envs.config.ConfigError` before any trip."""
    from toolkit.bench.machine import map_of

    counts = SoakCounts(map=map_of(make_env_config(env_config)))
    t0 = time.perf_counter()
    for i in range(trips):
        rng = np.random.default_rng([int(seed), i])
        overrides = draw_overrides(rng, np.random.default_rng([int(seed), i, LONG_STREAM]))
        trip_seed = int(rng.integers(0, 2**31 - 1))
        counts.trips += 1
        try:
            cfg = make_env_config(trip_overrides(overrides, env_config))
        except ConfigError as err:
            counts.refused += 1
            if counts.refused <= 3:
                counts.failures.append({"trip": i, "kind": "refused", "why": str(err)})
            continue
        try:
            r = _drive(cfg, trip_seed, rng)
        except Exception:  # noqa: BLE001 (a soak counts every crash)
            counts.crashes += 1
            if len(counts.failures) < max_failures:
                tb = traceback.format_exc(limit=3)
                counts.failures.append({"trip": i, "kind": "crash", "why": tb})
            continue
        counts.sections += r["sections"]
        counts.long_trips += int(overrides["route"]["length_m"] > ROUTE_LENGTH_M[1])
        counts.max_section_m = max(counts.max_section_m, r["max_m"])
        counts.max_section_time_s = max(counts.max_section_time_s, r["max_s"])
        counts.ego_collisions += r["ego"]
        counts.traffic_collisions += r["traffic"]
        counts.section_timeouts += r["timeouts"]
        counts.deadlocks += r["deadlocks"]
        counts.time_walls += r["time_walls"]
        counts.silent_cutoffs += r["silent"]
        counts.ego_reversals += r["reversals"]
        counts.max_reversal_m = max(counts.max_reversal_m, r["rev_m"])
        counts.nan_trips += int(r["nan"])
        bad = r["ego"] + r["traffic"] + r["timeouts"] + r["silent"] + r["reversals"]
        bad += int(r["nan"])
        if bad and len(counts.failures) < max_failures:
            counts.failures.append(
                {"trip": i, "kind": "failure", "counts": {k: v for k, v in r.items()}}
            )
    counts.wall_s = time.perf_counter() - t0
    return counts


def reproduce(seed: int, trip: int) -> tuple[dict[str, Any], int]:
    """The (overrides, trip seed) of soak trip ``trip`` (0-based) of a run from ``seed``."""
    rng = np.random.default_rng([int(seed), int(trip)])
    overrides = draw_overrides(rng, np.random.default_rng([int(seed), int(trip), LONG_STREAM]))
    return overrides, int(rng.integers(0, 2**31 - 1))


__all__ = [
    "SoakCounts",
    "draw_long_route",
    "draw_overrides",
    "reproduce",
    "soak",
    "soak_warning",
    "still_moving",
    "trip_overrides",
]


def soak_warning(counts: SoakCounts) -> str | None:
    """The one warning line of a soak whose sections ended early, or None."""
    if counts.section_timeouts == 0:
        return None
    return (
        f"warning: {counts.section_timeouts} sections ended early ({counts.deadlocks} on a "
        f"deadlock, {counts.time_walls} at the time wall, {counts.silent_cutoffs} of them "
        "while still moving): their ATAs are cut times, not arrivals"
    )
