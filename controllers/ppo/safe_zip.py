"""A PPO model's weights in a zip that loads without un-pickling anything (issue 14).

stable-baselines3's ``PPO.save`` / ``PPO.load`` keep the model's Python objects (spaces,
policy class, schedules, buffers) cloudpickled inside the zip's ``data`` entry, so loading a
crafted model folder runs its code. This module writes and reads a zip that holds only:

* ``data`` — plain JSON: the zip format and the counters a resumed run needs
  (``num_timesteps``, ``n_updates``, ``episode_num``, the last episodes' returns and lengths);
* ``policy.pth`` — the policy's ``state_dict`` (tensors);
* ``policy.optimizer.pth`` — the Adam optimiser's ``state_dict`` (tensors and numbers).

The ``.pth`` entries are read with ``torch.load(..., weights_only=True)``, which refuses
anything but tensors and plain containers. The network itself is never read from the file:
the caller rebuilds it from the run's validated :class:`controllers.ppo.config.TrainConfig`
and loads these tensors into it. A zip whose ``data`` holds serialized objects (sb3's
``":serialized:"`` entries), whose entries are not these, or whose ``.pth`` entries hold
anything but tensors is refused with :class:`UnsafeModelError` naming the file.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections import deque
from pathlib import Path
from typing import Any

import torch
from stable_baselines3 import PPO

from envs.io import atomic_path

ZIP_FORMAT = "sleepcruise-ppo-zip/1"
DATA = "data"
POLICY = "policy.pth"
OPTIMIZER = "policy.optimizer.pth"
ENTRIES = frozenset({DATA, POLICY, OPTIMIZER})
#: the marker stable-baselines3 puts on a cloudpickled object in its ``data`` entry
SB3_SERIALIZED = ":serialized:"
_MAX_DATA_BYTES = 10_000_000


class UnsafeModelError(ValueError):
    """A model file that cannot be loaded without un-pickling (or is not a model zip)."""


def _tensor_bytes(obj: Any) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def model_data(model: PPO) -> dict[str, Any]:
    """The JSON counters of ``model`` that a resumed run continues."""
    episodes = [{"r": float(e["r"]), "l": int(e["l"]), "t": float(e.get("t", 0.0))}
                for e in (model.ep_info_buffer or ())]
    return {
        "format": ZIP_FORMAT,
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(model._n_updates),
        "episode_num": int(model._episode_num),
        "ep_info_buffer": episodes,
    }


def write_model_zip(model: PPO, path: str | Path) -> None:
    """Write ``model``'s weights, optimiser state and counters to ``path`` (atomic)."""
    params = model.get_parameters()
    with atomic_path(Path(path)) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr(DATA, json.dumps(model_data(model), indent=2))
        z.writestr(POLICY, _tensor_bytes(params["policy"]))
        z.writestr(OPTIMIZER, _tensor_bytes(params["policy.optimizer"]))


def _find_serialized(obj: Any, where: str = "") -> str | None:
    """The path of the first sb3 serialized (pickled) object inside ``obj``, or None."""
    if isinstance(obj, dict):
        if SB3_SERIALIZED in obj:
            return where or "(top level)"
        for key, value in obj.items():
            found = _find_serialized(value, f"{where}.{key}" if where else str(key))
            if found is not None:
                return found
    elif isinstance(obj, list):
        for i, value in enumerate(obj):
            found = _find_serialized(value, f"{where}[{i}]")
            if found is not None:
                return found
    return None


def _refuse(path: Path, why: str) -> UnsafeModelError:
    return UnsafeModelError(f"model file {str(path)!r}: {why}; refusing to load it")


def read_data(path: str | Path, z: zipfile.ZipFile) -> dict[str, Any]:
    """The zip's ``data`` entry as JSON, refused if it holds serialized objects."""
    p = Path(path)
    info = z.getinfo(DATA)
    if info.file_size > _MAX_DATA_BYTES:
        raise _refuse(p, f"its {DATA!r} entry is {info.file_size} bytes (at most "
                         f"{_MAX_DATA_BYTES})")
    try:
        data = json.loads(z.read(DATA).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise _refuse(p, f"its {DATA!r} entry is not JSON ({err})") from None
    found = _find_serialized(data)
    if found is not None:
        raise _refuse(p, f"its {DATA!r} entry holds a serialized (pickled) Python object at "
                         f"{found!r}; un-pickling it could run arbitrary code (a stable-"
                         "baselines3 zip, e.g. a model written by sleepcruise before format "
                         "sleepcruise-ppo/2: convert a model you trust with "
                         "controllers.ppo.persistence.convert_legacy_model)")
    if not isinstance(data, dict) or data.get("format") != ZIP_FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise _refuse(p, f"its {DATA!r} entry has format {got!r}, expected {ZIP_FORMAT!r}")
    return data


def read_tensors(path: str | Path, z: zipfile.ZipFile, name: str,
                 device: str | torch.device = "cpu") -> Any:
    """Entry ``name`` (a state dict) read with ``torch.load(weights_only=True)``."""
    try:
        raw = z.read(name)
    except KeyError:
        raise _refuse(Path(path), f"it has no {name!r} entry") from None
    try:
        return torch.load(io.BytesIO(raw), map_location=device, weights_only=True)
    except Exception as err:  # UnpicklingError, RuntimeError, EOFError, … : all refused
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise _refuse(Path(path), f"its {name!r} entry is not plain tensors "
                                  f"(torch.load weights_only: {first[:300]})") from None


def open_model_zip(path: str | Path) -> zipfile.ZipFile:
    """The zip at ``path``; refused if it is not one or holds entries other than
    :data:`ENTRIES` (the caller closes it)."""
    p = Path(path)
    try:
        z = zipfile.ZipFile(p)
    except (zipfile.BadZipFile, OSError) as err:
        raise _refuse(p, f"not a readable zip file ({err})") from None
    names = set(z.namelist())
    if DATA not in names:
        z.close()
        raise _refuse(p, f"it has no {DATA!r} entry")
    if names - ENTRIES:
        try:  # an sb3 zip: say so by what its data entry holds
            read_data(p, z)
        finally:
            z.close()
        raise _refuse(p, f"unexpected entries {sorted(names - ENTRIES)} (allowed "
                         f"{sorted(ENTRIES)})")
    return z


def read_model_zip(path: str | Path, device: str | torch.device = "cpu",
                   optimizer: bool = True) -> tuple[dict[str, Any], dict[str, Any]]:
    """(``data`` JSON, ``{"policy": state_dict[, "policy.optimizer": state_dict]}``) of the
    zip at ``path``; nothing is un-pickled. Raises :class:`UnsafeModelError` naming the file."""
    with open_model_zip(path) as z:
        data = read_data(path, z)
        params = {"policy": read_tensors(path, z, POLICY, device)}
        if optimizer:
            params["policy.optimizer"] = read_tensors(path, z, OPTIMIZER, device)
    if not isinstance(params["policy"], dict) or not all(
            isinstance(v, torch.Tensor) for v in params["policy"].values()):
        raise _refuse(Path(path), f"its {POLICY!r} entry is not a state dict of tensors")
    return data, params


def load_into(model: PPO, path: str | Path, params: dict[str, Any],
              data: dict[str, Any] | None = None) -> PPO:
    """Load ``params`` (from :func:`read_model_zip`) into the freshly built ``model`` and, with
    ``data``, restore its counters. A state dict that does not fit the network (another
    architecture) raises ValueError naming the file and the first mismatches."""
    try:
        model.set_parameters(params, exact_match="policy.optimizer" in params,
                             device=model.device)
    except (RuntimeError, ValueError, KeyError) as err:
        msg = str(err).strip().splitlines()
        raise ValueError(f"model file {str(path)!r}: its weights do not fit the network "
                         f"rebuilt from its config: {' '.join(msg[:3])[:600]}") from None
    if data is not None:
        model.num_timesteps = int(data.get("num_timesteps", 0))
        model._n_updates = int(data.get("n_updates", 0))
        model._episode_num = int(data.get("episode_num", 0))
        buf = deque(maxlen=model._stats_window_size)
        buf.extend({"r": float(e["r"]), "l": int(e["l"]), "t": float(e.get("t", 0.0))}
                   for e in data.get("ep_info_buffer", []))
        model.ep_info_buffer = buf
        model.ep_success_buffer = deque(maxlen=model._stats_window_size)
    return model
