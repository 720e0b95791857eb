"""Population checkpoints: everything a killed population needs to go on exactly as if it
had never stopped.

``<out>/checkpoints/pop_<k>.pt`` holds the tensors (stacked parameters, Adam's moments, each
member's torch generator, the members' last observations), read back with
``torch.load(weights_only=True)`` and a size cap; ``pop_<k>.json`` (written last: a checkpoint
counts once it exists) holds the counters, each member's numpy generator, trip-draw states
and, per env, the trip in flight: its trip seed, setting and the actions applied so far.

Why replay rather than pickle the simulation: an env's state (the kernel's arrays, the
scenario, a low-level MPC) is large and would have to be un-pickled on load. The world is
deterministic given the trip and the actions, so a resume rebuilds each trip in flight by
resetting to it and re-applying its actions (at most one route's sections), then checks that
the replay reproduces the stored observation exactly.
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnv

from controllers.ppo.persistence import complete_checkpoints
from controllers.ppo.safe_zip import MAX_JSON_BYTES, read_json_file, read_regular_file
from envs.io import atomic_write_bytes, atomic_write_text

CHECKPOINT_DIR = "checkpoints"
_CKPT_RE = re.compile(r"^pop_(\d{6,})\.pt$")
#: the tensors of a population checkpoint are refused past this many bytes
MAX_CHECKPOINT_BYTES = 8 * 2**30


def _paths(out: Path, iteration: int) -> tuple[Path, Path]:
    base = out / CHECKPOINT_DIR / f"pop_{iteration:06d}"
    return base.with_suffix(".pt"), base.with_suffix(".json")


def checkpoints(out: str | Path) -> list[tuple[int, Path]]:
    """Complete population checkpoints in ``out``: (iterations done, tensor file), oldest
    first."""
    return complete_checkpoints(Path(out) / CHECKPOINT_DIR, _CKPT_RE)


def latest(out: str | Path) -> Path | None:
    """The newest complete checkpoint's tensor file, or None."""
    found = checkpoints(out)
    return found[-1][1] if found else None


def save(out: Path, iteration: int, tensors: dict[str, torch.Tensor], side: dict[str, Any],
         keep: int) -> Path:
    """Write checkpoint ``iteration`` (tensors first, the JSON last; both atomic) and keep the
    newest ``keep``."""
    pt, js = _paths(out, iteration)
    pt.parent.mkdir(parents=True, exist_ok=True)
    js.unlink(missing_ok=True)
    buf = io.BytesIO()
    torch.save(tensors, buf)
    atomic_write_bytes(pt, buf.getvalue())
    atomic_write_text(js, json.dumps(side))
    for _, old in checkpoints(out)[:-keep]:
        old.with_suffix(".json").unlink(missing_ok=True)
        old.unlink(missing_ok=True)
    return pt


def read_json(path: Path, kind: str) -> Any:
    """A JSON file read as a regular file with a size cap."""
    return read_json_file(path, kind, MAX_JSON_BYTES)


def load(pt: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(tensors, side JSON) of the checkpoint whose tensor file is ``pt``; tensors only
    (``weights_only``), a regular file within :data:`MAX_CHECKPOINT_BYTES`."""
    raw = read_regular_file(pt, "population checkpoint", MAX_CHECKPOINT_BYTES)
    tensors = torch.load(io.BytesIO(raw), weights_only=True)
    side = read_json(pt.with_suffix(".json"), "population checkpoint side file")
    if not isinstance(tensors, dict) or not isinstance(side, dict) or "members" not in side:
        raise ValueError(f"population checkpoint {str(pt)!r}: not a checkpoint this trainer "
                         "wrote")
    return tensors, side


def numpy_state_to_json(state: tuple) -> list[Any]:
    """A ``RandomState.get_state()`` tuple as JSON types."""
    name, keys, pos, has_gauss, cached = state
    return [name, [int(k) for k in keys], int(pos), int(has_gauss), float(cached)]


def numpy_state_from_json(state: list[Any]) -> tuple:
    """The inverse of :func:`numpy_state_to_json`."""
    name, keys, pos, has_gauss, cached = state
    return (str(name), np.array(keys, dtype=np.uint32), int(pos), int(has_gauss), float(cached))


def replay_trips(env: VecEnv, trips: list[dict[str, Any]],
                 trip_draws: list[dict[str, Any]]) -> np.ndarray:
    """Rebuild each env's trip in flight (reset to its trip, re-apply its actions), then
    restore each env's trip-draw generator; returns the envs' observations (n_envs, K, F)."""
    if len(trips) != env.num_envs or len(trip_draws) != env.num_envs:
        raise ValueError(f"checkpoint: {len(trips)} trips in flight for {env.num_envs} envs")
    obs = []
    for i, trip in enumerate(trips):
        sub = env.envs[i]  # type: ignore[attr-defined]
        options: dict[str, Any] = {"trip_seed": int(trip["trip_seed"])}
        if trip.get("setting") is not None:
            options["setting"] = int(trip["setting"])
        o, _ = sub.reset(options=options)
        for action in trip["actions"]:
            o, _, terminated, truncated, _ = sub.step(np.asarray(action, dtype=np.float32))
            if terminated or truncated:
                raise ValueError("checkpoint: a trip in flight ended during its replay")
        obs.append(o)
    env._reset_seeds()  # type: ignore[attr-defined]
    for i, state in enumerate(trip_draws):
        env.env_method("set_rng_state", state, indices=[i])
    return np.stack(obs)
