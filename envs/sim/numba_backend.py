"""The numba simulation backend: drives one section at a time at a level through the
compiled kernel (:mod:`envs.kernel`).

Data flow: config + trip seed → :class:`envs.sim.scenario.Scenario` (drawn by
:func:`envs.sim.scenario.build_scenario`) → :class:`NumbaBackend` drives one section at a
time → :class:`envs.sim.backend.SectionResult` (per-tick signals of the section by name
(:mod:`envs.schema`), arrival time, safety counters).
"""

from __future__ import annotations

import copy
import time

import numpy as np

from envs import kernel as K
from envs.config import EnvConfig, ShieldConfig
from envs.faults import buffer_length as fault_buffer_length
from envs.faults import kernel_globals as fault_globals
from envs.infant.wrist import discrete_wrist
from envs.schema import SectionTicks
from envs.settings import apply_setting
from envs.sim.backend import (
    DEADLOCK_PROGRESS_M,
    DEADLOCK_WINDOW_S,
    BackendSnapshot,
    BackendState,
    SectionResult,
    SectionStart,
    section_wall_s,
)
from envs.sim.comfort_shield import shield_arrays, shield_globals
from envs.sim.scenario import (
    LEAVE_PROBABILITY,
    ROAD_DX_M,
    SAFE_DECEL_MPS2,
    WINDOW_AHEAD_M,
    WINDOW_BEHIND_M,
    Scenario,
    build_scenario,
    kernel_trip_arrays,
    world_models,
)
from envs.vehicle.longitudinal import ControllerGaveUp, LongitudinalContext, LongitudinalController
from envs.vehicle.profiles import AutopilotParams

PREVIEW_M = 300.0  # map preview (segments) handed to external low-level controllers


class NumbaBackend:
    """The built-in simulator: the compiled kernel stepping at ``sim.dt_s``."""

    def __init__(self, config: EnvConfig) -> None:
        self.config = apply_setting(config)
        self.models = world_models(self.config)
        self.profile = self.models.profile
        self._quarter_car = self.models.quarter_car.arrays
        self._wrist = self.models.wrist.arrays
        self._kalman = self.models.kalman.arrays
        cfg = self.config
        #: the comfort shield's prediction (a fixed one when the shield is off: the kernel
        #: takes the argument either way) and its config in force (:meth:`set_shield`)
        self._shield_config = cfg.shield
        self._shield = shield_arrays(cfg)
        self._shield_globals = shield_globals(cfg)
        #: ticks per kernel call of the built-in autopilot (the buffer grows by as many when a
        #: section runs longer: :meth:`_rows`)
        self._max_ticks = int(np.ceil(cfg.sim.max_section_time_s / cfg.sim.dt_s)) + 2
        self._out = np.zeros((self._max_ticks, K.N_OUT))  # one row per tick
        self.scenario: Scenario | None = None
        self.state: BackendState | None = None
        #: the last section driven (its ticks are the kernel's; read, do not keep)
        self.last_result: SectionResult | None = None

    # ---- set-up -------------------------------------------------------------------------
    def _globals(self) -> np.void:
        """The kernel's globals record (kernel.GLOBAL_FIELDS) for this config."""
        cfg = self.config
        window_km = (WINDOW_BEHIND_M + WINDOW_AHEAD_M) / 1000.0
        values = {
            "dt_s": cfg.sim.dt_s,
            "actuator_lag_s": cfg.vehicle.actuator_lag_s,
            "lane_width_m": cfg.vehicle.lane_width_m,
            "wheelbase_m": cfg.vehicle.wheelbase_m,
            "steering_ratio": cfg.vehicle.steering_ratio,
            "aeb_ttc_s": cfg.autopilot.aeb_ttc_s,
            "lookahead_m": cfg.autopilot.lookahead_m,
            "max_brake_mps2": cfg.vehicle.max_brake_mps2,
            "traffic_lat_accel_mps2": cfg.traffic.turn_lat_accel_mps2,
            "vehicle_length_m": cfg.vehicle.length_m,
            "traffic_politeness": cfg.traffic.politeness,
            "traffic_lc_threshold_mps2": cfg.traffic.lane_change_threshold_mps2,
            "keep_right_bias_mps2": cfg.traffic.keep_right_bias_mps2,
            "target_vehicles": min(
                cfg.traffic.density_veh_per_km * window_km, cfg.traffic.max_vehicles
            ),
            "road_dx_m": ROAD_DX_M,
            "roughness_on": 0.0 if cfg.vehicle.roughness == "none" else 1.0,
            "window_behind_m": WINDOW_BEHIND_M,
            "window_ahead_m": WINDOW_AHEAD_M,
            "leave_prob": LEAVE_PROBABILITY,
            "imu_noise_mps2": cfg.imu.noise_std_mps2,
            "car_noise_mps2": cfg.imu.car_noise_std_mps2,
            "safe_decel_mps2": SAFE_DECEL_MPS2,
            "timeout_s": 0.0,  # set before each call
            "deadlock_window_s": DEADLOCK_WINDOW_S,
            "deadlock_progress_m": DEADLOCK_PROGRESS_M,
            "external_traffic": 0.0,  # the kernel's own traffic (envs.sim.sumo_backend sets 1)
            **fault_globals(cfg.faults, cfg.sim.dt_s),
            **self._shield_globals,
        }
        missing = set(K.GLOBAL_FIELDS) ^ set(values)
        if missing:
            raise RuntimeError(f"kernel globals out of step with the backend: {sorted(missing)}")
        g = K.make_globals()
        for name, value in values.items():
            g[name] = value
        return g

    def set_shield(self, shield: ShieldConfig | None) -> None:
        """Drive the next trips behind the comfort shield ``shield`` (``None``: the config's
        own ``shield``); takes effect at the next :meth:`reset`."""
        chosen = self.config.shield if shield is None else shield
        if chosen != self._shield_config:
            self._shield_config = chosen
            shielded = self.config.model_copy(update={"shield": chosen})
            self._shield = shield_arrays(shielded)
            self._shield_globals = shield_globals(shielded)

    @property
    def shield_prediction(self) -> K.ShieldArrays:
        """The comfort shield's prediction rows and corner models the kernel reads."""
        return self._shield

    @property
    def kernel_globals(self) -> np.void:
        """The kernel's globals record of the current trip (read-only use: benchmarks)."""
        return self._g

    @property
    def shield_config(self) -> ShieldConfig:
        """The comfort shield in force for the trips driven from the next reset on."""
        return self._shield_config

    def reset(self, trip_seed: int) -> Scenario:
        scenario = build_scenario(self.config, trip_seed)
        self.scenario = scenario
        self._wrist = self.models.wrist.arrays
        if self.config.faults.wrist_param_spread > 0.0:  # this infant's own wrist
            m, k, c = scenario.wrist_params
            true_wrist = self.config.wrist.model_copy(
                update={"mass_kg": m, "stiffness_npm": k, "damping_nspm": c}
            )
            self._wrist = discrete_wrist(true_wrist, self.config.sim.dt_s).arrays
        self._g = self._globals()
        self._trip = kernel_trip_arrays(scenario)
        ego = np.zeros(K.N_EGO)
        ego[K.E_MIN_TTC] = K.INF
        kf = self.models.kalman
        self.state = BackendState(
            ego=ego,
            veh=scenario.initial_vehicles.copy(),
            rng=scenario.rng_state.copy(),
            qc_x=np.zeros(self.models.quarter_car.n_states),
            w_x=np.zeros((3, 2)),
            kf_x=np.tile(np.asarray(kf.x0, dtype=np.float64), (3, 1)),
            section=0,
            fault_buf=np.zeros((fault_buffer_length(self.config.faults, self.config.sim.dt_s), 6)),
            fault_x=np.zeros(K.N_FAULT),
            fault_rng=scenario.fault_rng_state.copy(),
            shield_x=np.zeros((self._shield.rows.shape[0], 2)),
        )
        self._order = np.zeros(self.config.traffic.max_vehicles + 1, dtype=np.int64)
        self._rank = np.full(self.config.traffic.max_vehicles + 1, -1, dtype=np.int64)
        return scenario

    def params_at(self, level: float) -> AutopilotParams:
        return self.profile.params(level)

    # ---- driving ------------------------------------------------------------------------
    def _rows(self, n_rows: int) -> None:
        """Make the tick buffer hold at least ``n_rows`` rows (the rows written are kept)."""
        have = self._out.shape[0]
        if have < n_rows:
            grown = np.zeros((max(n_rows, 2 * have), K.N_OUT))
            grown[:have] = self._out
            self._out = grown

    def _run(
        self,
        params: np.ndarray,
        stop_s: float,
        max_ticks: int,
        external: int,
        offset: int,
        timeout_s: float,
    ) -> tuple[int, int]:
        st = self.state
        self._g["timeout_s"] = timeout_s
        state = K.KernelState(
            st.ego, st.veh, st.rng, self._order, self._rank, st.qc_x, st.w_x, st.kf_x,
            st.fault_buf, st.fault_x, st.fault_rng, st.shield_x,
        )
        return K.run(
            state,
            params,
            self._g,
            self.scenario.arrays,
            self._trip,
            self._quarter_car,
            self._wrist,
            self._kalman,
            self._out[offset:],
            stop_s,
            max_ticks,
            external,
            self._shield,
        )

    def drive_section(
        self, level: float, low_level: LongitudinalController | None = None
    ) -> SectionResult:
        """Drive from the current checkpoint to the next at ``level``."""
        sec = self._start_section(level, low_level)
        ego, params, stop_s, timeout = sec.ego, sec.params, sec.stop_s, sec.timeout_s
        decision_times: list[float] = []
        failed = False
        if low_level is None or getattr(low_level, "compiled", False):
            n = 0
            while True:  # one call unless the section runs past _max_ticks ticks
                self._rows(n + self._max_ticks)
                k, reason = self._run(params, stop_s, self._max_ticks, 0, n, timeout)
                n += k
                if reason != K.STOP_PERIOD:
                    break
        else:
            dt = self.config.sim.dt_s
            period_ticks = max(int(round(low_level.period_s / dt)), 1)
            oracle = bool(getattr(low_level, "wants_true_state", False))
            n = 0
            while True:
                t0 = time.perf_counter()
                try:
                    ego[K.E_EXT_U] = float(low_level.command(self.context(level, oracle)))
                except ControllerGaveUp:
                    failed = True
                    if n == 0:  # nothing driven yet: one period at the command held
                        self._rows(period_ticks)
                        n, _ = self._run(params, stop_s, period_ticks, 1, 0, timeout)
                    reason = K.STOP_PERIOD  # not a timeout: ``controller_failed`` says why
                    break
                decision_times.append(time.perf_counter() - t0)
                self._rows(n + period_ticks)
                k, reason = self._run(params, stop_s, period_ticks, 1, n, timeout)
                n += k
                if reason != K.STOP_PERIOD:  # the kernel ends it at the wall or a deadlock
                    break
        return self._finish_section(sec, n, reason, decision_times, low_level, failed)

    def _start_section(
        self, level: float, low_level: LongitudinalController | None
    ) -> SectionStart:
        """Set up driving the current section at ``level``: its stop position, parameters,
        time wall (:func:`envs.sim.backend.section_wall_s` of its ETA), the deadlock detector's
        anchor and the counters its result is measured from (every backend's
        ``drive_section`` starts here)."""
        st, scenario = self.state, self.scenario
        if st is None or scenario is None:
            raise RuntimeError("call reset() before drive_section()")
        i = st.section
        if i >= scenario.route.n_sections:
            raise RuntimeError("the route has been driven to its end")
        cp = scenario.arrays.checkpoints_m
        stop_s = float(cp[i + 1]) if i + 1 < len(cp) - 1 else float(scenario.arrays.length_m)
        ego = st.ego
        t_start = float(ego[K.E_T])
        eta = scenario.eta_s
        wall = section_wall_s(self.config.sim.max_section_time_s, float(eta[i + 1] - eta[i]))
        sec = SectionStart(
            index=i, ego=ego, params=self.params_at(level).as_array(), stop_s=stop_s,
            t_start_s=t_start, s_start_m=float(ego[K.E_S]),
            timeout_s=t_start + wall,
            collisions0=ego[K.E_COLL], aeb0=ego[K.E_AEB], traffic_collisions0=ego[K.E_TR_COLL],
            fallbacks0=getattr(low_level, "fallbacks", 0),
            shield0=(ego[K.E_SH_DEC], ego[K.E_SH_INT], ego[K.E_SH_INF]),
        )
        ego[K.E_MIN_TTC] = K.INF
        ego[K.E_NEXT_DEC] = t_start  # a new level acts at once
        ego[K.E_PROG_S] = ego[K.E_S]  # the deadlock detector starts afresh
        ego[K.E_PROG_T] = t_start
        return sec

    def _finish_section(
        self, sec: SectionStart, n_ticks: int, reason: int, decision_times: list[float],
        low_level: LongitudinalController | None, failed: bool,
    ) -> SectionResult:
        """The :class:`SectionResult` of a section driven for ``n_ticks`` ticks (stored as
        :attr:`last_result`); moves the trip to the next section."""
        ego = sec.ego
        ticks = SectionTicks.from_columns(np.ascontiguousarray(self._out[:n_ticks].T))
        ata = self._crossing_time(ticks, sec.stop_s, sec.t_start_s, sec.s_start_m)
        self.state.section = sec.index + 1
        self.last_result = SectionResult(
            index=sec.index,
            ticks=ticks,
            ata_s=ata,
            reason=int(reason),
            collisions=int(ego[K.E_COLL] - sec.collisions0),
            aeb_events=int(ego[K.E_AEB] - sec.aeb0),
            min_ttc_s=float(ego[K.E_MIN_TTC]) if ego[K.E_MIN_TTC] < K.INF * 0.5 else np.inf,
            traffic_collisions=int(ego[K.E_TR_COLL] - sec.traffic_collisions0),
            decision_times_s=decision_times,
            fallbacks=int(getattr(low_level, "fallbacks", 0) - sec.fallbacks0),
            controller_failed=failed,
            shield_decisions=int(ego[K.E_SH_DEC] - sec.shield0[0]),
            shield_interventions=int(ego[K.E_SH_INT] - sec.shield0[1]),
            shield_infeasible=int(ego[K.E_SH_INF] - sec.shield0[2]),
        )
        return self.last_result

    @staticmethod
    def _crossing_time(ticks: SectionTicks, stop_s: float, t_start: float, s_start: float) -> float:
        """Time (s) the ego crossed ``stop_s`` (m), interpolated within the crossing tick."""
        time_s, pos_m = ticks["time_s"], ticks["position_m"]
        n = len(time_s)
        if n == 0:
            return float(t_start)
        t1, s1 = time_s[-1], pos_m[-1]
        if s1 < stop_s:  # ended early (time wall, deadlock) before the checkpoint
            return float(t1)
        t0 = time_s[-2] if n > 1 else t_start
        s0 = pos_m[-2] if n > 1 else s_start
        if s1 - s0 <= 1e-12:
            return float(t1)
        return float(t0 + (t1 - t0) * (stop_s - s0) / (s1 - s0))

    # ---- the seat's context for external controllers -------------------------------------
    def context(self, level: float, oracle: bool = False) -> LongitudinalContext:
        """What the ego's cruise controller knows now (:class:`LongitudinalContext`).

        The wrist is the Kalman filter's estimate (as the agents see it); ``oracle`` adds the
        true wrist state as ``wrist_state_true`` (for a controller that asks for it).

        The lead vehicle and the stop line come from the kernel's own perception
        (:func:`envs.kernel.perceive`), so an external controller sees what the built-in
        autopilot would; the map preview (segments) covers ``PREVIEW_M`` ahead.
        """
        st, scenario, cfg = self.state, self.scenario, self.config
        a = scenario.arrays
        ego, veh = st.ego, st.veh
        s, v, lane = ego[K.E_S], ego[K.E_V], ego[K.E_LANE]
        # the level's parameters (frozen) and their array, memoised per (profile, level):
        # an external controller asks every period, the level changes once per section
        memo = getattr(self, "_context_params", None)
        if memo is None or memo[0] is not self.profile or memo[1] != level:
            p = self.params_at(level)
            memo = self._context_params = (self.profile, level, p, p.as_array())
        params, params_arr = memo[2], memo[3]
        # the kernel sorts the vehicles on entry; sort copies the same way here
        order, rank = self._order.copy(), self._rank.copy()
        n_active = K.rebuild_order(veh, order, rank)
        _, lead, gap, lv, stop_line = K.perceive_on(
            veh, order, rank, n_active, ego, params_arr, self._g, a, self._trip
        )
        la = 0.0
        if gap < K.INF * 0.5:
            la = veh[lead, K.V_A]
        else:
            gap, lv = np.inf, 0.0
        stops = [stop_line] if stop_line < K.INF * 0.5 else []
        sel = (a.seg_end_m > s) & (a.seg_start_m < s + PREVIEW_M)
        nxt = a.checkpoints_m > s
        return LongitudinalContext(
            time_s=float(ego[K.E_T]),
            position_m=float(s),
            speed_mps=float(v),
            accel_mps2=float(ego[K.E_A]),
            lane=int(lane),
            level=float(level),
            params=params,
            lead_gap_m=float(gap),
            lead_speed_mps=float(lv),
            lead_accel_mps2=float(la),
            seg_start_m=a.seg_start_m[sel],
            seg_end_m=a.seg_end_m[sel],
            seg_limit_mps=a.seg_limit_mps[sel],
            seg_curvature_1pm=a.seg_curvature_1pm[sel],
            stop_s_m=np.array(stops, dtype=np.float64),
            checkpoint_s_m=a.checkpoints_m[nxt],
            checkpoint_eta_s=scenario.eta_s[nxt],
            route_length_m=float(a.length_m),
            wrist_mass_kg=cfg.wrist.mass_kg,
            wrist_stiffness_npm=cfg.wrist.stiffness_npm,
            wrist_damping_nspm=cfg.wrist.damping_nspm,
            wrist_state=st.kf_x[:, :2].copy(),
            actuator_lag_s=cfg.vehicle.actuator_lag_s,
            wake_threshold_mps2=cfg.sleep.threshold_mps2,
            standstill_gap_m=params.following_distance_m,
            wrist_bias_mps2=st.kf_x[:, 2].copy(),
            wrist_state_true=st.w_x.copy() if oracle else None,
            wrist_sample_age_s=float(st.fault_x[K.F_AGE]),
        )

    # ---- snapshots ------------------------------------------------------------------------
    def snapshot(self) -> BackendSnapshot:
        """The simulation state with the trip it belongs to (its scenario, shared: scenarios
        are never modified), so that :meth:`restore` can bring back that trip whatever trip
        the backend drives by then."""
        return BackendSnapshot(copy.deepcopy(self.state), self.scenario)

    def restore(self, snapshot: BackendSnapshot) -> None:
        """Back to a snapshot's state *and* its trip (route, signals, drivers, road, bias)."""
        if not isinstance(snapshot, BackendSnapshot):
            raise TypeError(
                f"snapshot = {type(snapshot).__name__}: expected a BackendSnapshot from "
                "NumbaBackend.snapshot()"
            )
        scenario = snapshot.scenario
        if scenario is not None and scenario is not self.scenario:
            if self.scenario is None:
                self._g = self._globals()
                n = self.config.traffic.max_vehicles + 1
                self._order = np.zeros(n, dtype=np.int64)
                self._rank = np.full(n, -1, dtype=np.int64)
            self.scenario = scenario
            self._trip = kernel_trip_arrays(scenario)
        self.state = copy.deepcopy(snapshot.state)
