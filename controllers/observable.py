"""What a fair controller may see of the env's step ``info``: an allow-list, key by key.

The env's ``info`` (``envs.gym.env.SleepCruiseEnv.reset`` / ``.step``) carries the simulator's
truth beside what the car knows: the true wrist peak of the section, whether the infant woke,
the wake count. A controller a car could run sees only what the car's clock, navigation,
sensors and own software know and what the wearable reports (its Kalman estimate, which is in
the observation and in ``state``, and the age of its last sample). The trip loop
(:func:`controllers.episode.run_episode`) and every other place that calls
:meth:`controllers.base.Controller.act` hand a controller :func:`controller_info`: the full
info for a clairvoyant controller (:mod:`controllers.oracle`, a bound, never a car's
controller), :func:`observable_info` for every other one. ``Episode.info`` stays the full info.

It is an allow-list: a key the env gains later reaches no controller until it is added here
with its reason.

Allowed (:data:`OBSERVABLE_INFO_KEYS`):

* ``section`` — the index of the section just driven (the navigation's checkpoint count).
* ``n_sections`` — the route's number of sections (the navigation's plan).
* ``route_length_m`` — the route's length (the navigation's plan; reset info).
* ``eta_s`` — the navigation's estimated arrival time at the next checkpoint (reset: the
  route's end).
* ``ata_s`` — the actual arrival time at the checkpoint (the car's clock).
* ``eps`` — ETA / ATA, computed from the two above.
* ``late_rate`` — the lateness computed from ETA and ATA.
* ``level`` — the level the env applied (the controller's own command, after clipping).
* ``level_requested`` — the level the controller asked for (its own command).
* ``action_clipped`` — whether that command was clipped to [0, 10] (its own command).
* ``collisions`` — the ego's collisions in the section (the car's crash sensors).
* ``aeb_events`` — the car's own emergency-brake activations.
* ``min_ttc_s`` — the least time-to-collision to the leader (the car's radar).
* ``timeout`` — the section was cut at its time wall or a deadlock (the car's clock and
  odometry).
* ``end_reason`` — why the section ended (checkpoint, period, time wall, route end,
  deadlock: the car's clock and navigation; never the wake-up).
* ``fallbacks`` — how often the low-level seat fell back to the autopilot (the car's software).
* ``controller_failed`` — the low-level seat failed (the car's software).
* ``wrist_sample_age_s`` — the age of the last wrist sample the Kalman filter used, at the
  section's end (the wearable's link).
* ``wrist_sample_age_max_s`` — the largest such age in the section (the wearable's link).
* ``state`` — the section's state vector V, the observation's last row (built from the
  wrist's Kalman estimate, the command, the steering, the speed and the route).

Excluded (:data:`TRUTH_INFO_KEYS`, from the true wrist or the true sleep state):
``peak_wrist_true_mps2`` (the true wrist's peak), ``woke``, ``wake_time_s``, ``wake_count``,
``first_wake_section``, ``first_wake_time_s`` (the sleep model's wake-up, which it decides
from the true wrist by default).

Excluded as well (:data:`OTHER_EXCLUDED_INFO_KEYS`, not truth of the infant but nothing a car
knows): ``trip_seed`` (the simulator's seed, which fixes the trip's future: traffic, signals
and the wrist's noise), ``traffic_collisions`` (collisions among other vehicles anywhere in
the simulation), ``setting`` (the traffic setting a training env drew: a simulation label).
"""

from __future__ import annotations

from typing import Any

#: the info keys a non-clairvoyant controller may see (see the module docstring for each)
OBSERVABLE_INFO_KEYS: frozenset[str] = frozenset({
    "section",
    "n_sections",
    "route_length_m",
    "eta_s",
    "ata_s",
    "eps",
    "late_rate",
    "level",
    "level_requested",
    "action_clipped",
    "collisions",
    "aeb_events",
    "min_ttc_s",
    "timeout",
    "end_reason",
    "fallbacks",
    "controller_failed",
    "wrist_sample_age_s",
    "wrist_sample_age_max_s",
    "state",
})

#: keys derived from the true wrist or the true sleep state: never seen by a fair controller
TRUTH_INFO_KEYS: frozenset[str] = frozenset({
    "peak_wrist_true_mps2",
    "woke",
    "wake_time_s",
    "wake_count",
    "first_wake_section",
    "first_wake_time_s",
})

#: keys the env (or a training wrapper) reports that are no truth of the infant but nothing a
#: car knows either
OTHER_EXCLUDED_INFO_KEYS: frozenset[str] = frozenset({"trip_seed", "traffic_collisions", "setting"})

assert not OBSERVABLE_INFO_KEYS & (TRUTH_INFO_KEYS | OTHER_EXCLUDED_INFO_KEYS)


def observable_info(info: dict[str, Any]) -> dict[str, Any]:
    """A new dict with only the :data:`OBSERVABLE_INFO_KEYS` of ``info`` (in ``info``'s order);
    every other key, a future one too, is left out."""
    return {key: value for key, value in info.items() if key in OBSERVABLE_INFO_KEYS}


def controller_info(controller: Any, info: dict[str, Any]) -> dict[str, Any]:
    """The info ``controller.act`` gets: ``info`` itself for a clairvoyant controller
    (``controller.clairvoyant`` True: the bound of :mod:`controllers.oracle`), otherwise
    :func:`observable_info` of it."""
    if getattr(controller, "clairvoyant", False) is True:
        return info
    return observable_info(info)
