"""A contract check for controllers: :func:`check_controller` is to a controller what
gymnasium's ``check_env`` is to an env.

Paste into your own test file (pass the controller's class or any zero-argument factory, a
controller instance, or a spec your module registers, such as ``"gentle:6"``)::

    import numpy as np

    import sleepcruise
    from sleepcruise.testing import CHECKS, check_controller


    class Gentle(sleepcruise.Controller):
        # slower while the last section's peak wrist movement was high
        def act(self, observation, info):
            return float(np.clip(6.0 - 2.0 * observation[-1, 0], 0.0, 10.0))


    def test_gentle_keeps_the_controller_contract():
        report = check_controller(Gentle, setting=3, seed=0)
        assert report.checks == CHECKS and report.sections >= 1

Every check drives short trips (:data:`SHORT_TRIP`, 600 m in three sections) of the real env
with the one trip loop (:func:`controllers.episode.run_episode`), so it takes seconds. The
first broken rule raises :class:`ControllerCheckError` (an ``AssertionError``, so pytest
shows it as a failed assertion) naming the check, the controller and the offending value.
The checks, in order (:data:`CHECKS`):

* ``interface`` — a :class:`controllers.base.Controller` whose ``act``, ``reset``,
  ``bind_env`` and ``low_level`` take the trip loop's arguments; ``low_level()`` is None or a
  :class:`envs.vehicle.longitudinal.LongitudinalController`; a spec the registry builds;
* ``levels`` — ``act`` returns a real, finite number in [0, 10] (and leaves the observation
  as it was) for observations drawn from the env's observation space with a seeded generator
  and for the env's real first observations (on a separate instance for a spec or factory);
* ``trip`` — a short trip (trip A) driven to its end (the route's end or a wake-up) without
  error, every level in [0, 10];
* ``determinism`` — a second fresh instance (of a spec or factory) drives trip A as the first
  did; a controller given as an instance drives it again after a reset with the same seed;
* ``reset`` — driving trip A, then trip B, then A again gives A's trip again;
* ``deepcopy`` — ``copy.deepcopy`` of the controller taken before its first trip, and another
  taken after trip B, drive trip A as the original did, and leave the original unchanged.

"The same trip" means the same levels, bit for bit, and the same per-section outcome
(:data:`OUTCOME_FIELDS`: arrival times, peak wrist movement, …), so a low-level seat that
drives differently is caught even when the levels agree.
"""

from __future__ import annotations

import copy
import inspect
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controllers.base import Controller
from controllers.episode import Episode, run_episode
from controllers.observable import controller_info
from envs.config import EnvConfig, make_env_config
from envs.vehicle.longitudinal import LongitudinalController
from envs.vehicle.profiles import LEVEL_MAX, LEVEL_MIN

#: the checks :func:`check_controller` runs, in order
CHECKS: tuple[str, ...] = ("interface", "levels", "trip", "determinism", "reset", "deepcopy")

#: the default trip of the checks: 600 m in three 200 m sections (the config override of
#: :func:`check_controller` is merged over it)
SHORT_TRIP: dict[str, Any] = {"route": {"length_m": 600.0, "checkpoint_spacing_m": 200.0}}

#: the default traffic setting of the checks
DEFAULT_SETTING = 3

ControllerSource = str | Controller | Callable[[], Controller]


class ControllerCheckError(AssertionError):
    """A controller broke the contract: names the check, the controller and the value."""

    def __init__(self, check: str, controller: str, message: str) -> None:
        self.check = check
        self.controller = controller
        self.detail = message
        super().__init__(f"check_controller [{check}] failed for {controller}: {message}")


@dataclass(frozen=True)
class CheckReport:
    """What :func:`check_controller` found for a controller that passed every check."""

    controller: str  # the controller as named in messages
    checks: tuple[str, ...]  # the checks passed, in order
    levels: tuple[float, ...]  # trip A's levels, as act returned them
    sections: int  # sections of trip A
    terminated: bool  # trip A ended with a wake-up
    wall_s: float  # wall time of the whole check
    timings_s: dict[str, float] = field(default_factory=dict)  # wall time of each check


# ----------------------------------------------------------------------------- helpers
class _Recorder(Controller):
    """Seats ``inner`` in the trip loop and checks every level it returns as it returns it."""

    def __init__(self, inner: Controller, name: str, check: str, what: str) -> None:
        self.inner = inner
        self.name = name
        self.check = check
        self.what = what
        self.clairvoyant = bool(getattr(inner, "clairvoyant", False))
        self.levels: list[float] = []

    def bind_env(self, env: Any) -> None:
        self.inner.bind_env(env)

    def reset(self, seed: int | None = None) -> None:
        self.inner.reset(seed=seed)

    def act(self, observation: np.ndarray, info: dict[str, Any]) -> float:
        where = f"section {len(self.levels)} of {self.what}"
        level = _checked_level(self.inner, observation, info, self.name, self.check, where)
        self.levels.append(level)
        return level

    def low_level(self) -> LongitudinalController | None:
        return self.inner.low_level()


def _describe(ctrl: object, spec: str | None) -> str:
    cls = type(ctrl).__name__
    text = spec or getattr(ctrl, "spec", "") or getattr(ctrl, "label", "")
    return f"{text!r} ({cls})" if text else cls


def _checked_level(ctrl: Controller, observation: np.ndarray, info: dict[str, Any], name: str,
                   check: str, where: str) -> float:
    """``ctrl.act(observation, info)`` as a float, or :class:`ControllerCheckError` if it is not
    a real finite number in [0, 10] or if ``act`` modified the observation."""
    before = np.array(observation, copy=True)
    try:
        level = ctrl.act(observation, info)
    except ControllerCheckError:
        raise
    except Exception as err:
        raise ControllerCheckError(
            check, name, f"act() raised {type(err).__name__}: {err} (at {where})"
        ) from err
    if not np.array_equal(before, observation):
        raise ControllerCheckError(
            check, name, f"act() modified its observation in place (at {where}); the env "
            "hands the same history on; copy it before changing it")
    if (isinstance(level, (bool, np.bool_))
            or not isinstance(level, (int, float, np.integer, np.floating))):
        raise ControllerCheckError(
            check, name, f"act() returned {level!r} ({type(level).__name__}) at {where}; a "
            "level is one real number (int or float, numpy scalars too), not "
            f"{type(level).__name__}")
    value = float(level)
    if not math.isfinite(value) or not LEVEL_MIN <= value <= LEVEL_MAX:
        raise ControllerCheckError(
            check, name, f"act() returned level {value!r} at {where}; a level must be a finite "
            f"number in [{LEVEL_MIN:g}, {LEVEL_MAX:g}]")
    return value


def env_config(config: EnvConfig | dict | None = None,
               setting: int | None = DEFAULT_SETTING) -> EnvConfig:
    """:data:`SHORT_TRIP` with ``config`` merged over it (an EnvConfig is taken whole) and
    the traffic setting ``setting`` (None: the config's own)."""
    if isinstance(config, EnvConfig):
        base: EnvConfig | dict = config
    else:
        base = _merged(SHORT_TRIP, dict(config or {}))
    if setting is None:
        return make_env_config(base)
    return make_env_config(base, traffic__setting_index=setting)


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merged(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _takes(func: Any, *args: Any, **kwargs: Any) -> bool:
    try:
        inspect.signature(func).bind(*args, **kwargs)
    except TypeError:
        return False
    except ValueError:  # no signature (a builtin): cannot tell, trust the call
        return True
    return True


# ------------------------------------------------------------------------------ checks
def build_controller(source: ControllerSource) -> Controller:
    """The controller ``source`` names: a spec built by the registry, a controller as it is,
    or what a zero-argument factory returns (:class:`ControllerCheckError` ``interface`` if
    the registry refuses the spec or the factory fails)."""
    return _build(source)[0]


def _build(source: ControllerSource) -> tuple[Controller, Callable[[], Controller] | None, str]:
    """(controller, factory of fresh instances or None, name) of ``source``; ``interface``
    errors for a spec the registry refuses or a factory that fails."""
    if isinstance(source, str):
        from controllers import registry

        try:
            ctrl = registry.make(source)
        except Exception as err:
            raise ControllerCheckError(
                "interface", repr(source), f"the registry does not build spec {source!r}: "
                f"{type(err).__name__}: {err}") from err
        return ctrl, lambda: registry.make(source), _describe(ctrl, source)
    if isinstance(source, Controller) or not callable(source):
        return source, None, _describe(source, None)  # type: ignore[return-value]
    name = getattr(source, "__qualname__", repr(source))
    try:
        ctrl = source()
    except Exception as err:
        raise ControllerCheckError(
            "interface", name, f"the factory {name} raised {type(err).__name__}: {err}"
        ) from err
    return ctrl, source, _describe(ctrl, None)


def _check_interface(ctrl: object, name: str) -> None:
    def fail(message: str) -> ControllerCheckError:
        return ControllerCheckError("interface", name, message)

    if not isinstance(ctrl, Controller):
        raise fail(f"got {type(ctrl).__module__}.{type(ctrl).__qualname__}, which is not a "
                   "controllers.base.Controller (sleepcruise.Controller): subclass it and "
                   "implement act(observation, info) -> level")
    obs = np.zeros((1, 1), dtype=np.float32)
    for method, args, kwargs, how in (
        ("act", (obs, {}), {}, "act(observation, info)"),
        ("reset", (), {"seed": 0}, "reset(seed=None)"),
        ("bind_env", (None,), {}, "bind_env(env)"),
        ("low_level", (), {}, "low_level()"),
    ):
        func = getattr(ctrl, method, None)
        if not callable(func):
            raise fail(f"{method} is {func!r}, not a method; the trip loop calls {how}")
        if not _takes(func, *args, **kwargs):
            raise fail(f"{method}{inspect.signature(func)} cannot be called as {how}")
    for attr in ("spec", "label"):
        value = getattr(ctrl, attr, None)
        if not isinstance(value, str):
            raise fail(f"{attr} = {value!r}: must be a str (the registry sets it)")
    clairvoyant = getattr(ctrl, "clairvoyant", None)
    if not isinstance(clairvoyant, bool):
        raise fail(f"clairvoyant = {clairvoyant!r}: must be True or False")
    try:
        seat = ctrl.low_level()
    except Exception as err:
        raise fail(f"low_level() raised {type(err).__name__}: {err}") from err
    if seat is not None and not isinstance(seat, LongitudinalController):
        raise fail(f"low_level() returned {seat!r} ({type(seat).__name__}): must be None (the "
                   "autopilot) or an envs.vehicle.longitudinal.LongitudinalController "
                   "(period_s, compiled, reset(seed=...), command(ctx))")


def _check_levels(ctrl: Controller, name: str, env: Any, seed: int, n_obs: int) -> None:
    """act on the env's real first observations (3 trip seeds) and on ``n_obs`` observations
    drawn from the observation space (seeded), each level checked."""
    base = env.unwrapped
    space = env.observation_space
    space.seed(seed)
    for k, trip_seed in enumerate((seed, seed + 1, seed + 2)):
        try:
            base.set_low_level(ctrl.low_level())
        except TypeError as err:
            raise ControllerCheckError("levels", name, str(err)) from err
        ctrl.bind_env(base)
        ctrl.reset(seed=trip_seed)
        obs, info = env.reset(seed=trip_seed)
        info = controller_info(ctrl, info)  # what the trip loop would hand it
        where = f"the env's first observation of trip seed {trip_seed}"
        _checked_level(ctrl, obs, info, name, "levels", where)
        if k:
            continue
        for i in range(n_obs):
            drawn = space.sample()
            where = (f"observation #{i} drawn from {space} (seed {seed}, max "
                     f"{float(np.max(drawn)):.3g})")
            _checked_level(ctrl, drawn, info, name, "levels", where)


@dataclass(frozen=True)
class _Trip:
    """What two drives of the same trip must share: the levels act returned and, per section,
    what the driving made of them (so a low-level seat is compared too)."""

    levels: list[float]
    outcome: dict[str, np.ndarray]
    episode: Episode


#: per-section record columns compared between drives of one trip (not the wall times)
OUTCOME_FIELDS: tuple[str, ...] = ("level", "ata_s", "peak_wrist_true_mps2", "min_ttc_s",
                                   "fallbacks", "woke")


def _drive(ctrl: Controller, name: str, check: str, env: Any, seed: int,
           max_sections: int | None, what: str) -> _Trip:
    """Trip ``seed`` driven by ``ctrl`` through :func:`run_episode` (``what`` names the drive
    in messages)."""
    rec = _Recorder(ctrl, name, check, what)
    try:
        episode = run_episode(rec, env, seed=seed, max_sections=max_sections)
    except ControllerCheckError:
        raise
    except Exception as err:
        raise ControllerCheckError(
            check, name, f"{what} failed after {len(rec.levels)} section(s): "
            f"{type(err).__name__}: {err}") from err
    sections = episode.record.sections
    outcome = {col: sections[col].to_numpy() for col in OUTCOME_FIELDS}
    return _Trip(rec.levels, outcome, episode)


def _same(check: str, name: str, trip: _Trip, want: _Trip, what: str) -> None:
    """Refuse ``trip`` unless its levels and per-section outcome equal ``want``'s, bit for bit."""
    _same_levels(check, name, trip.levels, want.levels, what)
    for col in OUTCOME_FIELDS:
        a, b = trip.outcome[col], want.outcome[col]
        equal = (a == b) | (np.isnan(a) & np.isnan(b)) if a.dtype.kind == "f" else a == b
        if a.shape == b.shape and bool(np.all(equal)):
            continue
        i = int(np.flatnonzero(~equal)[0]) if a.shape == b.shape else min(a.size, b.size)
        got = a[i].item() if i < a.size else "missing"
        expected = b[i].item() if i < b.size else "missing"
        raise ControllerCheckError(
            check, name, f"{what}: the same levels drove a different trip (the low-level seat "
            f"or other controller state differs): section {i} {col} {got!r} vs {expected!r}")


def _same_levels(check: str, name: str, got: Sequence[float], want: Sequence[float],
                 what: str) -> None:
    if list(got) == list(want):
        return
    n = min(len(got), len(want))
    i = next((j for j in range(n) if got[j] != want[j]), n)
    first = (f"section {i}: {got[i]!r} vs {want[i]!r}" if i < n
             else f"{len(got)} vs {len(want)} sections")
    raise ControllerCheckError(check, name, f"{what}: levels differ first at {first} (got "
                               f"{list(got)!r}, expected {list(want)!r})")


def check_controller(
    controller: ControllerSource,
    *,
    setting: int | None = DEFAULT_SETTING,
    seed: int = 0,
    config: EnvConfig | dict | None = None,
    observations: int = 16,
    max_sections: int | None = None,
) -> CheckReport:
    """Check that ``controller`` keeps the controller contract (the checks :data:`CHECKS`).

    Args:
        controller: a spec the registry builds (``"actn:5"``, ``"mine:gain=2"``), a
            :class:`controllers.base.Controller`, or a zero-argument factory of one (its
            class, say). A spec or factory also gets the ``determinism`` check across two
            fresh instances; an instance is checked by resetting it.
        setting: the traffic setting of the trips (None: the config's own).
        seed: trip A's seed (trip B's is ``seed + 1``); also seeds the drawn observations.
        config: env config overrides merged over :data:`SHORT_TRIP` (a dict), or a whole
            :class:`envs.config.EnvConfig`.
        observations: how many observations to draw from the observation space.
        max_sections: a section cap for every trip (None: the whole short route).

    Returns a :class:`CheckReport`; raises :class:`ControllerCheckError` at the first broken
    rule, naming the check, the controller and the offending value.
    """
    import gymnasium

    import envs

    _check_arguments(seed, observations, max_sections)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    ctrl, factory, name = _build(controller)
    _check_interface(ctrl, name)
    timings["interface"] = time.perf_counter() - t0

    cfg = env_config(config, setting)
    env = gymnasium.make(envs.ENV_ID, config=cfg)
    try:
        t0 = time.perf_counter()
        pristine = _deepcopy(ctrl, name, "before its first trip")
        probe = ctrl if factory is None else _fresh(factory, name)
        _check_levels(probe, name, env, seed, observations)
        timings["levels"] = time.perf_counter() - t0

        def drive(who: Controller, check: str, trip_seed: int, what: str) -> _Trip:
            return _drive(who, name, check, env, trip_seed, max_sections, what)

        def same(check: str, who: Controller, what: str) -> None:
            _same(check, name, drive(who, check, seed, what), trip_a, what)

        t0 = time.perf_counter()
        trip_a = drive(ctrl, "trip", seed, f"trip A (seed {seed})")
        episode = trip_a.episode
        if not episode.sections or not (episode.terminated or episode.truncated):
            raise ControllerCheckError(
                "trip", name, f"trip A (seed {seed}) ended after {episode.sections} sections "
                "neither terminated nor truncated")
        timings["trip"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        if factory is not None:
            same("determinism", _fresh(factory, name),
                 f"a second fresh instance driving trip A (seed {seed})")
        else:
            same("determinism", ctrl,
                 f"the same controller reset with the same seed, driving trip A (seed {seed}) "
                 "again")
        timings["determinism"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        drive(ctrl, "reset", seed + 1, f"trip B (seed {seed + 1})")
        used = _deepcopy(ctrl, name, "after trip B")
        same("reset", ctrl, f"trip A (seed {seed}) driven again after trip B (seed {seed + 1})")
        timings["reset"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        for copied, when in ((pristine, "before its first trip"), (used, "after trip B")):
            same("deepcopy", copied, f"a copy.deepcopy taken {when}, driving trip A (seed {seed})")
        same("deepcopy", ctrl, f"the original driving trip A (seed {seed}) after its copies "
             "did (it shares state with a copy)")
        timings["deepcopy"] = time.perf_counter() - t0
    finally:
        env.close()
    return CheckReport(
        controller=name,
        checks=CHECKS,
        levels=tuple(trip_a.levels),
        sections=episode.sections,
        terminated=episode.terminated,
        wall_s=time.perf_counter() - t_start,
        timings_s=timings,
    )


def _check_arguments(seed: Any, observations: Any, max_sections: Any) -> None:
    """Refuse bad arguments of the check itself (a ValueError, not a controller's fault)."""
    def is_int(x: Any) -> bool:
        return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))

    if not is_int(seed) or seed < 0:
        raise ValueError(f"check_controller seed = {seed!r}: must be an int >= 0")
    if not is_int(observations) or observations < 0:
        raise ValueError(f"check_controller observations = {observations!r}: must be an int >= 0")
    if max_sections is not None and (not is_int(max_sections) or max_sections < 1):
        raise ValueError(
            f"check_controller max_sections = {max_sections!r}: must be None or an int >= 1")


def _fresh(factory: Callable[[], Controller], name: str) -> Controller:
    """Another instance from ``factory``, checked like the first."""
    try:
        ctrl = factory()
    except Exception as err:
        raise ControllerCheckError(
            "interface", name, f"building a second instance raised {type(err).__name__}: {err}"
        ) from err
    _check_interface(ctrl, name)
    return ctrl


def _deepcopy(ctrl: Controller, name: str, when: str) -> Controller:
    try:
        return copy.deepcopy(ctrl)
    except Exception as err:
        raise ControllerCheckError(
            "deepcopy", name, f"copy.deepcopy of the controller {when} raised "
            f"{type(err).__name__}: {err}") from err


__all__ = [
    "CHECKS",
    "DEFAULT_SETTING",
    "SHORT_TRIP",
    "CheckReport",
    "ControllerCheckError",
    "build_controller",
    "check_controller",
    "env_config",
]
