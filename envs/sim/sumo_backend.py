"""The SUMO backend: SUMO drives the other vehicles and the signals, the kernel the ego.

``sim.backend = "sumo"`` (optional extra ``[sumo]``). The trip's scenario is the built-in
backend's (:func:`envs.sim.scenario.build_scenario`: route, signal timings, drivers, road,
sensor bias, random streams), and the ego — its 100 Hz longitudinal lag and lateral
manoeuvres, the autopilot or external controller, wrist, IMUs, Kalman filter — runs in the
compiled kernel exactly as in :class:`envs.sim.numba_backend.NumbaBackend`, with the kernel's
own traffic switched off (globals ``external_traffic = 1``: rows keep the acceleration they
are given).

SUMO (libsumo, in process) runs the traffic on the route's corridor network
(:func:`envs.sim.sumo_net.route_corridor_network`) every ``SUMO_STEP_S``:

1. the ego's state at trip time t is written into SUMO: SUMO drives its ego at the speed
   that keeps it on the kernel's ego (``setSpeed``; ``moveTo`` only for a lane change or a
   resync, see :meth:`SumoBackend._drive_ego`); the ego ignores SUMO's own safety checks;
2. SUMO steps to t + Δ (IDM car following, ``carFollowModel="IDM"`` with each driver's
   T, s0, a, b and desired-speed factor; LC2013 lane changes; ballistic integration);
3. each vehicle's route position and speed at t, with the acceleration it takes over the
   step ((v(t+Δ) − v(t))/Δ), go into the kernel's vehicle rows, and the phase of the ego's
   next signal is read back into the kernel's signal table; then the kernel runs the ticks
   to t + Δ. With ballistic integration the kernel's held-acceleration kinematics reproduce
   SUMO's positions at t + Δ, so the ego perceives the lead vehicle (gap, speed) and the
   signal as SUMO has them.

Demand mirrors the built-in traffic: the scenario's initial vehicles, then one vehicle
every 0.5 s whenever fewer than the target number are within the window around the ego
(25 % behind it, else 150–600 m ahead), each turning off at a junction with probability
LEAVE_PROBABILITY. Draws come from the trip seed; SUMO runs with ``--seed`` from it too, so a
trip is deterministic for its seed.

snapshot()/restore() raise NotImplementedError: SUMO's saveState/loadState does not restore
libsumo's subscriptions, vehicle types set at run time or the in-flight insertion queue
exactly, so a restored trip would not continue bit for bit.

libsumo is one SUMO per process: one SumoBackend drives at a time (a second one started
while another is running closes the first).
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from pathlib import Path

import numpy as np

from envs import kernel as K
from envs.config import EnvConfig
from envs.maps.route import CONTROLS
from envs.sim.backend import SectionResult
from envs.sim.numba_backend import NumbaBackend
from envs.sim.scenario import (
    LEAVE_PROBABILITY,
    WINDOW_AHEAD_M,
    WINDOW_BEHIND_M,
    Scenario,
    kernel_trip_arrays,
)
from envs.sim.sumo_net import SumoError, require_sumo, route_corridor_network, vtype_xml
from envs.vehicle.longitudinal import ControllerGaveUp, LongitudinalController

SUMO_STEP_S = 0.1  # SUMO's step (s): the kernel's traffic decision period
SPAWN_PERIOD_S = 0.5
SPAWN_CLEARANCE_M = 30.0  # no insertion this close to a known vehicle in the lane (m)
EGO_ID = "ego"
EGO_TRACKING_GAIN = 0.5  # share of SUMO's ego position error corrected per step
EGO_RESYNC_M = 0.5  # SUMO's ego is placed (moveTo) when it is off by more than this (m)
_SIGNAL = CONTROLS.index("signal")
_ACTIVE: list[SumoBackend] = []  # the backend that owns libsumo's one simulation


class SumoBackend(NumbaBackend):
    """SUMO traffic and signals around the kernel's ego (see the module docstring)."""

    def __init__(self, config: EnvConfig, sumo_options: tuple[str, ...] = ()) -> None:
        require_sumo()
        super().__init__(config)
        dt = self.config.sim.dt_s
        self._substeps = int(round(SUMO_STEP_S / dt))
        if abs(self._substeps * dt - SUMO_STEP_S) > 1e-9:
            raise ValueError(
                f"sim.dt_s = {dt}: the SUMO backend needs a tick that divides {SUMO_STEP_S} s"
            )
        self._sumo_options = tuple(sumo_options)
        self._folder: Path | None = None
        self._running = False
        self.vehicle_counts: list[int] = []  # vehicles in the window per SUMO step (bench)

    # ---- SUMO process -------------------------------------------------------------------
    def close(self) -> None:
        """Stop SUMO and delete the trip's network files."""
        if self._running:
            import libsumo

            with contextlib.suppress(Exception):  # already closed by SUMO itself
                libsumo.close()
            self._running = False
        if self in _ACTIVE:
            _ACTIVE.remove(self)
        if self._folder is not None:
            shutil.rmtree(self._folder, ignore_errors=True)
            self._folder = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown
            self.close()

    def _start(self, scenario: Scenario) -> None:
        import libsumo

        for other in list(_ACTIVE):
            other.close()
        self._folder = Path(tempfile.mkdtemp(prefix="sleepcruise-sumo-"))
        self.corridor = corridor = route_corridor_network(scenario.route, self._folder)
        types = self._vtypes(scenario)
        rou = self._folder / "types.rou.xml"
        rou.write_text("<routes>\n" + "\n".join(types) + "\n</routes>\n", encoding="utf-8")
        seed = int(np.random.SeedSequence([scenario.trip_seed, 0x5050]).generate_state(1)[0] >> 1)
        args = [
            "sumo",
            "-n", str(corridor.net),
            "-r", str(rou),
            "--step-length", f"{SUMO_STEP_S}",
            "--step-method.ballistic", "true",
            "--seed", str(seed % (2**31 - 1)),
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
            "--collision.action", "warn",
            "--collision.mingap-factor", "0",
            "--time-to-teleport", "-1",
            "--default.speeddev", "0",
            "--max-depart-delay", "0",
            "--error-log", str(self._folder / "sumo-errors.log"),
            *self._sumo_options,
        ]  # fmt: skip
        try:
            libsumo.start(args)
        except Exception as exc:  # SUMO's own message, never a hang
            log = self._folder / "sumo-errors.log"
            detail = log.read_text(encoding="utf-8").strip() if log.is_file() else ""
            raise SumoError(f"SUMO failed to start: {detail or exc}") from exc
        self._running = True
        _ACTIVE.append(self)

    def _vtypes(self, scenario: Scenario) -> list[str]:
        """One IDM vehicle type per scenario driver (``d<i>``) and the ego's type."""
        cfg = self.config
        common = {
            "carFollowModel": "IDM",
            "delta": 4,
            "length": cfg.vehicle.length_m,
            "emergencyDecel": cfg.vehicle.max_brake_mps2,
            "apparentDecel": cfg.vehicle.max_brake_mps2,
            "speedDev": 0,
            "lcKeepRight": 1.0,
            "lcCooperative": cfg.traffic.politeness,
        }
        rows = [
            vtype_xml(
                f"d{i}",
                {
                    **common,
                    "speedFactor": f"{d[0]:.6f}",
                    "tau": f"{d[1]:.6f}",
                    "minGap": f"{d[2]:.6f}",
                    "accel": f"{d[3]:.6f}",
                    "decel": f"{d[4]:.6f}",
                },
            )
            for i, d in enumerate(scenario.drivers)
        ]
        rows.append(vtype_xml(EGO_ID, {**common, "minGap": 0.5, "accel": 5.0, "decel": 9.0}))
        return rows

    # ---- set-up -------------------------------------------------------------------------
    def reset(self, trip_seed: int) -> Scenario:
        import libsumo

        scenario = super().reset(trip_seed)
        self.close()
        self._start(scenario)
        self._g["external_traffic"] = 1.0
        self._trip = kernel_trip_arrays(scenario)._replace(signals=scenario.signals.copy())
        self._rng = np.random.default_rng(np.random.SeedSequence([int(trip_seed), 0x50B0]))
        self._n_added = 0
        self._type_of: dict[str, int] = {}
        self._next_spawn_s = 0.0
        self._prev: dict[str, tuple[float, float, float]] = {}
        self._collisions: set[tuple[str, str]] = set()
        self.vehicle_counts = []
        c = self.corridor
        libsumo.route.add("ego_route", list(c.edge_ids))
        libsumo.vehicle.add(
            EGO_ID, "ego_route", typeID=EGO_ID, depart="now", departPos="0",
            departLane="0", departSpeed="0",
        )  # fmt: skip
        veh = self.state.veh
        for k in range(1, veh.shape[0]):
            if veh[k, K.V_ACTIVE] > 0.5:
                gaps = np.abs(scenario.drivers[:, 1:3] - veh[k, [K.V_T, K.V_S0]])
                di = int(np.argmin(gaps.sum(1)))
                self._add_vehicle(veh[k, K.V_S], int(veh[k, K.V_LANE]), di, f"{veh[k, K.V_V]:.6f}")
            veh[k, K.V_ACTIVE] = 0.0
        libsumo.simulationStep()  # inserts them at their positions
        self._t0_sumo = libsumo.simulation.getTime()
        libsumo.vehicle.setSpeedMode(EGO_ID, 0)
        libsumo.vehicle.setLaneChangeMode(EGO_ID, 0)
        self._program_signals(scenario)
        self._prev = self._read()
        return scenario

    def _program_signals(self, scenario: Scenario) -> None:
        """SUMO's lights run the scenario's timings (green, yellow, red, offset) from trip
        time 0: one phase group for all links of the corridor junction."""
        import libsumo

        a = scenario.arrays
        for j, node in enumerate(self.corridor.junction_node):
            if a.jct_control[j] != _SIGNAL:
                continue
            g, y, r, off = scenario.signals[j]
            n = len(libsumo.trafficlight.getControlledLinks(node))
            phases = [
                libsumo.trafficlight.Phase(float(d), s * n)
                for d, s in ((g, "G"), (y, "y"), (r, "r"))
            ]
            logic = libsumo.trafficlight.Logic("sc", 0, 0, phases)
            libsumo.trafficlight.setProgramLogic(node, logic)
            ph = float(off) % (g + y + r)  # phase time at trip time 0
            bounds = np.cumsum([g, y, r])
            idx = int(np.searchsorted(bounds, ph, side="right"))
            libsumo.trafficlight.setPhase(node, idx)
            libsumo.trafficlight.setPhaseDuration(node, float(bounds[idx] - ph))

    def _read_signal(self, j: int) -> None:
        """The phase of junction j's light as SUMO has it, into the kernel's signal table:
        the offset that makes :func:`envs.kernel.signal_phase` give SUMO's phase and switch."""
        import libsumo

        sig = self._trip.signals
        node = self.corridor.junction_node[j]
        p = libsumo.trafficlight.getPhase(node)
        next_switch = libsumo.trafficlight.getNextSwitch(node) - self._t0_sumo
        bounds = np.cumsum(sig[j, :3])
        sig[j, 3] = (bounds[p] - next_switch) % bounds[2]

    def _add_vehicle(self, s_m: float, lane: int, driver: int, speed: str) -> None:
        """Insert a vehicle at route position s_m (m) in ``lane`` with driver ``driver``; it
        follows the route and may turn off at each junction (LEAVE_PROBABILITY)."""
        import libsumo

        c = self.corridor
        k = int(np.searchsorted(c.start_m, s_m, side="right")) - 1
        k = min(max(k, 0), len(c.edge_ids) - 1)
        lane = min(lane, int(c.lanes[k]) - 1)
        edges = list(c.edge_ids[k:])
        for j, end_edge in enumerate(c.junction_edge):
            if end_edge >= k and self._rng.uniform() < LEAVE_PROBABILITY:
                edges = [*c.edge_ids[k : end_edge + 1], c.exit_edge[j]]
                break
        vid = f"v{self._n_added}"
        self._n_added += 1
        libsumo.route.add(f"r_{vid}", edges)
        pos = min(max(s_m - c.start_m[k], 0.0), c.length_m[k] - 0.1)
        libsumo.vehicle.add(
            vid, f"r_{vid}", typeID=f"d{driver}", depart="now", departPos=f"{pos:.4f}",
            departLane=str(lane), departSpeed=speed,
        )  # fmt: skip
        self._type_of[vid] = driver

    # ---- exchange with SUMO ------------------------------------------------------------
    def _read(self) -> dict[str, tuple[float, float, float]]:
        """Route position (m), speed (m/s) and lane of every vehicle on the corridor."""
        import libsumo

        v_ = libsumo.vehicle
        index = self._edge_index
        start = self.corridor.start_m
        out = {}
        for vid in v_.getIDList():
            if vid == EGO_ID:
                continue
            k = index.get(v_.getRoadID(vid))
            if k is None:
                continue  # on an exit road: gone from the route
            out[vid] = (start[k] + v_.getLanePosition(vid), v_.getSpeed(vid), v_.getLaneIndex(vid))
        return out

    @property
    def _edge_index(self) -> dict[str, int]:
        idx = getattr(self, "_edge_index_cache", None)
        if idx is None or idx[0] is not self.corridor:
            idx = (self.corridor, {e: k for k, e in enumerate(self.corridor.edge_ids)})
            self._edge_index_cache = idx
        return idx[1]

    def _exchange(self) -> None:
        """One SUMO step (module docstring, steps 1–3)."""
        import libsumo

        st, scenario, c = self.state, self.scenario, self.corridor
        ego, veh = st.ego, st.veh
        s, v = float(ego[K.E_S]), float(ego[K.E_V])
        t = float(ego[K.E_T])
        k = min(int(np.searchsorted(c.start_m, s, side="right")) - 1, len(c.edge_ids) - 1)
        lane = min(int(ego[K.E_LANE]), int(c.lanes[k]) - 1)
        pos = min(s - c.start_m[k], c.length_m[k] - 1e-3)
        if s < scenario.arrays.length_m - 1e-3:
            try:
                self._drive_ego(s, v, float(ego[K.E_A]), k, lane, pos)
            except libsumo.TraCIException:
                # SUMO moved the ego past the route's end in its last step (it arrived there
                # at the speed it was given): only in the last step's reach of the end
                if s < scenario.arrays.length_m - 2.0 * max(v, 1.0) * SUMO_STEP_S:
                    raise
        # demand
        if t >= self._next_spawn_s:
            self._next_spawn_s = t + SPAWN_PERIOD_S
            self._spawn(s)
            for vid, (sv, _, _) in self._prev.items():
                if sv < s - WINDOW_BEHIND_M:
                    libsumo.vehicle.remove(vid)
        libsumo.simulationStep()
        now = self._read()
        self._count_collisions(ego)
        # the vehicle rows: state at t, acceleration over the step
        rows = sorted(
            (vid for vid in self._prev if vid in now),
            key=lambda vid: abs(self._prev[vid][0] - s),
        )
        veh[1:, K.V_ACTIVE] = 0.0
        n = 0
        a = scenario.arrays
        drivers = scenario.drivers
        for vid in rows:
            sv, vv, lv = self._prev[vid]
            if not (s - WINDOW_BEHIND_M <= sv <= s + WINDOW_AHEAD_M):
                continue
            n += 1
            if n >= veh.shape[0]:
                break
            d = drivers[self._type_of[vid]]
            row = veh[n]
            row[K.V_ACTIVE] = 1.0
            row[K.V_S] = sv
            row[K.V_V] = vv
            row[K.V_A] = (now[vid][1] - vv) / SUMO_STEP_S
            row[K.V_LANE] = float(lv)
            row[K.V_V0F], row[K.V_T], row[K.V_S0], row[K.V_AMAX], row[K.V_B] = d
            row[K.V_SEG] = min(int(np.searchsorted(a.seg_end_m, sv, side="right")),
                               len(a.seg_end_m) - 1)  # fmt: skip
            row[K.V_JCT] = int(np.searchsorted(a.jct_s_m, sv, side="left"))
        self.vehicle_counts.append(min(n, veh.shape[0] - 1))
        self._prev = now
        j = int(veh[0, K.V_JCT])
        if j < len(a.jct_s_m) and a.jct_control[j] == _SIGNAL:
            self._read_signal(j)

    def _drive_ego(self, s: float, v: float, a: float, k: int, lane: int, pos: float) -> None:
        """SUMO's ego follows the kernel's (route position s m, speed v m/s, acceleration
        a m/s², on edge k, ``lane``, lane position ``pos`` m) by its speed: SUMO moves it
        over the step at the speed the kernel will have at the step's end, plus half the
        position error per step (EGO_TRACKING_GAIN; measured on a dense generated trip and a
        Town07 trip: median 0.3 mm, 99th percentile ≤ 1 cm, at most 9 cm). Moved by SUMO, it
        occupies every lane its body covers, so a follower sees it while its rear is still on
        the edge before a junction — also a follower that turns off there (``moveTo``
        registers the front's lane only: such a follower drove into the ego's rear).
        ``moveTo`` places it only when it changes lane or is off by more than EGO_RESYNC_M."""
        import libsumo

        vs = libsumo.vehicle
        c = self.corridor
        k_sumo = self._edge_index.get(vs.getRoadID(EGO_ID))
        err = np.inf
        if k_sumo is not None and vs.getLaneIndex(EGO_ID) == lane:
            err = s - (c.start_m[k_sumo] + vs.getLanePosition(EGO_ID))
        if abs(err) > EGO_RESYNC_M:
            vs.moveTo(EGO_ID, f"{c.edge_ids[k]}_{lane}", pos)
            vs.setSpeed(EGO_ID, v)
            return
        v_end = max(v + a * SUMO_STEP_S, 0.0)
        vs.setSpeed(EGO_ID, max(v_end + EGO_TRACKING_GAIN * err / SUMO_STEP_S, 0.0))

    def _spawn(self, ego_s: float) -> None:
        """One new vehicle when fewer than the target are in the window (as the kernel's
        ``try_spawn``: 25 % just inside the window behind, else 150–600 m ahead)."""
        n_window = sum(
            1 for sv, _, _ in self._prev.values()
            if ego_s - WINDOW_BEHIND_M <= sv <= ego_s + WINDOW_AHEAD_M
        )  # fmt: skip
        if n_window >= self._g["target_vehicles"] or n_window >= self.config.traffic.max_vehicles:
            return
        r = self._rng
        if r.uniform() < 0.25:
            s_new = ego_s - WINDOW_BEHIND_M + 10.0
        else:
            s_new = ego_s + 150.0 + r.uniform() * (WINDOW_AHEAD_M - 150.0)
        lane_pick = r.uniform()
        driver = int(r.integers(len(self.scenario.drivers)))
        if s_new < 0.0 or s_new > self.scenario.arrays.length_m - 50.0:
            return
        c = self.corridor
        k = min(int(np.searchsorted(c.start_m, s_new, side="right")) - 1, len(c.edge_ids) - 1)
        lane = 1 if c.lanes[k] == 2 and lane_pick < 0.4 else 0
        for sv, _, lv in self._prev.values():
            if lv == lane and abs(sv - s_new) < SPAWN_CLEARANCE_M:
                return
        if abs(self.state.ego[K.E_S] - s_new) < SPAWN_CLEARANCE_M:
            return
        self._add_vehicle(s_new, lane, driver, "max")

    def _count_collisions(self, ego: np.ndarray) -> None:
        """SUMO's collisions this step: new traffic–traffic pairs into E_TR_COLL, a vehicle
        running into the ego into E_COLL (the ego's own rear-ending is the kernel's)."""
        import libsumo

        pairs = {(col.collider, col.victim) for col in libsumo.simulation.getCollisions()}
        for collider, victim in pairs - self._collisions:
            if victim == EGO_ID:
                ego[K.E_COLL] += 1.0
            elif collider != EGO_ID:
                ego[K.E_TR_COLL] += 1.0
        self._collisions = pairs

    # ---- driving ------------------------------------------------------------------------
    def drive_section(
        self, level: float, low_level: LongitudinalController | None = None
    ) -> SectionResult:
        """Drive from the current checkpoint to the next at ``level``, SUMO stepping every
        SUMO_STEP_S and the kernel the ticks between."""
        if self.state is not None and not self._running:
            raise RuntimeError("SUMO is not running (closed): call reset()")
        sec = self._start_section(level, low_level)
        ego, params, stop_s, timeout = sec.ego, sec.params, sec.stop_s, sec.timeout_s
        decision_times: list[float] = []
        failed = False
        external = not (low_level is None or getattr(low_level, "compiled", False))
        dt = self.config.sim.dt_s
        period = max(int(round(low_level.period_s / dt)), 1) if external else 0
        n = 0
        next_cmd = 0
        reason = K.STOP_PERIOD
        while True:
            tick = int(round(ego[K.E_TICK]))
            if tick % self._substeps == 0:
                self._exchange()
            if external and n >= next_cmd:
                import time

                t0 = time.perf_counter()
                try:
                    ego[K.E_EXT_U] = float(low_level.command(self.context(level, False)))
                except ControllerGaveUp:
                    failed = True
                    if n == 0:
                        self._rows(period)
                        k, _ = self._run(params, stop_s, period, 1, 0, timeout)
                        n += k
                    reason = K.STOP_PERIOD
                    break
                decision_times.append(time.perf_counter() - t0)
                next_cmd = n + period
            chunk = self._substeps - tick % self._substeps
            if external:
                chunk = min(chunk, next_cmd - n)
            self._rows(n + chunk)
            k, reason = self._run(params, stop_s, chunk, int(external), n, timeout)
            n += k
            if reason != K.STOP_PERIOD:  # the kernel ends it at the wall or a deadlock
                break
        result = self._finish_section(sec, n, reason, decision_times, low_level, failed)
        if self.state.section >= self.scenario.route.n_sections:
            self.close()  # the trip is over: free SUMO
        return result

    # ---- snapshots ------------------------------------------------------------------------
    def snapshot(self) -> object:
        raise NotImplementedError(
            "SumoBackend.snapshot(): SUMO's saveState/loadState does not bring back libsumo's "
            "run-time state (subscriptions, run-time vehicle types and routes, the insertion "
            "queue) exactly; use sim.backend = 'numba' for snapshots"
        )

    def restore(self, snapshot: object) -> None:
        raise NotImplementedError(
            "SumoBackend.restore(): snapshots are not supported with SUMO (see snapshot())"
        )
