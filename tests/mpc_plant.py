"""A synthetic closed loop for the MPC tests: a small plant with the prediction model's physics.

The plant has the same physics the prediction model assumes (``docs/model.md``): first-order
actuator lag τ from command to acceleration, the infant-wrist mass–spring–damper on the
longitudinal axis (driven by the car's acceleration) and on the lateral axis (driven by
v²κ along the path, with 10 m linear curvature transitions at curve ends as clothoids give),
both stepped exactly (ZOH) at the physics tick, 100 Hz; the speed is
clamped at standstill (brakes hold, they do not reverse the car). The controller is called
every ``period_s`` with a :class:`envs.vehicle.longitudinal.LongitudinalContext` built the way the
env builds it, and its command is held in between. Its road pieces are :class:`PlantSegment`
and its trips :class:`PlantScenario` (not the env's ``Segment``/``Scenario``).

:func:`urban_scenario`: a Town07-like stretch — a 40 mph straight, a 35 mph curve of 60 m
radius, a signal that is red until ``red_until_s`` (its stop line in the 35 mph zone), a
25 mph section, and a slower lead vehicle (constant speed) that the ego catches after the
signal and that turns off at 1300 m; three checkpoints with ETAs planned at the posted
limits. :func:`straight_scenario`: one straight road at one limit (the linear model is exact
there).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controllers.mpc.base import MpcBase
from controllers.mpc.model import NX, A, S, V, WristParams, linear_model
from controllers.mpc.problem import StepProblem
from envs.vehicle.longitudinal import LongitudinalContext, LongitudinalController
from envs.vehicle.profiles import get_profile
from toolkit.bench.mpc_replay import recorded_problems

MPH = 0.44704  # m/s per mile per hour
PHYSICS_TICK_S = 0.01


@dataclass(frozen=True)
class PlantSegment:
    """A stretch of road with one posted limit and one curvature."""

    start_m: float
    end_m: float
    limit_mps: float
    curvature_1pm: float = 0.0


@dataclass(frozen=True)
class Signal:
    """A traffic signal whose stop line requires a stop for red_from_s ≤ t < red_until_s."""

    stop_s_m: float
    red_from_s: float
    red_until_s: float


@dataclass(frozen=True)
class Lead:
    """A lead vehicle at constant speed; its rear is at rear0_m + speed_mps · t until it turns
    off the route when its rear reaches ``exit_m``."""

    rear0_m: float
    speed_mps: float
    exit_m: float = np.inf

    def gap_m(self, t_s: np.ndarray, s_m: np.ndarray, preview_m: float) -> np.ndarray:
        """Bumper-to-bumper gap from an ego front at ``s_m``; inf when not in preview."""
        rear = self.rear0_m + self.speed_mps * np.asarray(t_s, dtype=np.float64)
        gap = rear - np.asarray(s_m, dtype=np.float64)
        visible = (gap > 0.0) & (gap <= preview_m) & (rear < self.exit_m)
        return np.where(visible, gap, np.inf)


@dataclass(frozen=True)
class PlantScenario:
    """Everything a synthetic trip needs (SI units)."""

    segments: tuple[PlantSegment, ...]
    signals: tuple[Signal, ...] = ()
    lead: Lead | None = None
    checkpoints_m: tuple[float, ...] = ()
    eta_s: tuple[float, ...] = ()
    start_speed_mps: float = 0.0
    start_position_m: float = 0.0
    preview_m: float = 250.0
    actuator_lag_s: float = 0.3
    wrist: WristParams = field(default_factory=WristParams)
    wake_threshold_mps2: float = 2.0
    profile: str = "intended"
    max_time_s: float = 200.0
    curve_transition_m: float = 10.0  # clothoid-like linear curvature ramps at curve ends

    @property
    def route_length_m(self) -> float:
        return max(seg.end_m for seg in self.segments)

    def limit_at(self, s_m: np.ndarray, speed_factor: float, curve_lat_mps2: float) -> np.ndarray:
        """The limit profile the ego must keep (m/s): limit × factor and the curve speed."""
        s = np.atleast_1d(np.asarray(s_m, dtype=np.float64))
        out = np.full(s.shape, np.inf)
        for seg in self.segments:
            bound = seg.limit_mps * speed_factor
            if abs(seg.curvature_1pm) > 1e-9:
                bound = min(bound, float(np.sqrt(curve_lat_mps2 / abs(seg.curvature_1pm))))
            inside = (s >= seg.start_m) & (s < seg.end_m)
            out = np.where(inside, np.minimum(out, bound), out)
        return out

    def curvature_at(self, s_m: float) -> float:
        """Path curvature (1/m): each segment's value, with linear ramps of
        ``curve_transition_m`` centred on its ends (the preview still reports the steps)."""
        half = 0.5 * self.curve_transition_m
        out = 0.0
        for seg in self.segments:
            if seg.curvature_1pm != 0.0 and seg.start_m - half <= s_m < seg.end_m + half:
                up = min(max((s_m - seg.start_m) / self.curve_transition_m + 0.5, 0.0), 1.0)
                down = min(max((s_m - seg.end_m) / self.curve_transition_m + 0.5, 0.0), 1.0)
                out += (up - down) * seg.curvature_1pm
        return out


def eta_at_limits_s(segments: tuple[PlantSegment, ...], positions_m: tuple[float, ...]) -> tuple:
    """Times (s) to reach ``positions_m`` driving every segment at its posted limit."""
    out = []
    for p in positions_m:
        t = 0.0
        for seg in segments:
            length = max(0.0, min(seg.end_m, p) - seg.start_m)
            t += length / seg.limit_mps
        out.append(t)
    return tuple(out)


def urban_scenario(
    *,
    red_until_s: float = 40.0,
    with_lead: bool = True,
    lead_speed_mps: float = 5.0,
    lead_rear0_m: float = 660.0,
) -> PlantScenario:
    """The closed-loop test scenario of the module docstring (1.5 km, about 2 minutes)."""
    segments = (
        PlantSegment(0.0, 300.0, 40 * MPH),
        PlantSegment(300.0, 420.0, 35 * MPH, 1.0 / 60.0),
        PlantSegment(420.0, 700.0, 35 * MPH),
        PlantSegment(700.0, 1500.0, 25 * MPH),
    )
    checkpoints = (420.0, 700.0, 1500.0)
    return PlantScenario(
        segments=segments,
        signals=(Signal(stop_s_m=640.0, red_from_s=0.0, red_until_s=red_until_s),),
        lead=Lead(rear0_m=lead_rear0_m, speed_mps=lead_speed_mps, exit_m=1300.0)
        if with_lead
        else None,
        checkpoints_m=checkpoints,
        eta_s=eta_at_limits_s(segments, checkpoints),
    )


def straight_scenario(
    *,
    length_m: float = 600.0,
    limit_mps: float = 15.0,
    start_speed_mps: float = 8.0,
    lead: Lead | None = None,
    eta_factor: float = 1.0,
) -> PlantScenario:
    """A straight road at one limit, no signals; optionally a lead. The ETA is the time at
    the posted limit × ``eta_factor``."""
    segments = (PlantSegment(0.0, length_m, limit_mps),)
    eta = tuple(e * eta_factor for e in eta_at_limits_s(segments, (length_m,)))
    return PlantScenario(
        segments=segments,
        lead=lead,
        checkpoints_m=(length_m,),
        eta_s=eta,
        start_speed_mps=start_speed_mps,
    )


@dataclass
class PlantState:
    """True state of the synthetic car: lon model states and the lateral wrist."""

    time_s: float
    x: np.ndarray  # [s, v, a, x_w, ẋ_w]
    lat: np.ndarray  # [x_w, ẋ_w] lateral


def make_context(scn: PlantScenario, st: PlantState, level: float) -> LongitudinalContext:
    """The context the env would give the controller now."""
    params = get_profile(scn.profile).params(level)
    s = float(st.x[S])
    t = st.time_s
    ahead = [seg for seg in scn.segments if seg.end_m > s and seg.start_m < s + scn.preview_m]
    stops = [
        sig.stop_s_m
        for sig in scn.signals
        if sig.red_from_s <= t < sig.red_until_s and s < sig.stop_s_m <= s + scn.preview_m
    ]
    gap, v_l = np.inf, 0.0
    if scn.lead is not None:
        gap = float(scn.lead.gap_m(np.array([t]), np.array([s]), scn.preview_m)[0])
        v_l = scn.lead.speed_mps if np.isfinite(gap) else 0.0
    cps = [(c, e) for c, e in zip(scn.checkpoints_m, scn.eta_s, strict=True) if c > s]
    wrist_state = np.zeros((3, 2))
    wrist_state[0] = st.x[3:]
    wrist_state[1] = st.lat
    return LongitudinalContext(
        time_s=t,
        position_m=s,
        speed_mps=float(st.x[V]),
        accel_mps2=float(st.x[A]),
        lane=0,
        level=float(level),
        params=params,
        lead_gap_m=float(gap),
        lead_speed_mps=float(v_l),
        lead_accel_mps2=0.0,
        seg_start_m=np.array([seg.start_m for seg in ahead]),
        seg_end_m=np.array([seg.end_m for seg in ahead]),
        seg_limit_mps=np.array([seg.limit_mps for seg in ahead]),
        seg_curvature_1pm=np.array([seg.curvature_1pm for seg in ahead]),
        stop_s_m=np.array(stops, dtype=np.float64),
        checkpoint_s_m=np.array([c for c, _ in cps], dtype=np.float64),
        checkpoint_eta_s=np.array([e for _, e in cps], dtype=np.float64),
        route_length_m=scn.route_length_m,
        wrist_mass_kg=scn.wrist.mass_kg,
        wrist_stiffness_npm=scn.wrist.stiffness_npm,
        wrist_damping_nspm=scn.wrist.damping_nspm,
        wrist_state=wrist_state,
        actuator_lag_s=scn.actuator_lag_s,
        wake_threshold_mps2=scn.wake_threshold_mps2,
        standstill_gap_m=params.following_distance_m,
    )


@dataclass
class TripLog:
    """Per-physics-tick record of a synthetic trip (arrays of equal length)."""

    time_s: np.ndarray
    position_m: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    command_mps2: np.ndarray
    wrist_lon_mps2: np.ndarray
    wrist_lat_mps2: np.ndarray
    gap_m: np.ndarray  # inf without a lead in preview
    required_gap_m: np.ndarray  # standstill gap + time headway × speed
    limit_mps: np.ndarray  # limit profile at the ego's position
    stop_lines_passed_red: int  # times the ego crossed a stop line while it required a stop
    arrival_s: float  # when the ego passed the route end (inf if it did not)
    checkpoint_arrival_s: tuple[float, ...]

    @property
    def wrist_mps2(self) -> np.ndarray:
        """Combined horizontal wrist acceleration magnitude (m/s²)."""
        return np.hypot(self.wrist_lon_mps2, self.wrist_lat_mps2)

    @property
    def jerk_mps3(self) -> np.ndarray:
        return np.gradient(self.accel_mps2, self.time_s)

    def rms_wrist_mps2(self) -> float:
        return float(np.sqrt(np.mean(self.wrist_mps2**2)))


def run_trip(
    controller: LongitudinalController,
    scn: PlantScenario,
    level: float,
    *,
    start_state: np.ndarray | None = None,
    max_time_s: float | None = None,
    seed: int = 0,
) -> TripLog:
    """Drive ``scn`` in closed loop with ``controller`` at ``level``; record every tick."""
    params = get_profile(scn.profile).params(level)
    tick = PHYSICS_TICK_S
    ticks_per_cmd = int(round(controller.period_s / tick))
    if abs(ticks_per_cmd * tick - controller.period_s) > 1e-9 or ticks_per_cmd < 1:
        raise ValueError(
            f"period_s = {controller.period_s!r}: allowed a whole number of {tick} s ticks"
        )
    plant = linear_model(tick, scn.actuator_lag_s, scn.wrist)
    x = np.zeros(NX)
    x[S] = scn.start_position_m
    x[V] = scn.start_speed_mps
    if start_state is not None:
        x[: len(start_state)] = start_state
    st = PlantState(time_s=0.0, x=x, lat=np.zeros(2))
    controller.reset(seed=seed)
    t_end = scn.max_time_s if max_time_s is None else max_time_s
    n_max = int(round(t_end / tick))
    rec = np.full((n_max, 10), np.nan)
    red_crossings = 0
    arrival = np.inf
    cp_arrival = [np.inf] * len(scn.checkpoints_m)
    u = 0.0
    n_done = 0
    for i in range(n_max):
        if i % ticks_per_cmd == 0:
            ctx = make_context(scn, st, level)
            u = float(controller.command(ctx))
        s_before = st.x[S]
        kappa = scn.curvature_at(s_before)
        a_lat = st.x[V] ** 2 * kappa
        st.x = plant.a_d @ st.x + plant.b_d * u
        st.lat = plant.lat_a_d @ st.lat + plant.lat_b_d * a_lat
        if st.x[V] < 0.0:
            st.x[V] = 0.0
            st.x[A] = max(st.x[A], 0.0)
        st.time_s = (i + 1) * tick
        s_now = st.x[S]
        for sig in scn.signals:
            red = sig.red_from_s <= st.time_s < sig.red_until_s
            if red and s_before <= sig.stop_s_m < s_now:
                red_crossings += 1
        for j, c in enumerate(scn.checkpoints_m):
            if cp_arrival[j] == np.inf and s_now >= c:
                cp_arrival[j] = st.time_s
        rec[i, :7] = (
            st.time_s,
            s_now,
            st.x[V],
            st.x[A],
            u,
            plant.wrist_row @ st.x,
            plant.lat_row @ st.lat,
        )
        n_done = i + 1
        if s_now >= scn.route_length_m:
            arrival = st.time_s
            break
    r = rec[:n_done]
    r[:, 7] = np.inf if scn.lead is None else scn.lead.gap_m(r[:, 0], r[:, 1], scn.preview_m)
    r[:, 8] = params.following_distance_m + params.time_headway_s * r[:, 2]
    r[:, 9] = scn.limit_at(r[:, 1], params.speed_factor, params.curve_lat_accel_mps2)
    return TripLog(
        time_s=r[:, 0],
        position_m=r[:, 1],
        speed_mps=r[:, 2],
        accel_mps2=r[:, 3],
        command_mps2=r[:, 4],
        wrist_lon_mps2=r[:, 5],
        wrist_lat_mps2=r[:, 6],
        gap_m=r[:, 7],
        required_gap_m=r[:, 8],
        limit_mps=r[:, 9],
        stop_lines_passed_red=red_crossings,
        arrival_s=float(arrival),
        checkpoint_arrival_s=tuple(float(c) for c in cp_arrival),
    )


def straight_comparison_scenario() -> PlantScenario:
    """Straight 15 m/s road, a 9 m/s lead 60 m ahead, ETA 10 % tighter than the limit allows."""
    return straight_scenario(
        length_m=800.0,
        limit_mps=15.0,
        start_speed_mps=10.0,
        lead=Lead(rear0_m=60.0, speed_mps=9.0, exit_m=450.0),
        eta_factor=0.9,
    )


def record_problems(
    ctrl: MpcBase, scn: PlantScenario, level: float, n_steps: int
) -> list[StepProblem]:
    """The step problems ``ctrl`` solved on ``scn`` in closed loop (first ``n_steps`` periods)."""
    with recorded_problems(ctrl) as problems:
        run_trip(ctrl, scn, level, max_time_s=n_steps * ctrl.period_s)
    return problems
