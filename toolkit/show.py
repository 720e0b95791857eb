"""``sleepcruise show``: a video of a recorded trip, drawn from its saved trip record.

The runner keeps per-tick trip records (``records/<config id>/<key>.*``, :mod:`toolkit.runner`)
for the first ``keep_records`` seeds of each controller and setting. A trip is named as the
results table names it: ``CONTROLLER/SETTING/SEED`` (``actn:8/3/0``, ``LSTM/none/1``; the
controller is its label or its spec; a part may be ``*``), or by a record's file stem. Frames
are drawn by :func:`envs.gym.render.record_frames` (one per ``speedup / fps`` seconds of trip time)
and written by ffmpeg (imageio-ffmpeg's bundled binary) as ``.mp4`` (H.264) or ``.gif``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from controllers.registry import split_label
from envs.gym.record import TripRecord

VIDEO_SUFFIXES = (".mp4", ".gif")


@dataclass(frozen=True)
class SavedTrip:
    """A saved trip record: its file stem and the keys the results table shows."""

    stem: Path
    controller: str  # the full controller string (LABEL=SPEC or SPEC)
    setting: int | None
    seed: int

    @property
    def label(self) -> str:
        return split_label(self.controller)[0]

    @property
    def name(self) -> str:
        setting = "none" if self.setting is None else self.setting
        return f"{self.label}/{setting}/{self.seed}"


def saved_trips(results_dir: str | Path) -> list[SavedTrip]:
    """Every complete trip record under ``results_dir`` (its ``records/`` folder if present)."""
    root = Path(results_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"RESULTS_DIR = {str(root)!r}: no such folder")
    base = root / "records" if (root / "records").is_dir() else root
    trips = []
    for meta_path in sorted(base.rglob("*.meta.json")):
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        stem = meta_path.with_name(meta_path.name[: -len(".meta.json")])
        trips.append(
            SavedTrip(
                stem=stem,
                controller=str(meta.get("controller", "?")),
                setting=meta.get("setting_index"),
                seed=int(meta.get("trip_seed", -1)),
            )
        )
    return trips


def _matches(trip: SavedTrip, controller: str, setting: str, seed: str) -> bool:
    spec = split_label(trip.controller)[1]
    if controller != "*" and controller not in (trip.label, spec, trip.controller):
        return False
    if setting != "*" and setting != ("none" if trip.setting is None else str(trip.setting)):
        return False
    return seed == "*" or seed == str(trip.seed)


def find_trip(results_dir: str | Path, trip: str) -> SavedTrip:
    """The one saved trip ``trip`` names (``CONTROLLER/SETTING/SEED``, ``CONTROLLER`` alone,
    or a record's file stem); none or several is refused with the candidates listed."""
    trips = saved_trips(results_dir)
    if not trips:
        raise ValueError(
            f"no trip records under {results_dir}: `sleepcruise evaluate` saves them for the "
            "first --keep-records seeds"
        )
    hits = [t for t in trips if t.stem.name == trip]
    if not hits:
        controller, setting, seed = trip, "*", "*"
        parts = trip.rsplit("/", 2)
        if (
            len(parts) == 3
            and (parts[1] in ("*", "none") or parts[1].isdigit())
            and (parts[2] == "*" or parts[2].isdigit())
        ):
            controller, setting, seed = parts
        hits = [t for t in trips if _matches(t, controller, setting, seed)]
    if len(hits) == 1:
        return hits[0]
    shown = "\n  ".join(t.name for t in (hits or trips)[:20])
    more = "" if len(hits or trips) <= 20 else f"\n  … ({len(hits or trips) - 20} more)"
    what = "matches several trips" if hits else "matches no saved trip"
    raise ValueError(
        f"--trip {trip!r} {what}; name one as CONTROLLER/SETTING/SEED:\n  {shown}{more}"
    )


def write_video(
    record: TripRecord, out: str | Path, fps: float = 10.0, speedup: float = 10.0,
    title: str = "",
) -> int:
    """Write ``record``'s video to ``out`` (.mp4 or .gif); returns the number of frames."""
    import imageio_ffmpeg
    import numpy as np

    from envs.gym.render import FRAME_SHAPE, record_frames

    out = Path(out)
    if out.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(f"--out {str(out)!r}: allowed suffixes {', '.join(VIDEO_SUFFIXES)}")
    n, frames = record_frames(record, fps=fps, speedup=speedup, title=title)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.partial{out.suffix}")
    h, w = FRAME_SHAPE[:2]
    gif = out.suffix.lower() == ".gif"
    scale = 2 if gif else 1  # a GIF at half size: a quarter of the bytes
    h, w = h // scale, w // scale
    if gif:
        opts = {"codec": "gif", "pix_fmt_out": "rgb8", "quality": None}
    else:
        opts = {"codec": "libx264", "pix_fmt_out": "yuv420p", "quality": 7}
    writer = imageio_ffmpeg.write_frames(
        str(tmp), (w, h), fps=fps, macro_block_size=16, ffmpeg_log_level="error",
        output_params=["-f", "gif"] if gif else ["-f", "mp4", "-preset", "veryfast"], **opts,
    )
    writer.send(None)  # start ffmpeg
    try:
        for frame in frames:
            writer.send(np.ascontiguousarray(frame[::scale, ::scale]))
    finally:
        writer.close()
    tmp.replace(out)  # a finished video only: an interrupted write leaves no half file
    return n


def show(
    results_dir: str | Path, trip: str, out: str | Path, fps: float = 10.0, speedup: float = 10.0
) -> tuple[SavedTrip, int]:
    """Find a saved trip and write its video; returns (the trip, frames written)."""
    saved = find_trip(results_dir, trip)
    record = TripRecord.load(saved.stem)
    return saved, write_video(record, out, fps=fps, speedup=speedup, title=saved.name)
