"""The gymnasium env: one step = one route section driven at the chosen aggressiveness level.

Paper §III: at checkpoint i the agent picks a level; the car drives section i; the env returns
the last K state vectors (eq. observation), the reward R(ε_i) with ε_i = ETA_i/ATA_i
(eq. rewards), terminates when the infant wakes (``sleep.on_wake = "terminate"``, the paper;
with ``"continue"`` it drives on, counting wake-ups) and truncates at the route's end.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import numpy as np
import pandas as pd
from gymnasium import spaces

from envs import kernel as K
from envs import limits as L
from envs.config import ConfigError, EnvConfig, ShieldConfig, make_env_config
from envs.gym.features import FeatureCarry, state_vector
from envs.gym.record import SECTION_FIELDS, STATE_FIELDS, TripRecord
from envs.gym.reward import eps_ratio, late_rate, reward, step_reward
from envs.infant.sleep import make_sleep_model
from envs.schema import RECORDED_KERNEL_TICK_FIELDS, TICK_FIELDS
from envs.sim.backend import SimulationBackend
from envs.sim.numba_backend import NumbaBackend
from envs.sim.scenario import Scenario
from envs.vehicle.longitudinal import LongitudinalController
from envs.vehicle.profiles import LEVEL_MAX, LEVEL_MIN

N_STATE = len(STATE_FIELDS)


def _checked_seed(seed: Any, name: str) -> int | None:
    """``seed`` (None, or an integer in [0, limits.SEED_MAX], the int64 range the kernel and
    numpy's seed sequences take) as an int; ConfigError naming it, its value and the range."""
    if seed is None:
        return None
    if (isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer))
            or not 0 <= seed <= L.SEED_MAX):
        why = "; a bool is not a seed" if isinstance(seed, (bool, np.bool_)) else ""
        raise ConfigError(
            f"{name} = {seed!r}: allowed None or an integer in [0, {L.SEED_MAX}] "
            f"(2**63 - 1){why}"
        )
    return int(seed)


class SleepCruiseEnv(gym.Env):
    """Infant-sleep cruise control (gymnasium API; registered as ``SleepCruise-v0``).

    Args:
        config: an :class:`envs.config.EnvConfig`, a dict of its fields, or None.
        **overrides: field overrides, nested with double underscores
            (``traffic__density_veh_per_km=5``) or whole sections (``sleep={...}``).

    Observation: ``(K, 14)`` float32, the last K state vectors V (oldest first, zero-padded).
    Action: a level in [0, 10] (``Box(1,)``) or, with ``action_type="discrete"``,
    ``Discrete(11)``. Out-of-range continuous actions are clipped (reported in ``info``);
    NaN actions are refused.
    """

    #: gymnasium's render modes (``envs.gym.render``): one frame per step, the state at its end
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 2}

    def __init__(
        self,
        config: EnvConfig | dict | None = None,
        backend: SimulationBackend | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode = {render_mode!r}: allowed None, "
                + ", ".join(repr(m) for m in self.metadata["render_modes"])
            )
        self.render_mode = render_mode
        self.config: EnvConfig = make_env_config(config, **overrides)
        self._renderer = None
        if render_mode is not None:
            from envs.gym.render import EnvRenderer

            self._renderer = EnvRenderer(self.config)
        if backend is None and self.config.sim.backend == "sumo":
            from envs.sim.sumo_backend import SumoBackend  # optional extra [sumo]

            backend = SumoBackend(self.config)
        self.backend = backend if backend is not None else NumbaBackend(self.config)
        K_hist = self.config.history_length
        self.observation_space = spaces.Box(0.0, np.inf, shape=(K_hist, N_STATE), dtype=np.float32)
        if self.config.action_type == "discrete":
            self.action_space: spaces.Space = spaces.Discrete(int(LEVEL_MAX) + 1)
        else:
            self.action_space = spaces.Box(LEVEL_MIN, LEVEL_MAX, shape=(1,), dtype=np.float32)
        self.sleep_model = make_sleep_model(self.config.sleep)
        self.low_level: LongitudinalController | None = None
        #: inside :meth:`without_tick_records`: sections record no ticks, snapshots carry none
        self._ticks_suspended = False
        self._ep: dict[str, Any] | None = None
        self._scenario = None

    # ------------------------------------------------------------------------------------
    def set_low_level(self, controller: LongitudinalController | None) -> None:
        """Seat a longitudinal controller (None: the built-in autopilot)."""
        if controller is not None and not isinstance(controller, LongitudinalController):
            raise TypeError(
                f"low_level = {controller!r}: must implement envs.vehicle.longitudinal."
                "LongitudinalController (period_s, compiled, reset, command)"
            )
        self.low_level = controller

    def set_shield(self, shield: ShieldConfig | None) -> None:
        """Drive the next trips behind the comfort shield ``shield`` (:class:`envs.config.
        ShieldConfig`; None: the config's own ``shield``); takes effect at the next reset."""
        if shield is not None and not isinstance(shield, ShieldConfig):
            raise TypeError(f"shield = {shield!r}: must be an envs.config.ShieldConfig or None")
        setter = getattr(self.backend, "set_shield", None)
        if setter is None:  # a backend of its own without a shield: only "none" is possible
            if shield is not None and shield.enabled:
                raise ValueError(
                    f"shield: the simulation backend {type(self.backend).__name__} has no "
                    "comfort shield (set_shield); drive without shield(...)"
                )
            return
        setter(shield)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        # ours before gymnasium's check (a gymnasium.error.Error); without options' trip_seed
        # the seed is the trip seed too
        own_trip_seed = isinstance(options, dict) and "trip_seed" in options
        seed = _checked_seed(seed, "seed" if own_trip_seed else "seed (the trip seed)")
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"trip_seed", "low_level"}
        if unknown:
            raise ValueError(
                f"reset options {sorted(unknown)}: unknown; allowed: "
                "'trip_seed' (int in [0, 2**63 - 1]), 'low_level' (LongitudinalController)"
            )
        if "low_level" in options:
            self.set_low_level(options["low_level"])
        trip_seed = options.get("trip_seed", seed)
        if trip_seed is None:
            trip_seed = int(self.np_random.integers(0, 2**31 - 1))
        trip_seed = _checked_seed(trip_seed, "trip_seed")
        scenario = self.backend.reset(int(trip_seed))
        self.sleep_model.reset()
        if self.low_level is not None:
            self.low_level.reset(seed=int(trip_seed))
        self._ep = {
            "trip_seed": int(trip_seed),
            "history": np.zeros((self.config.history_length, N_STATE), dtype=np.float32),
            "carry": FeatureCarry(),
            "rows": [],
            "ticks": [],
            "woke": False,
            "wake_count": 0,  # sections in which the (asleep) infant woke
            "first_wake_section": -1,
            "first_wake_time_s": None,
            "done": False,
        }
        self._scenario = scenario
        if self._renderer is not None:
            self._renderer.reset(scenario)
            if self.render_mode == "human":
                self.render()
        return self._ep["history"].copy(), self._info_reset(scenario)

    def _info_reset(self, scenario: Scenario) -> dict[str, Any]:
        return {
            "trip_seed": self._ep["trip_seed"],
            "section": 0,
            "n_sections": scenario.route.n_sections,
            "route_length_m": scenario.route.length_m,
            "eta_s": float(scenario.eta_s[-1]),
        }

    def _level(self, action: Any) -> tuple[float, float, bool]:
        """(level, requested level, clipped?) from an action; refuses NaN and junk.

        An action is one real number: a Python int/float, a numpy integer/floating scalar or a
        1-element list/array of them (SB3 and ``controllers.episode`` pass ``(1,)`` arrays).
        Strings, bools, None and objects are refused, not coerced (``'3'`` is not a level)."""
        allowed = (
            "integers 0..10" if self.config.action_type == "discrete" else "a number in [0, 10]"
        )
        if isinstance(action, (str, bytes, bool, np.bool_)) or action is None:
            raise ValueError(
                f"action = {action!r} ({type(action).__name__}): not a number; allowed {allowed}"
            )
        try:
            arr = np.asarray(action)
        except (TypeError, ValueError):
            raise ValueError(f"action = {action!r}: must be a number in [0, 10]") from None
        if arr.dtype.kind not in "iuf":
            raise ValueError(
                f"action = {action!r}: dtype {arr.dtype} is not a real number "
                f"(bool, string, complex and object actions are refused); allowed {allowed}"
            )
        arr = arr.astype(np.float64).reshape(-1)
        if arr.size != 1:
            raise ValueError(
                f"action = {action!r}: must be one number (shape (1,)), got {arr.size} values"
            )
        req = float(arr[0])
        if not np.isfinite(req):
            raise ValueError(f"action = {req}: NaN/inf is not a level; allowed [0, 10]")
        if self.config.action_type == "discrete":
            if req != round(req) or not (LEVEL_MIN <= req <= LEVEL_MAX):
                raise ValueError(f"action = {action!r}: allowed integers 0..10")
            return req, req, False
        lvl = float(np.clip(req, LEVEL_MIN, LEVEL_MAX))
        return lvl, req, lvl != req

    def step(self, action: Any):
        ep = self._ep
        if ep is None:
            raise RuntimeError("call reset() before step()")
        if ep["done"]:
            raise RuntimeError("episode is over (terminated or truncated): call reset()")
        level, requested, clipped = self._level(action)
        scenario = self._scenario
        res = self.backend.drive_section(level, self.low_level)
        i = res.index
        T = res.ticks
        n_ticks = T.n_ticks
        cfg = self.config
        sensed = T["wrist_sensed_mps2"]
        wake_signal = T["wrist_true_mps2"] if cfg.sleep.signal == "true" else sensed
        wake_idx = self.sleep_model.update(wake_signal, cfg.sim.dt_s)
        woke = wake_idx >= 0
        cont = cfg.sleep.on_wake == "continue"
        failed = bool(res.controller_failed)
        vec, ep["carry"] = state_vector(
            sensed,
            T["command_mps2"],
            T["turn_signal"],
            T["steering_wheel_rad"],
            T["speed_mps"],
            scenario.route.section_info(i),
            scenario.route.section_info(i + 1),
            ep["carry"],
        )
        hist = ep["history"]
        hist[:-1] = hist[1:]
        hist[-1] = vec
        eta = float(scenario.eta_s[i + 1])
        eps = eps_ratio(eta, res.ata_s)
        r = float(reward(eps, cfg.reward.eps_threshold, cfg.reward.rise_rate))
        timeout = res.reason in (K.STOP_TIMEOUT, K.STOP_DEADLOCK)  # cut before its checkpoint
        row = {
            "section": i,
            "level": level,
            "level_requested": requested,
            "start_m": float(scenario.route.checkpoints_m[i]),
            "end_m": float(scenario.route.checkpoints_m[i + 1]),
            "eta_s": eta,
            "ata_s": res.ata_s,
            "eps": eps,
            "reward": r,
            "woke": woke,
            "wake_time_s": float(T["time_s"][wake_idx]) if woke else np.nan,
            "peak_wrist_true_mps2": float(T["wrist_true_mps2"].max()) if n_ticks else 0.0,
            "peak_wrist_sensed_mps2": float(sensed.max()) if n_ticks else 0.0,
            "collisions": res.collisions,
            "traffic_collisions": res.traffic_collisions,
            "min_ttc_s": res.min_ttc_s,
            "timeout": timeout,
            "fallbacks": res.fallbacks,
            "decision_time_s": float(np.mean(res.decision_times_s))
            if res.decision_times_s
            else np.nan,
            "aeb_events": res.aeb_events,
            "controller_failed": failed,
            "end_reason": res.end_reason,
            "shield_decisions": res.shield_decisions,
            "shield_interventions": res.shield_interventions,
            "shield_infeasible": res.shield_infeasible,
            **{name: float(x) for name, x in zip(STATE_FIELDS, vec, strict=True)},
        }
        ep["rows"].append(row)
        if cfg.record_ticks and not self._ticks_suspended:
            ep["ticks"].append((T, level, i))
        if woke:
            ep["wake_count"] += 1
            if ep["first_wake_section"] < 0:
                ep["first_wake_section"] = i
                ep["first_wake_time_s"] = row["wake_time_s"]
            if cont:  # resettled at the checkpoint: asleep again, no memory
                self.sleep_model.reset()
        terminated = woke and not cont
        truncated = (not terminated) and (i + 1 >= scenario.route.n_sections or timeout or failed)
        ep["woke"] = woke
        ep["done"] = terminated or truncated
        info = {
            "section": i,
            "level": level,
            "level_requested": requested,
            "action_clipped": clipped,
            "eta_s": eta,
            "ata_s": res.ata_s,
            "eps": eps,
            "woke": woke,
            "wake_time_s": row["wake_time_s"] if woke else None,
            "late_rate": late_rate(eta, res.ata_s) if eta > 0 else 0.0,
            "peak_wrist_true_mps2": row["peak_wrist_true_mps2"],
            "collisions": res.collisions,
            "traffic_collisions": res.traffic_collisions,
            "aeb_events": res.aeb_events,
            "min_ttc_s": res.min_ttc_s,
            "timeout": timeout,
            "end_reason": res.end_reason,
            "fallbacks": res.fallbacks,
            "controller_failed": failed,
            "wake_count": ep["wake_count"],
            # what a real system knows of its wearable: the age of the last wrist sample the
            # Kalman filter used (0 without faults; grows through dropouts and disconnects)
            "wrist_sample_age_s": float(T["wrist_sample_age_s"][-1]) if n_ticks else 0.0,
            "wrist_sample_age_max_s": float(T["wrist_sample_age_s"].max()) if n_ticks else 0.0,
            "first_wake_section": ep["first_wake_section"],
            "first_wake_time_s": ep["first_wake_time_s"],
            "n_sections": scenario.route.n_sections,
            "state": vec.copy(),
        }
        if self._renderer is not None:
            self._renderer.observe(T, level, i, woke)
            if self.render_mode == "human":
                self.render()
        step_r = step_reward(r, woke, cfg.reward.objective, cfg.reward.wake_penalty)
        return hist.copy(), step_r, terminated, truncated, info

    # ------------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """The state at the end of the last step (``envs.gym.render``): an ``(H, W, 3)`` uint8
        frame for ``render_mode="rgb_array"``; ``"human"`` shows it in a matplotlib window
        (and returns None); without a render mode, None."""
        if self._renderer is None:
            return None
        if self._ep is None:
            raise RuntimeError("call reset() before render()")
        frame = self._renderer.frame(self.backend, self._scenario)
        if self.render_mode == "human":
            self._renderer.show(frame, self.metadata["render_fps"])
            return None
        return frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        super().close()

    def trip_record(self, extra_meta: dict[str, Any] | None = None) -> TripRecord:
        """The trip so far as a :class:`envs.gym.record.TripRecord`."""
        ep = self._ep
        if ep is None:
            raise RuntimeError("no trip: call reset() first")
        sections = pd.DataFrame(ep["rows"], columns=list(SECTION_FIELDS))
        ticks = None
        if self.config.record_ticks and ep["ticks"]:
            parts = {name: [] for name in TICK_FIELDS}
            for T, level, i in ep["ticks"]:
                for name in RECORDED_KERNEL_TICK_FIELDS:
                    parts[name].append(T[name])
                parts["level"].append(np.full(T.n_ticks, level))
                parts["section"].append(np.full(T.n_ticks, i, dtype=np.int64))
            ticks = {k: np.concatenate(v) for k, v in parts.items()}
        scenario = self._scenario
        meta = {
            "trip_seed": ep["trip_seed"],
            "setting_index": self.config.traffic.setting_index,
            "n_sections_route": scenario.route.n_sections,
            "route_length_m": scenario.route.length_m,
            "wake_threshold_mps2": self.config.sleep.threshold_mps2,
            "dt_s": self.config.sim.dt_s,
            "config": self.config.model_dump(mode="json"),
            "versions": package_versions(),
            **(extra_meta or {}),
        }
        return TripRecord(sections=sections, ticks=ticks, meta=meta)

    def snapshot(self) -> dict[str, Any]:
        """The whole trip state (simulation + env), to branch trips from a checkpoint.

        It carries its own trip (the scenario: route, signals, drivers; the trip's metadata
        and sections so far), so :meth:`restore` brings that trip back even after a
        ``reset()`` to another seed."""
        ep = self._ep
        if self._ticks_suspended and ep is not None:  # a search's branch: no per-tick records
            ep = {**ep, "ticks": []}
        return {
            "backend": self.backend.snapshot(),
            "env": copy.deepcopy(ep),
            "scenario": self._scenario,  # shared, never modified
            "config": self.config,
            "sleep": copy.deepcopy(self.sleep_model),
            "low_level": copy.deepcopy(self.low_level),
        }

    @contextmanager
    def without_tick_records(self) -> Iterator[None]:
        """Within it, sections record no per-tick data and :meth:`snapshot` carries none: for a
        search that branches the trip many times (the clairvoyant bound) and needs only the
        sections. The trip's dynamics are the same; take the snapshot to come back to (with
        its ticks) before entering, and restore it after."""
        before = self._ticks_suspended
        self._ticks_suspended = True
        try:
            yield
        finally:
            self._ticks_suspended = before

    def restore(self, snap: dict[str, Any]) -> None:
        """Back to a :meth:`snapshot`: its trip, simulation state, sleep model and low level.
        A snapshot of an env with another configuration is refused (ValueError)."""
        if not isinstance(snap, dict) or not {"backend", "env", "scenario", "config"} <= set(snap):
            raise ValueError(
                "snapshot: expected the dict SleepCruiseEnv.snapshot() returns (keys backend, "
                "env, scenario, config, sleep, low_level)"
            )
        if snap["config"] != self.config:
            raise ValueError(
                "snapshot: taken from an env with another configuration; restore it into an "
                "env built with the same EnvConfig"
            )
        self.backend.restore(snap["backend"])
        if getattr(self.backend, "scenario", snap["scenario"]) is not snap["scenario"]:
            self._ep = None  # the backend's state is no longer this trip's: reset() first
            raise ValueError(
                f"snapshot: the backend {type(self.backend).__name__} did not bring back the "
                "snapshot's trip; restore it only into the trip it was taken from"
            )
        self._ep = copy.deepcopy(snap["env"])
        self._scenario = snap["scenario"]
        self.sleep_model = copy.deepcopy(snap["sleep"])
        self.low_level = copy.deepcopy(snap["low_level"])

    @property
    def scenario(self):
        return None if self._ep is None else self._scenario


def package_versions() -> dict[str, str]:
    """Versions of the packages that shape results."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in (
        "sleepcruise",
        "numpy",
        "scipy",
        "numba",
        "gymnasium",
        "filterpy",
        "control",
        "pandas",
    ):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out
