"""The one trip loop: a controller drives one episode of the env from reset to its end.

Every place that drives a whole trip — the runner, training-time evaluation, the benchmarks,
``sleepcruise drive`` and the tests — calls :func:`run_episode`, so a controller is always
seated the same way: its low-level controller (if any) takes the autopilot's seat and its
comfort shield (if any, :meth:`controllers.base.Controller.shield`) goes on *before* the
reset, the controller is reset with its own seed (``controller_seed``; the trip seed when not
given — the runner passes :func:`envs.seeding.controller_seed` of (setting, seed, spec)), and
each section's level comes from
:meth:`controllers.base.Controller.act` on the latest observation and the info the controller
may see (:func:`controllers.observable.controller_info`: the observable keys only, unless the
controller is clairvoyant; :attr:`Episode.info` stays the full info).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controllers.base import Controller
from controllers.observable import controller_info
from envs.gym.record import TripRecord


@dataclass
class Episode:
    """What one driven trip returns besides its record (SI units)."""

    record: TripRecord
    total_reward: float
    sections: int
    terminated: bool  # the infant woke (the paper's termination)
    truncated: bool  # the route's end (or a section cap) was reached
    act_times_s: list[float] = field(default_factory=list)  # wall time of each act()
    step_times_s: list[float] = field(default_factory=list)  # wall time of each env.step()
    wall_s: float = 0.0  # wall time of the whole episode
    info: dict[str, Any] = field(default_factory=dict)  # the last step's full info (truth too)


def run_episode(
    controller: Controller,
    env: Any,
    *,
    seed: int | None = None,
    options: dict[str, Any] | None = None,
    max_sections: int | None = None,
    record_meta: dict[str, Any] | None = None,
    action_dtype: type[np.floating] = np.float32,
    controller_seed: int | None = None,
) -> Episode:
    """Drive one trip of ``env`` (a ``SleepCruiseEnv``, possibly wrapped) with ``controller``.

    ``seed`` is the trip seed passed to ``env.reset`` and to ``controller.reset`` (which gets
    ``options["trip_seed"]`` when ``seed`` is None) unless ``controller_seed`` is given, which
    then seeds ``controller.reset`` instead (independent controller randomness per trip and
    controller: :func:`envs.seeding.controller_seed`);
    ``max_sections`` stops early (for benchmarks); ``record_meta`` is added to the trip
    record's ``meta``; ``action_dtype`` is the dtype of the action array handed to
    ``env.step`` (float32, the env's action space; float64 passes a level through unrounded).
    The loop is deterministic: the same controller, env config and seed give the same trip,
    bit for bit.
    """
    base = env.unwrapped
    base.set_low_level(controller.low_level())
    base.set_shield(controller.shield())
    controller.bind_env(base)
    if controller_seed is None:
        controller_seed = seed if seed is not None else (options or {}).get("trip_seed")
    controller.reset(seed=controller_seed)
    obs, info = env.reset(seed=seed, options=options)
    total_reward = 0.0
    act_times_s: list[float] = []
    step_times_s: list[float] = []
    n = 0
    terminated = truncated = False
    t_start = time.perf_counter()
    while not (terminated or truncated):
        if max_sections is not None and n >= max_sections:
            truncated = True  # the section cap
            break
        seen = controller_info(controller, info)  # outside act's timing
        t0 = time.perf_counter()
        level = float(controller.act(obs, seen))
        t1 = time.perf_counter()
        act_times_s.append(t1 - t0)
        obs, reward, terminated, truncated, info = env.step(np.array([level], dtype=action_dtype))
        step_times_s.append(time.perf_counter() - t1)
        total_reward += float(reward)
        n += 1
    wall_s = time.perf_counter() - t_start
    return Episode(
        record=base.trip_record(record_meta or {}),
        total_reward=total_reward,
        sections=n,
        terminated=bool(terminated),
        truncated=bool(truncated),
        act_times_s=act_times_s,
        step_times_s=step_times_s,
        wall_s=wall_s,
        info=dict(info),
    )
