"""The route planner's estimated time of arrival (ETA) at each checkpoint (paper §III-C).

ε_i = ETA_i / ATA_i compares the actual arrival time with this estimate. Methods
(``envs.config.EtaConfig.method``):

* ``posted_limits``: free flow at v_ref(s) = min(posted limit, sqrt(a_lat / |κ|)), the posted
  limit capped by the planner's curve speed. v_ref is piecewise constant per segment, so
  ETA(s) = ∫ ds / v_ref is exact and piecewise linear in s.
* ``posted_limits_with_stops``: plus, at every ``stop`` junction, the dwell ``stop_wait_s`` and
  the time lost braking to 0 from v_in and accelerating back to v_out at ``accel_mps2``:
  v_in/(2a) + v_out/(2a) (= v/a when v_in = v_out = v). The braking loss counts from the stop
  line on, the dwell and acceleration loss after it.
"""

from __future__ import annotations

import math

import numpy as np

from envs.maps.route import Route

ETA_METHODS = ("posted_limits", "posted_limits_with_stops")


def reference_speeds_mps(route: Route, curve_lat_accel_mps2: float) -> np.ndarray:
    """Per-segment planning speed (m/s): posted limit capped by sqrt(a_lat / |κ|)."""
    limit = np.array([s.speed_limit_mps for s in route.segments], dtype=float)
    kappa = np.abs(np.array([s.curvature_1pm for s in route.segments], dtype=float))
    with np.errstate(divide="ignore"):
        curve_cap = np.where(kappa > 0, np.sqrt(curve_lat_accel_mps2 / kappa), np.inf)
    return np.minimum(limit, curve_cap)


def checkpoint_etas(
    route: Route,
    method: str,
    curve_lat_accel_mps2: float,
    stop_wait_s: float,
    accel_mps2: float = 1.5,
) -> np.ndarray:
    """ETA (s from trip start) at each of ``route.checkpoints_m``; the first is 0.

    See the module docstring for the methods. ``curve_lat_accel_mps2``: the planner's lateral
    acceleration cap in curves; ``stop_wait_s``: dwell at a stop sign; ``accel_mps2``: the
    braking and acceleration rate assumed around stops.
    """
    if method not in ETA_METHODS:
        raise ValueError(f"eta method = {method!r}: allowed {ETA_METHODS}")
    if not (math.isfinite(curve_lat_accel_mps2) and curve_lat_accel_mps2 > 0):
        raise ValueError(f"curve_lat_accel_mps2 = {curve_lat_accel_mps2}: must be > 0")
    if not (math.isfinite(stop_wait_s) and stop_wait_s >= 0):
        raise ValueError(f"stop_wait_s = {stop_wait_s}: must be ≥ 0")
    if not (math.isfinite(accel_mps2) and accel_mps2 > 0):
        raise ValueError(f"accel_mps2 = {accel_mps2}: must be > 0")

    v_ref = reference_speeds_mps(route, curve_lat_accel_mps2)
    starts_m = np.array([s.s_start_m for s in route.segments], dtype=float)
    lengths_m = np.array([s.length_m for s in route.segments], dtype=float)
    bounds_m = np.append(starts_m, starts_m[-1] + lengths_m[-1])
    bounds_t = np.concatenate([[0.0], np.cumsum(lengths_m / v_ref)])
    cps_m = np.asarray(route.checkpoints_m, dtype=float)
    eta_s = np.interp(cps_m, bounds_m, bounds_t)

    if method == "posted_limits_with_stops":
        for j in route.junctions:
            if j.control != "stop":
                continue
            i_in = int(np.searchsorted(starts_m, j.s_m, side="left")) - 1
            i_out = min(int(np.searchsorted(starts_m, j.s_m, side="right")) - 1, len(v_ref) - 1)
            v_in = float(v_ref[i_in]) if i_in >= 0 else 0.0
            v_out = float(v_ref[max(i_out, 0)])
            eta_s = eta_s + np.where(cps_m >= j.s_m, v_in / (2.0 * accel_mps2), 0.0)
            eta_s = eta_s + np.where(cps_m > j.s_m, stop_wait_s + v_out / (2.0 * accel_mps2), 0.0)
    eta_s[0] = 0.0
    return eta_s
