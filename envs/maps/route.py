"""A planned route as the simulation sees it: a 1-D path with piecewise-constant properties.

Positions ``s_m`` are arc length from the route's start. The route is cut into
*segments* (constant curvature, speed limit and lane count) and carries its *junctions*
(stop line position, control, manoeuvre) and *checkpoints* (paper §III-A). The map
generator (``envs.maps.planner``) builds routes; the kernel reads :meth:`Route.arrays`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from envs import limits as L

CONTROLS = ("none", "signal", "stop", "yield")
MANEUVERS = ("straight", "left", "right")


def check_speed_limit(value: float, where: str, unit: str = "m/s", unit_mps: float = 1.0) -> float:
    """A posted speed limit ``value`` (in ``unit``, one of which is ``unit_mps`` m/s) in m/s;
    ValueError naming ``where``, the value and the range [1, 70] m/s
    (``limits.SPEED_LIMIT_MIN_MPS``, ``limits.SPEED_LIMIT_MAX_MPS``) in ``unit`` if outside."""
    lo, hi = L.SPEED_LIMIT_MIN_MPS / unit_mps, L.SPEED_LIMIT_MAX_MPS / unit_mps
    allowed = f"allowed a posted limit in [{lo:.6g}, {hi:.6g}] {unit}"
    if not math.isfinite(value):
        raise ValueError(f"{where} = {value!r}: must be finite; {allowed}")
    if not 0.0 < value <= hi:
        raise ValueError(f"{where} = {value!r}: not a speed in (0, {hi:.6g}] {unit}; {allowed}")
    if value < lo:
        raise ValueError(
            f"{where} = {value!r}: below {lo:.6g} {unit} ({L.SPEED_LIMIT_MIN_MPS * 3.6:g} km/h), "
            f"slower than any posted limit; {allowed}"
        )
    return value * unit_mps


@dataclass(frozen=True)
class Segment:
    """A stretch of route with constant properties.

    curvature_1pm: signed path curvature κ (1/m), positive turning left.
    """

    s_start_m: float
    length_m: float
    curvature_1pm: float
    speed_limit_mps: float
    lanes: int
    edge_id: int = -1
    is_junction_turn: bool = False

    @property
    def s_end_m(self) -> float:
        return self.s_start_m + self.length_m


@dataclass(frozen=True)
class Junction:
    """A junction the route crosses; ``s_m`` is its stop line along the route."""

    s_m: float
    control: str  # one of CONTROLS
    maneuver: str  # one of MANEUVERS
    node_id: int = -1


class RouteArrays(NamedTuple):
    """Flat float64/int64 arrays of a route, the form the compiled kernel reads (one argument).

    Segment ``k`` covers [seg_start_m[k], seg_end_m[k]); junction ``j`` has its stop line at
    jct_s_m[j] (m along the route).
    """

    seg_start_m: np.ndarray
    seg_end_m: np.ndarray
    seg_curvature_1pm: np.ndarray
    seg_limit_mps: np.ndarray
    seg_lanes: np.ndarray  # int64
    jct_s_m: np.ndarray
    jct_control: np.ndarray  # int64 index into CONTROLS
    jct_maneuver: np.ndarray  # int64 index into MANEUVERS
    checkpoints_m: np.ndarray
    length_m: float


@dataclass(frozen=True)
class Route:
    """A planned route: segments that tile [0, length_m], junctions, checkpoints, geometry."""

    segments: tuple[Segment, ...]
    junctions: tuple[Junction, ...]
    checkpoints_m: np.ndarray
    polyline_xy_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    map_name: str = ""

    @property
    def length_m(self) -> float:
        return self.segments[-1].s_end_m

    @property
    def n_sections(self) -> int:
        return len(self.checkpoints_m) - 1

    def validate(self) -> None:
        """Raise ValueError if segments do not tile the route or values are out of range.

        Bounds (:mod:`envs.limits`): route length ≤ 100 km; speed limits in [1, 70] m/s;
        |curvature| ≤ 1/3 m⁻¹ (3 m turn radius); at most 100 000 segments and junctions and
        2000 sections, each section ≥ 1 m; all numbers finite.
        """
        if not self.segments:
            raise ValueError("segments: empty, a route needs at least one segment")
        if len(self.segments) > L.MAX_ROUTE_SEGMENTS:
            raise ValueError(
                f"segments: {len(self.segments)} segments, allowed at most {L.MAX_ROUTE_SEGMENTS}"
            )
        if len(self.junctions) > L.MAX_ROUTE_JUNCTIONS:
            raise ValueError(
                f"junctions: {len(self.junctions)} junctions, allowed at most "
                f"{L.MAX_ROUTE_JUNCTIONS}"
            )
        s = 0.0
        for i, seg in enumerate(self.segments):
            w = f"segments[{i}]"
            for name in ("s_start_m", "length_m", "curvature_1pm", "speed_limit_mps"):
                if not math.isfinite(getattr(seg, name)):
                    raise ValueError(f"{w}.{name} = {getattr(seg, name)}: must be finite")
            if abs(seg.s_start_m - s) > 1e-6:
                raise ValueError(
                    f"{w}.s_start_m = {seg.s_start_m}: expected {s} (where segment {i - 1} ends)"
                )
            if seg.length_m <= 0:
                raise ValueError(f"{w}.length_m = {seg.length_m}: must be > 0")
            check_speed_limit(seg.speed_limit_mps, f"{w}.speed_limit_mps")
            if abs(seg.curvature_1pm) > L.CURVATURE_MAX_1PM:
                raise ValueError(
                    f"{w}.curvature_1pm = {seg.curvature_1pm}: allowed |curvature| <= "
                    f"{L.CURVATURE_MAX_1PM:.6g} 1/m (turn radius >= {L.MIN_TURN_RADIUS_M:g} m)"
                )
            if seg.lanes not in (1, 2):
                raise ValueError(f"{w}.lanes = {seg.lanes}: allowed 1 or 2")
            s = seg.s_end_m
        if s > L.ROUTE_LENGTH_MAX_M:
            raise ValueError(
                f"length_m = {s}: the segments end at {s} m; allowed at most "
                f"{L.ROUTE_LENGTH_MAX_M:g} m"
            )
        cps = np.asarray(self.checkpoints_m, dtype=float)
        if cps.ndim != 1 or len(cps) < 2 or cps[0] != 0.0 or abs(cps[-1] - s) > 1e-6:
            raise ValueError(
                f"checkpoints_m must start at 0 and end at the route length {s} m "
                f"(got {len(cps)} values)"
            )
        if not np.all(np.isfinite(cps)):
            raise ValueError("checkpoints_m: all values must be finite")
        if len(cps) - 1 > L.MAX_SECTIONS:
            raise ValueError(
                f"checkpoints_m: {len(cps) - 1} sections, allowed at most {L.MAX_SECTIONS}"
            )
        gaps = np.diff(cps)
        if np.any(gaps < L.SECTION_MIN_M):
            k = int(np.argmax(gaps < L.SECTION_MIN_M))
            raise ValueError(
                f"checkpoints_m[{k + 1}] = {cps[k + 1]}: sections must be at least "
                f"{L.SECTION_MIN_M:g} m long (checkpoints strictly increasing); this one is "
                f"{gaps[k]} m"
            )
        for i, j in enumerate(self.junctions):
            w = f"junctions[{i}]"
            if j.control not in CONTROLS:
                raise ValueError(f"{w}.control = {j.control!r}: allowed {CONTROLS}")
            if j.maneuver not in MANEUVERS:
                raise ValueError(f"{w}.maneuver = {j.maneuver!r}: allowed {MANEUVERS}")
            if not (0.0 <= j.s_m <= s):
                raise ValueError(f"{w}.s_m = {j.s_m}: must lie on the route [0, {s}]")
        if any(b.s_m < a.s_m for a, b in zip(self.junctions, self.junctions[1:], strict=False)):
            raise ValueError("junctions must be ordered by s_m")

    def arrays(self) -> RouteArrays:
        seg = self.segments
        return RouteArrays(
            seg_start_m=np.array([x.s_start_m for x in seg], dtype=np.float64),
            seg_end_m=np.array([x.s_end_m for x in seg], dtype=np.float64),
            seg_curvature_1pm=np.array([x.curvature_1pm for x in seg], dtype=np.float64),
            seg_limit_mps=np.array([x.speed_limit_mps for x in seg], dtype=np.float64),
            seg_lanes=np.array([x.lanes for x in seg], dtype=np.int64),
            jct_s_m=np.array([j.s_m for j in self.junctions], dtype=np.float64),
            jct_control=np.array([CONTROLS.index(j.control) for j in self.junctions], np.int64),
            jct_maneuver=np.array([MANEUVERS.index(j.maneuver) for j in self.junctions], np.int64),
            checkpoints_m=np.asarray(self.checkpoints_m, dtype=np.float64),
            length_m=float(self.length_m),
        )

    def section_info(self, i: int) -> SectionInfo:
        """Map features of section i (between checkpoints i and i+1); i may be one past the end."""
        if i >= self.n_sections:
            return SectionInfo(0.0, 0.0, 0.0, 0, 0, 0)
        a, b = float(self.checkpoints_m[i]), float(self.checkpoints_m[i + 1])
        limit = 0.0
        for seg in self.segments:
            overlap = min(seg.s_end_m, b) - max(seg.s_start_m, a)
            if overlap > 0:
                limit += seg.speed_limit_mps * overlap
        limit /= b - a
        n = {m: 0 for m in MANEUVERS}
        for j in self.junctions:
            if a <= j.s_m < b or (b == self.length_m and j.s_m == b):
                n[j.maneuver] += 1
        return SectionInfo(a, b, limit, n["left"], n["right"], n["straight"])


@dataclass(frozen=True)
class SectionInfo:
    """Map features of one section (paper eq. state: S_lmt, N_lt, N_rt, N_st)."""

    start_m: float
    end_m: float
    speed_limit_mps: float  # length-weighted mean of the posted limits
    n_left: int
    n_right: int
    n_straight: int
