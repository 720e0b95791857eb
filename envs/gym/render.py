"""Frames of a trip: a top-down view of the road around the ego and a strip of its state.

A frame is an ``(H, W, 3)`` uint8 RGB image (:data:`FRAME_SHAPE`), drawn with Pillow (no
matplotlib per frame, a few milliseconds each):

- **road view** — the route around the ego, straightened: the horizontal axis is distance
  along the route (:data:`VIEW_BEHIND_M` behind the ego to :data:`VIEW_AHEAD_M` ahead), the
  vertical axis the lateral offset (left up), both at one scale (:attr:`FrameLayout.px_per_m`).
  This is the simulation's own geometry: the kernel moves vehicles along the route's arc
  length in lanes. It shows the lanes (one or two per segment), stop lines at signalled,
  stop- and yield-controlled junctions with each signal's phase at the frame's time, the
  checkpoints, the ego (:data:`EGO_RGB`) and the other vehicles (:data:`TRAFFIC_RGB`).
  Vehicle positions are front bumpers (as in the kernel: gap = s_lead − s − length).
- **route bar** — the whole route with checkpoints, junctions and the ego's progress.
- **strip** — speed against the posted limit, the level (0–10) and the wrist signal the
  sleep model reads over the last :data:`TRACE_WINDOW_S` seconds against the wake threshold.

Frames come from the env (:class:`EnvRenderer`, the state at the end of the last step) or from
a saved trip record's per-tick arrays (:func:`record_frames`; the record keeps the ego, not the
other traffic, so only the perceived lead vehicle — from ``lead_gap_m`` — is drawn there).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from envs import kernel as K
from envs.config import EnvConfig
from envs.maps.route import CONTROLS, RouteArrays

if TYPE_CHECKING:
    from envs.sim.scenario import Scenario

__all__ = [
    "EGO_RGB",
    "FRAME_SHAPE",
    "TRAFFIC_RGB",
    "EnvRenderer",
    "FrameLayout",
    "FrameState",
    "RoadScene",
    "draw_frame",
    "frame_indices",
    "record_frames",
    "scene_from_record",
]

FRAME_W_PX, FRAME_H_PX = 768, 384  # multiples of 16 (video codecs' macro blocks)
FRAME_SHAPE = (FRAME_H_PX, FRAME_W_PX, 3)
VIEW_BEHIND_M = 30.0
VIEW_AHEAD_M = 100.0
TRACE_WINDOW_S = 20.0
VEHICLE_WIDTH_M = 1.8

EGO_RGB = (0, 150, 255)
TRAFFIC_RGB = (205, 205, 205)
LEAD_RGB = (235, 160, 40)
GRASS_RGB = (58, 96, 52)
ASPHALT_RGB = (64, 64, 68)
MARK_RGB = (235, 235, 235)
PANEL_RGB = (24, 26, 30)
TEXT_RGB = (235, 235, 235)
DIM_RGB = (150, 150, 155)
PHASE_RGB = ((40, 200, 70), (245, 200, 40), (230, 45, 45))  # green, yellow, red
CHECKPOINT_RGB = (250, 220, 90)
THRESHOLD_RGB = (230, 60, 60)


@dataclass(frozen=True)
class FrameLayout:
    """Where things go in a frame (pixels) and the road view's scale."""

    width_px: int = FRAME_W_PX
    height_px: int = FRAME_H_PX
    header_px: int = 26
    road_top_px: int = 26
    road_bottom_px: int = 206
    right_lane_y_px: int = 150  # centre of the right lane (lane 0)
    bar_top_px: int = 214
    bar_bottom_px: int = 234
    strip_top_px: int = 242
    behind_m: float = VIEW_BEHIND_M
    ahead_m: float = VIEW_AHEAD_M

    @property
    def px_per_m(self) -> float:
        return self.width_px / (self.behind_m + self.ahead_m)

    def road_x_px(self, ds_m: float | np.ndarray) -> float | np.ndarray:
        """Pixel column of a point ``ds_m`` metres along the route from the ego's front."""
        return (np.asarray(ds_m) + self.behind_m) * self.px_per_m

    def road_y_px(self, lateral_m: float | np.ndarray) -> float | np.ndarray:
        """Pixel row of a lateral offset (m from the right lane's centre, left positive)."""
        return self.right_lane_y_px - np.asarray(lateral_m) * self.px_per_m

    def route_x_px(self, s_m: float, length_m: float) -> float:
        """Pixel column of route position ``s_m`` on the route bar."""
        margin = 10.0
        return margin + (self.width_px - 2 * margin) * float(np.clip(s_m / length_m, 0.0, 1.0))


@dataclass(frozen=True)
class RoadScene:
    """A trip's fixed facts a frame needs: route arrays, signal timings, sizes, threshold."""

    arrays: RouteArrays
    # (n_jct, 4): green, yellow, red, offset (s) — envs.sim.scenario.Scenario
    signals: np.ndarray
    lane_width_m: float
    vehicle_length_m: float
    wake_threshold_mps2: float
    title: str = ""

    @property
    def n_sections(self) -> int:
        return len(self.arrays.checkpoints_m) - 1

    @classmethod
    def from_scenario(cls, scenario: Scenario, config: EnvConfig, title: str = "") -> RoadScene:
        return cls(
            arrays=scenario.arrays,
            signals=np.asarray(scenario.signals, dtype=np.float64),
            lane_width_m=config.vehicle.lane_width_m,
            vehicle_length_m=config.vehicle.length_m,
            wake_threshold_mps2=config.sleep.threshold_mps2,
            title=title,
        )


@dataclass
class FrameState:
    """The moment a frame shows (SI units)."""

    time_s: float
    position_m: float  # ego front bumper, arc length along the route
    lateral_offset_m: float  # from the right lane's centre, left positive
    speed_mps: float
    level: float
    section: int  # the section being (or last) driven
    #: other vehicles: (n, 2) array of (front position_m, lane)
    vehicles: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    lead_index: int = -1  # row of ``vehicles`` that is the perceived lead (-1: none)
    trace_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    trace_wrist_mps2: np.ndarray = field(default_factory=lambda: np.zeros(0))
    woke: bool = False
    wrist_label: str = "wrist |a| (Kalman estimate)"


_FONT_CACHE: dict[int, ImageFont.ImageFont] = {}


def _font(size: int):
    if size not in _FONT_CACHE:
        try:
            _FONT_CACHE[size] = ImageFont.load_default(size=size)
        except (TypeError, OSError):  # Pillow without FreeType: the bitmap font
            _FONT_CACHE[size] = ImageFont.load_default()
    return _FONT_CACHE[size]


_TEXT_CACHE: dict[tuple[str, int], Image.Image] = {}


def _text(d: ImageDraw.ImageDraw, xy: tuple[float, float], text: str, fill, size: int) -> None:
    """Draw ``text`` at ``xy`` (top left); rendered glyph masks are cached (text repeats from
    frame to frame, and FreeType rendering is most of a frame's cost)."""
    key = (text, size)
    mask = _TEXT_CACHE.get(key)
    if mask is None:
        font = _font(size)
        box = font.getbbox(text)
        mask = Image.new("L", (max(box[2], 1), max(box[3], 1)), 0)
        ImageDraw.Draw(mask).text((0, 0), text, fill=255, font=font)
        if len(_TEXT_CACHE) > 4096:
            _TEXT_CACHE.clear()
        _TEXT_CACHE[key] = mask
    d.bitmap((int(round(xy[0])), int(round(xy[1]))), mask, fill=fill)


def _text_width(text: str, size: int) -> float:
    return _font(size).getlength(text)


def signal_phase(signals: np.ndarray, j: int, t_s: float) -> int:
    """0 green, 1 yellow, 2 red for junction j at time t (s) — :func:`envs.kernel.signal_phase`."""
    return int(K.signal_phase.py_func(j, float(t_s), signals))  # plain Python: no JIT compile


def _segment_at(a: RouteArrays, s_m: float) -> int:
    k = int(np.searchsorted(a.seg_end_m, s_m, side="right"))
    return min(k, len(a.seg_end_m) - 1)


# ============================================================================================
# drawing
# ============================================================================================
def draw_frame(
    scene: RoadScene, state: FrameState, layout: FrameLayout = FrameLayout()
) -> np.ndarray:
    """One frame, ``(H, W, 3)`` uint8."""
    img = Image.new("RGB", (layout.width_px, layout.height_px), PANEL_RGB)
    d = ImageDraw.Draw(img)
    _draw_road(d, scene, state, layout)
    _draw_route_bar(d, scene, state, layout)
    _draw_strip(d, scene, state, layout)
    _draw_header(d, scene, state, layout)
    return np.asarray(img, dtype=np.uint8)


def _draw_header(d: ImageDraw.ImageDraw, scene: RoadScene, st: FrameState, lay: FrameLayout):
    d.rectangle([0, 0, lay.width_px, lay.header_px - 1], fill=PANEL_RGB)
    text = (
        f"t = {st.time_s:7.1f} s    section {min(st.section + 1, scene.n_sections)}"
        f"/{scene.n_sections}    {st.position_m:7.0f} / {scene.arrays.length_m:.0f} m"
    )
    _text(d, (8, 5), text, fill=TEXT_RGB, size=14)
    if scene.title:
        w = _text_width(scene.title, 14)
        _text(d, (lay.width_px - w - 8, 5), scene.title, fill=DIM_RGB, size=14)


def _draw_road(d: ImageDraw.ImageDraw, scene: RoadScene, st: FrameState, lay: FrameLayout):
    a = scene.arrays
    ppm = lay.px_per_m
    lw = scene.lane_width_m
    d.rectangle([0, lay.road_top_px, lay.width_px, lay.road_bottom_px], fill=GRASS_RGB)
    s0 = st.position_m - lay.behind_m
    s1 = st.position_m + lay.ahead_m
    y_right_edge = lay.road_y_px(-0.5 * lw)
    y_mid = lay.road_y_px(0.5 * lw)
    y_left_edge = lay.road_y_px(1.5 * lw)
    dash_period_m, dash_len_m = 9.0, 3.0
    for k in np.flatnonzero((a.seg_end_m > s0) & (a.seg_start_m < s1)):
        x0 = float(lay.road_x_px(max(a.seg_start_m[k], 0.0) - st.position_m))
        x1 = float(lay.road_x_px(min(a.seg_end_m[k], a.length_m) - st.position_m))
        two = a.seg_lanes[k] >= 2
        top = y_left_edge if two else y_mid
        d.rectangle([x0, top, x1, y_right_edge], fill=ASPHALT_RGB)
        d.line([x0, y_right_edge, x1, y_right_edge], fill=MARK_RGB, width=2)
        d.line([x0, top, x1, top], fill=MARK_RGB, width=2)
        if two:  # dashed centre line, dashes fixed to the road
            first = np.ceil(max(a.seg_start_m[k], s0) / dash_period_m) * dash_period_m
            for s in np.arange(first, min(a.seg_end_m[k], s1), dash_period_m):
                xa = float(lay.road_x_px(s - st.position_m))
                d.line([xa, y_mid, xa + dash_len_m * ppm, y_mid], fill=MARK_RGB, width=2)
        side = "left" if a.seg_curvature_1pm[k] > 0 else "right"
        label = f"curve {side}, R {1.0 / max(abs(a.seg_curvature_1pm[k]), 1e-9):.0f} m"
        if abs(a.seg_curvature_1pm[k]) > 1e-4 and _text_width(label, 11) + 8 < x1 - max(x0, 0):
            _text(d, (max(x0, 0) + 4, y_right_edge + 6), label, fill=DIM_RGB, size=11)
    # the route's start and end
    for s_end in (0.0, a.length_m):
        if s0 <= s_end <= s1:
            x = float(lay.road_x_px(s_end - st.position_m))
            d.line([x, lay.road_top_px, x, lay.road_bottom_px], fill=DIM_RGB, width=1)
    # checkpoints
    for i, s in enumerate(a.checkpoints_m):
        if s0 <= s <= s1:
            x = float(lay.road_x_px(s - st.position_m))
            for y in range(lay.road_top_px + 30, lay.road_bottom_px - 10, 8):
                d.line([x, y, x, y + 4], fill=CHECKPOINT_RGB, width=1)
            _text(d, (x + 3, lay.road_top_px + 30), f"CP {i}", fill=CHECKPOINT_RGB, size=11)
    # junctions: stop lines and their controls
    head_y = lay.road_top_px + 14
    for j in np.flatnonzero((a.jct_s_m >= s0) & (a.jct_s_m <= s1)):
        x = float(lay.road_x_px(a.jct_s_m[j] - st.position_m))
        control = CONTROLS[int(a.jct_control[j])]
        k = _segment_at(a, a.jct_s_m[j] - 0.1)
        top = y_left_edge if a.seg_lanes[k] >= 2 else y_mid
        if control == "none":
            d.line([x, top, x, y_right_edge], fill=DIM_RGB, width=1)
            continue
        d.line([x, top, x, y_right_edge], fill=MARK_RGB, width=3)
        if control == "signal":
            phase = signal_phase(scene.signals, int(j), st.time_s)
            d.rectangle([x - 7, head_y - 12, x + 7, head_y + 12], fill=(20, 20, 20))
            d.ellipse([x - 5, head_y - 5, x + 5, head_y + 5], fill=PHASE_RGB[phase])
            d.line([x, head_y + 12, x, top], fill=(20, 20, 20), width=2)
        elif control == "stop":
            d.regular_polygon((x, head_y, 10), 8, rotation=22.5, fill=(200, 30, 30))
            _text(d, (x - 8, head_y - 5), "STOP", fill=(255, 255, 255), size=8)
        else:  # yield
            d.regular_polygon((x, head_y, 10), 3, rotation=180, fill=(255, 255, 255))
            d.regular_polygon((x, head_y, 6), 3, rotation=180, fill=(200, 30, 30))
    # vehicles (front bumper at position_m)
    L, W = scene.vehicle_length_m, VEHICLE_WIDTH_M
    for r, (s, lane) in enumerate(st.vehicles):
        ds = s - st.position_m
        if ds < -lay.behind_m - L or ds > lay.ahead_m + L:
            continue
        colour = LEAD_RGB if r == st.lead_index else TRAFFIC_RGB
        _car(d, lay, ds, lane * lw, L, W, colour)
    _car(d, lay, 0.0, st.lateral_offset_m, L, W, EGO_RGB)


def _car(d, lay: FrameLayout, front_ds_m, lateral_m, length_m, width_m, colour) -> None:
    x1 = float(lay.road_x_px(front_ds_m))
    x0 = float(lay.road_x_px(front_ds_m - length_m))
    yc = float(lay.road_y_px(lateral_m))
    h = 0.5 * width_m * lay.px_per_m
    d.rectangle([x0, yc - h, x1, yc + h], fill=colour)
    d.rectangle([x1 - 0.25 * (x1 - x0), yc - h + 2, x1 - 0.1 * (x1 - x0), yc + h - 2],
                fill=tuple(int(c * 0.55) for c in colour))  # windscreen: shows the heading


def _draw_route_bar(d, scene: RoadScene, st: FrameState, lay: FrameLayout) -> None:
    a = scene.arrays
    y0, y1 = lay.bar_top_px, lay.bar_bottom_px
    ym = 0.5 * (y0 + y1)
    xa, xb = lay.route_x_px(0.0, a.length_m), lay.route_x_px(a.length_m, a.length_m)
    d.line([xa, ym, xb, ym], fill=DIM_RGB, width=3)
    xe = lay.route_x_px(st.position_m, a.length_m)
    d.line([xa, ym, xe, ym], fill=EGO_RGB, width=3)
    for s in a.checkpoints_m:
        x = lay.route_x_px(s, a.length_m)
        d.line([x, y0 + 3, x, y1 - 3], fill=CHECKPOINT_RGB, width=1)
    for s, c in zip(a.jct_s_m, a.jct_control, strict=True):
        if CONTROLS[int(c)] != "none":
            x = lay.route_x_px(s, a.length_m)
            d.ellipse([x - 2, ym - 2, x + 2, ym + 2], fill=MARK_RGB)
    d.ellipse([xe - 5, ym - 5, xe + 5, ym + 5], fill=EGO_RGB)


def _draw_strip(d, scene: RoadScene, st: FrameState, lay: FrameLayout) -> None:
    top = lay.strip_top_px
    a = scene.arrays
    limit = float(a.seg_limit_mps[_segment_at(a, st.position_m)])
    _text(d, (12, top + 4), f"{st.speed_mps * 3.6:5.1f} km/h", fill=TEXT_RGB, size=26)
    _text(d, (14, top + 38), f"limit {limit * 3.6:.0f} km/h", fill=DIM_RGB, size=13)
    # speed bar against the limit
    bx0, bx1, by = 14, 214, top + 60
    d.rectangle([bx0, by, bx1, by + 8], fill=(50, 52, 58))
    vmax = max(limit * 1.25, 1.0)
    d.rectangle([bx0, by, bx0 + (bx1 - bx0) * min(st.speed_mps / vmax, 1.0), by + 8],
                fill=EGO_RGB)
    xl = bx0 + (bx1 - bx0) * limit / vmax
    d.line([xl, by - 3, xl, by + 11], fill=TEXT_RGB, width=2)
    # level gauge 0..10
    _text(d, (14, top + 78), f"level {st.level:4.1f}", fill=TEXT_RGB, size=15)
    gy = top + 100
    for i in range(11):
        x = bx0 + i * 18
        fill = (230, 140, 40) if i <= st.level + 1e-9 else (50, 52, 58)
        d.rectangle([x, gy, x + 14, gy + 12], fill=fill)
    _text(d, (14, gy + 16), "0 gentle  ...  10 aggressive", fill=DIM_RGB, size=10)
    _draw_trace(d, scene, st, lay, x0=250, x1=lay.width_px - 12, y0=top + 18,
                y1=lay.height_px - 16)


def _draw_trace(d, scene: RoadScene, st: FrameState, lay, x0, x1, y0, y1) -> None:
    thr = scene.wake_threshold_mps2
    state = "AWAKE" if st.woke else "asleep"
    _text(d, (x0, y0 - 16), f"{st.wrist_label} vs wake threshold {thr:.2f} m/s^2",
           fill=DIM_RGB, size=11)
    sw = _text_width(state, 13)
    _text(d, (x1 - sw, y0 - 17), state, fill=THRESHOLD_RGB if st.woke else (120, 200, 130),
           size=13)
    d.rectangle([x0, y0, x1, y1], fill=(34, 36, 42))
    t, w = st.trace_time_s, st.trace_wrist_mps2
    keep = t >= st.time_s - TRACE_WINDOW_S
    t, w = t[keep], w[keep]
    y_max = max(1.5 * thr, float(w.max()) * 1.1 if w.size else 0.0, 1e-6)

    def y_px(v):
        return y1 - (y1 - y0) * np.clip(np.asarray(v) / y_max, 0.0, 1.0)

    yt = float(y_px(thr))
    for x in range(x0, x1, 10):
        d.line([x, yt, min(x + 5, x1), yt], fill=THRESHOLD_RGB, width=1)
    _text(d, (x0 + 3, y0 + 2), f"{y_max:.2f}", fill=DIM_RGB, size=9)
    _text(d, (x0 + 3, y1 - 12), f"-{TRACE_WINDOW_S:.0f} s", fill=DIM_RGB, size=9)
    if t.size >= 2:
        step = max(1, t.size // (x1 - x0))  # at most one point per pixel column
        tt, ww = t[::step], w[::step]
        xs = x1 - (x1 - x0) * (st.time_s - tt) / TRACE_WINDOW_S
        ys = y_px(ww)
        d.line(list(zip(xs.tolist(), ys.tolist(), strict=True)), fill=(120, 190, 255), width=1)


# ============================================================================================
# frames from the env
# ============================================================================================
class EnvRenderer:
    """Draws the env's state; keeps the last :data:`TRACE_WINDOW_S` of the wrist signal."""

    def __init__(self, config: EnvConfig) -> None:
        self.config = config
        self.layout = FrameLayout()
        self.scene: RoadScene | None = None
        self._scenario = None
        self._trace_t: list[np.ndarray] = []
        self._trace_w: list[np.ndarray] = []
        self._level = 0.0
        self._section = 0
        self._woke = False
        self._window = None  # matplotlib (figure, image) for render_mode="human"

    def _set_scene(self, scenario: Scenario) -> None:
        title = f"seed {scenario.trip_seed}"
        if self.config.traffic.setting_index is not None:
            title = f"setting {self.config.traffic.setting_index} · " + title
        self.scene = RoadScene.from_scenario(scenario, self.config, title)
        self._scenario = scenario

    def reset(self, scenario: Scenario) -> None:
        self._set_scene(scenario)
        self._trace_t, self._trace_w = [], []
        self._level, self._section, self._woke = 0.0, 0, False

    def observe(self, ticks, level: float, section: int, woke: bool) -> None:
        """Record a driven section's ticks (``envs.schema.SectionTicks``)."""
        name = "wrist_true_mps2" if self.config.sleep.signal == "true" else "wrist_sensed_mps2"
        self._trace_t.append(np.asarray(ticks["time_s"]))
        self._trace_w.append(np.asarray(ticks[name]))
        t_end = float(self._trace_t[-1][-1]) if len(self._trace_t[-1]) else 0.0
        while len(self._trace_t) > 1 and self._trace_t[0].size and (
            self._trace_t[0][-1] < t_end - TRACE_WINDOW_S
        ):
            self._trace_t.pop(0)
            self._trace_w.pop(0)
        self._level, self._section, self._woke = float(level), int(section), bool(woke)

    def state(self, backend) -> FrameState:
        """The frame state now: ego and traffic from the backend's ``state`` (ego and vehicle
        tables, as :class:`envs.sim.numba_backend.NumbaBackend` keeps them)."""
        if self.scene is None:
            raise RuntimeError("render() before reset(): nothing to draw yet")
        st = getattr(backend, "state", None)
        if st is None or not hasattr(st, "ego") or not hasattr(st, "veh"):
            raise NotImplementedError(
                f"render: backend {type(backend).__name__} exposes no ego/vehicle state "
                "(envs.sim.backend.BackendState); frames are drawn for the built-in "
                "NumbaBackend"
            )
        ego, veh = st.ego, st.veh
        others = veh[1:][veh[1:, K.V_ACTIVE] > 0.5]
        vehicles = others[:, [K.V_S, K.V_LANE]] if len(others) else np.zeros((0, 2))
        return FrameState(
            time_s=float(ego[K.E_T]),
            position_m=float(ego[K.E_S]),
            lateral_offset_m=float(ego[K.E_Y]),
            speed_mps=float(ego[K.E_V]),
            level=self._level,
            section=self._section,
            vehicles=vehicles,
            trace_time_s=np.concatenate(self._trace_t) if self._trace_t else np.zeros(0),
            trace_wrist_mps2=np.concatenate(self._trace_w) if self._trace_w else np.zeros(0),
            woke=self._woke,
            wrist_label=_wrist_label(self.config.sleep.signal),
        )

    def frame(self, backend, scenario: Scenario) -> np.ndarray:
        """The frame of the backend's state on ``scenario``'s road (a restored snapshot's
        trip is drawn on its own road)."""
        if scenario is not self._scenario:
            self._set_scene(scenario)
        return draw_frame(self.scene, self.state(backend), self.layout)

    def show(self, frame: np.ndarray, fps: float) -> None:
        """Show a frame in a matplotlib window (render_mode="human"); headless backends
        (Agg, …) draw it off-screen and do not block."""
        import matplotlib
        import matplotlib.pyplot as plt

        if self._window is None or not plt.fignum_exists(self._window[0].number):
            fig, ax = plt.subplots(figsize=(frame.shape[1] / 100, frame.shape[0] / 100), dpi=100)
            fig.subplots_adjust(0, 0, 1, 1)
            ax.set_axis_off()
            self._window = (fig, ax.imshow(frame))
        fig, image = self._window
        image.set_data(frame)
        if matplotlib.get_backend().lower() in _HEADLESS_BACKENDS:
            fig.canvas.draw()
        else:
            plt.pause(1.0 / fps)

    def close(self) -> None:
        if self._window is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window[0])
            self._window = None


_HEADLESS_BACKENDS = {"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"}


def _wrist_label(signal: str) -> str:
    return "wrist |a| (true)" if signal == "true" else "wrist |a| (Kalman estimate)"


# ============================================================================================
# frames from a saved trip record
# ============================================================================================
def scene_from_record(record, title: str = "") -> RoadScene:
    """The road scene of a saved trip, rebuilt from its config and trip seed (the scenario
    is drawn from them, :func:`envs.sim.scenario.build_scenario`); refuses a record whose
    route does not match (saved by a different model version)."""
    from envs.settings import apply_setting
    from envs.sim.scenario import build_scenario

    meta = record.meta
    for key in ("config", "trip_seed"):
        if key not in meta:
            raise ValueError(f"trip record meta has no {key!r}: cannot rebuild its road")
    cfg = apply_setting(EnvConfig.model_validate(meta["config"]))
    scenario = build_scenario(cfg, int(meta["trip_seed"]))
    want = meta.get("route_length_m")
    if want is not None and abs(float(want) - scenario.route.length_m) > 1e-6:
        raise ValueError(
            f"trip record route_length_m = {want}: its config rebuilds a "
            f"{scenario.route.length_m:.1f} m route (recorded by another version?)"
        )
    return RoadScene.from_scenario(scenario, cfg, title)


def frame_indices(time_s: np.ndarray, fps: float, speedup: float) -> np.ndarray:
    """Tick indices of a video's frames: one frame every ``speedup / fps`` seconds of trip
    time from the first tick (``fps`` frames per video second, trip time ``speedup`` × faster
    than real time); each frame shows the last tick at or before its time."""
    if fps <= 0 or speedup <= 0:
        raise ValueError(f"fps = {fps}, speedup = {speedup}: both must be > 0")
    t = np.asarray(time_s, dtype=np.float64)
    if t.size == 0:
        return np.zeros(0, dtype=np.int64)
    step_s = speedup / fps
    n = int(np.floor((t[-1] - t[0]) / step_s + 1e-9)) + 1
    times = t[0] + step_s * np.arange(n)
    return np.clip(np.searchsorted(t, times + 1e-9, side="right") - 1, 0, t.size - 1)


def record_frames(
    record, fps: float = 10.0, speedup: float = 10.0, title: str = ""
) -> tuple[int, Iterator[np.ndarray]]:
    """(number of frames, frame iterator) of a saved trip from its per-tick arrays."""
    ticks = record.ticks
    if not ticks:
        raise ValueError("trip record has no per-tick arrays (saved without record_ticks=True)")
    scene = scene_from_record(record, title)
    idx = frame_indices(ticks["time_s"], fps, speedup)
    cfg = record.meta["config"]
    signal = cfg.get("sleep", {}).get("signal", "true")
    wrist = ticks["wrist_true_mps2"] if signal == "true" else ticks["wrist_sensed_mps2"]
    t = ticks["time_s"]
    L = scene.vehicle_length_m
    layout = FrameLayout()

    def frames() -> Iterator[np.ndarray]:
        for i in idx:
            gap = float(ticks["lead_gap_m"][i])
            lane = float(ticks["lane"][i])
            vehicles = np.zeros((0, 2))
            if np.isfinite(gap):
                vehicles = np.array([[ticks["position_m"][i] + gap + L, lane]])
            lo = int(np.searchsorted(t, t[i] - TRACE_WINDOW_S))
            section = int(ticks["section"][i])
            yield draw_frame(
                scene,
                FrameState(
                    time_s=float(t[i]),
                    position_m=float(ticks["position_m"][i]),
                    lateral_offset_m=float(ticks["lateral_offset_m"][i]),
                    speed_mps=float(ticks["speed_mps"][i]),
                    level=float(ticks["level"][i]),
                    section=section,
                    vehicles=vehicles,
                    lead_index=0 if len(vehicles) else -1,
                    trace_time_s=t[lo : i + 1],
                    trace_wrist_mps2=wrist[lo : i + 1],
                    woke=_woke_in_section(record, section, float(t[i])),
                    wrist_label=_wrist_label(signal),
                ),
                layout,
            )

    return len(idx), frames()


def _woke_in_section(record, section: int, t_s: float) -> bool:
    """The infant woke in this section and the time is past the wake-up."""
    rows = record.sections
    hit = rows.index[rows["section"] == section]
    if len(hit) == 0:
        return False
    wake = float(rows.loc[hit[0], "wake_time_s"])
    return bool(np.isfinite(wake) and t_s >= wake)
