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

Hostile files cannot exhaust memory: the zip and every entry are size-capped from the largest
network a :class:`~controllers.ppo.config.TrainConfig` allows (:func:`entry_caps`: the largest
parameter count P × 4 bytes (float32) for ``policy.pth``, 2 × P × 4 bytes for the optimiser's
two Adam moments, plus :data:`SERIALIZATION_MARGIN_BYTES` each); an entry's declared size is
checked before it is read and its actual size while it is streamed (the read stops at the cap).
At most :data:`MAX_ENTRIES` entries, only stored or deflated ones; a ``.pth`` entry must be a
torch zip whose records are stored and fit in it; a corrupt archive (bad CRC, truncated) is
refused. Model files must be regular files (no symbolic links, FIFOs, devices), read with a cap.
"""

from __future__ import annotations

import functools
import io
import json
import os
import stat
import zipfile
import zlib
from collections import deque
from pathlib import Path
from typing import IO, Any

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
#: cap of the ``data`` entry (JSON counters and at most 100 episodes: a few kB in practice)
MAX_DATA_BYTES = 1024 * 1024
#: what torch's serialization adds to the raw tensor bytes of a ``.pth`` entry (its pickle,
#: the records' headers and 64-byte alignment: < 100 kB for the largest network)
SERIALIZATION_MARGIN_BYTES = 1024 * 1024
#: entries a model zip may hold (its 3; a stable-baselines3 zip has 6, refused by name)
MAX_ENTRIES = 8
#: records a ``.pth`` entry (a torch zip) may hold (the largest network's state dict: ~250)
MAX_TENSOR_RECORDS = 4096
#: cap of a model's JSON side files (``model.json``, ``train.json``, a checkpoint's ``.json``;
#: 13 kB for the shipped agents)
MAX_JSON_BYTES = 4 * 1024 * 1024
#: the largest parameter count of a network (None: :func:`largest_parameter_count`); tests
#: lower it to build bombs at small scale
MAX_PARAMETERS: int | None = None
_CHUNK_BYTES = 1024 * 1024
_FLOAT32_BYTES = 4


class UnsafeModelError(ValueError):
    """A model file that cannot be loaded without un-pickling (or is not a model zip)."""


@functools.lru_cache(maxsize=1)
def largest_parameter_count() -> int:
    """The most float32 values a policy's state dict holds for any config
    :class:`~controllers.ppo.config.TrainConfig` allows: the largest extractor (over the
    policies, at the largest ``history_length`` EnvConfig allows) twice (actor and critic
    extractors not shared), the discrete action head (11 levels, larger than the Gaussian's)
    and the value head. Built from the extractors themselves, so it follows the networks."""
    import gymnasium as gym
    from annotated_types import Le
    from torch import nn

    from controllers.ppo.extractors import EXTRACTORS
    from envs.config import EnvConfig
    from envs.gym.record import STATE_FIELDS
    from envs.vehicle.profiles import LEVEL_MAX

    k_max = next(m.le for m in EnvConfig.model_fields["history_length"].metadata
                 if isinstance(m, Le))
    space = gym.spaces.Box(0.0, 1.0, shape=(int(k_max), len(STATE_FIELDS)))

    def count(module: nn.Module) -> int:
        return sum(t.numel() for t in module.state_dict().values())

    extractors = [cls(space) for cls in EXTRACTORS.values()]
    extractor = max(count(e) for e in extractors)
    features = max(e.features_dim for e in extractors)
    action_head = count(nn.Linear(features, int(LEVEL_MAX) + 1))
    value_head = count(nn.Linear(features, 1))
    return 2 * extractor + action_head + value_head


def entry_caps() -> dict[str, int]:
    """Uncompressed-size cap of each entry (bytes): ``policy.pth`` P × 4 B + margin, the
    optimiser 2 × P × 4 B + margin (Adam's two moments), ``data`` :data:`MAX_DATA_BYTES`;
    P = :data:`MAX_PARAMETERS` or :func:`largest_parameter_count`."""
    params = MAX_PARAMETERS if MAX_PARAMETERS is not None else largest_parameter_count()
    return {DATA: MAX_DATA_BYTES,
            POLICY: params * _FLOAT32_BYTES + SERIALIZATION_MARGIN_BYTES,
            OPTIMIZER: 2 * params * _FLOAT32_BYTES + SERIALIZATION_MARGIN_BYTES}


def max_zip_bytes() -> int:
    """Cap of a whole model zip on disk: its entries' caps plus room for the zip's headers
    (deflate never grows tensor data by more than a few bytes per 16 kB block)."""
    return sum(entry_caps().values()) + SERIALIZATION_MARGIN_BYTES


def _regular_fd(path: Path, kind: str, max_bytes: int) -> int:
    """An open read-only descriptor of the regular file ``path`` of at most ``max_bytes``;
    a symbolic link, FIFO, device, socket or a larger file is refused without opening it."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{kind} {str(path)!r} does not exist") from None
    except OSError as err:
        raise _refuse(path, f"cannot be read ({err.strerror})") from None
    if stat.S_ISLNK(st.st_mode):
        raise _refuse(path, f"the {kind} is a symbolic link; allowed: a regular file")
    if not stat.S_ISREG(st.st_mode):
        raise _refuse(path, f"the {kind} is not a regular file (a FIFO, device, socket or "
                            "folder); allowed: a regular file")
    if st.st_size > max_bytes:
        raise _refuse(path, f"the {kind} is {st.st_size} bytes; allowed at most {max_bytes}")
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(path, flags | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise _refuse(path, f"cannot be read ({err.strerror})") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):  # replaced since the lstat
        os.close(fd)
        raise _refuse(path, f"the {kind} is not a regular file; allowed: a regular file")
    return fd


def _read_capped(stream: IO[bytes], cap: int) -> bytes | None:
    """At most ``cap`` bytes of ``stream`` read in chunks; None when it holds more (the read
    stops at ``cap`` + 1 bytes)."""
    chunks, total = [], 0
    while total <= cap:
        chunk = stream.read(min(_CHUNK_BYTES, cap + 1 - total))
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)
        total += len(chunk)
    return None


def read_regular_file(path: str | Path, kind: str, max_bytes: int = MAX_JSON_BYTES) -> bytes:
    """The bytes of the regular file ``path`` (a ``kind`` such as ``model.json``), at most
    ``max_bytes``: a symbolic link, FIFO, device or larger file (also one growing while read,
    such as a /proc file) is refused with :class:`UnsafeModelError` naming it."""
    p = Path(path)
    with os.fdopen(_regular_fd(p, kind, max_bytes), "rb", buffering=0) as f:
        try:
            data = _read_capped(f, max_bytes)
        except OSError as err:
            raise _refuse(p, f"cannot be read ({err.strerror})") from None
    if data is None:
        raise _refuse(p, f"the {kind} holds more than {max_bytes} bytes; allowed at most "
                         f"{max_bytes}")
    return data


def read_json_file(path: str | Path, kind: str, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """The JSON of the regular file ``path`` (:func:`read_regular_file`); not UTF-8 JSON, or
    nested too deeply, is refused with :class:`UnsafeModelError` naming it."""
    raw = read_regular_file(path, kind, max_bytes)
    try:
        return json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:  # JSONDecodeError, int digits limit
        raise _refuse(Path(path), f"the {kind} is not JSON ({str(err)[:200]})") from None
    except RecursionError:
        raise _refuse(Path(path), f"the {kind} is JSON nested too deeply") from None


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


_CORRUPT = (zipfile.BadZipFile, zlib.error, EOFError, OSError, RuntimeError,
            NotImplementedError, ValueError)
_METHODS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflated"}


def read_entry(path: str | Path, z: zipfile.ZipFile, name: str) -> bytes:
    """The uncompressed bytes of entry ``name``, at most its :func:`entry_caps` cap: the
    declared size is checked first, then the read is streamed and stops at the cap (a zip
    bomb whose headers lie is refused too); a bad CRC or a truncated entry is refused."""
    p = Path(path)
    try:
        info = z.getinfo(name)
    except KeyError:
        raise _refuse(p, f"it has no {name!r} entry") from None
    cap = entry_caps().get(name, MAX_DATA_BYTES)
    if info.file_size > cap:
        raise _refuse(p, f"its {name!r} entry declares {info.file_size} bytes uncompressed; "
                         f"allowed at most {cap}")
    if info.compress_type not in _METHODS:
        raise _refuse(p, f"its {name!r} entry has compression method {info.compress_type}; "
                         f"allowed: {', '.join(_METHODS.values())}")
    try:
        with z.open(info) as f:
            raw = _read_capped(f, cap)
    except _CORRUPT as err:
        raise _refuse(p, f"its {name!r} entry is corrupt ({type(err).__name__}: "
                         f"{str(err)[:200]})") from None
    if raw is None:
        raise _refuse(p, f"its {name!r} entry holds more than {cap} bytes uncompressed; "
                         f"allowed at most {cap}")
    return raw


def read_data(path: str | Path, z: zipfile.ZipFile) -> dict[str, Any]:
    """The zip's ``data`` entry as JSON, refused if it holds serialized objects."""
    p = Path(path)
    raw = read_entry(p, z, DATA)
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:
        raise _refuse(p, f"its {DATA!r} entry is not JSON ({str(err)[:200]})") from None
    except RecursionError:
        raise _refuse(p, f"its {DATA!r} entry is JSON nested too deeply") from None
    try:
        found = _find_serialized(data)
    except RecursionError:
        raise _refuse(p, f"its {DATA!r} entry is JSON nested too deeply") from None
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


def _check_torch_zip(path: Path, name: str, raw: bytes) -> None:
    """Refuse a ``.pth`` entry that is not a torch zip of stored records that fit in it (a
    compressed record inside could inflate past the entry's cap when torch reads it)."""
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as inner:
            records = inner.infolist()
    except _CORRUPT as err:
        raise _refuse(path, f"its {name!r} entry is not a torch zip file ({str(err)[:200]})") \
            from None
    if len(records) > MAX_TENSOR_RECORDS:
        raise _refuse(path, f"its {name!r} entry holds {len(records)} records; allowed at most "
                            f"{MAX_TENSOR_RECORDS}")
    packed = [r.filename for r in records if r.compress_type != zipfile.ZIP_STORED]
    if packed:
        raise _refuse(path, f"its {name!r} entry has compressed record {packed[0]!r}; allowed: "
                            "stored records (as torch.save writes them)")
    declared = sum(r.file_size for r in records)
    if declared > len(raw):
        raise _refuse(path, f"its {name!r} entry's records declare {declared} bytes in "
                            f"{len(raw)}; allowed: records that fit in the entry")


def read_tensors(path: str | Path, z: zipfile.ZipFile, name: str,
                 device: str | torch.device = "cpu") -> Any:
    """Entry ``name`` (a state dict) read with ``torch.load(weights_only=True)``, after
    :func:`read_entry` (size cap) and a check of its records."""
    raw = read_entry(path, z, name)
    _check_torch_zip(Path(path), name, raw)
    try:
        return torch.load(io.BytesIO(raw), map_location=device, weights_only=True)
    except Exception as err:  # UnpicklingError, RuntimeError, EOFError, … : all refused
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise _refuse(Path(path), f"its {name!r} entry is not plain tensors "
                                  f"(torch.load weights_only: {first[:300]})") from None


def open_model_zip(path: str | Path) -> zipfile.ZipFile:
    """The zip at ``path`` (a regular file of at most :func:`max_zip_bytes`, read into
    memory); refused if it is
    not one, holds more than :data:`MAX_ENTRIES` entries, a name twice, or entries other than
    :data:`ENTRIES` (the caller closes it)."""
    p = Path(path)
    raw = read_regular_file(p, "model zip", max_zip_bytes())
    try:
        z = zipfile.ZipFile(io.BytesIO(raw))
    except _CORRUPT as err:
        raise _refuse(p, f"not a readable zip file ({str(err)[:200]})") from None
    infos = z.infolist()
    names = [i.filename for i in infos]
    problem = None
    if len(infos) > MAX_ENTRIES:
        problem = f"it holds {len(infos)} entries; allowed at most {MAX_ENTRIES}"
    elif len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        problem = f"it holds entries {twice} more than once; allowed: each once"
    elif DATA not in names:
        problem = f"it has no {DATA!r} entry"
    elif set(names) - ENTRIES:
        try:  # an sb3 zip: say so by what its data entry holds
            read_data(p, z)
        except UnsafeModelError:
            z.close()
            raise
        problem = (f"unexpected entries {sorted(set(names) - ENTRIES)} (allowed "
                   f"{sorted(ENTRIES)})")
    if problem is not None:
        z.close()
        raise _refuse(p, problem)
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
        try:
            counters = [int(data.get(k, 0)) for k in ("num_timesteps", "n_updates",
                                                       "episode_num")]
            buf = deque(maxlen=model._stats_window_size)
            buf.extend({"r": float(e["r"]), "l": int(e["l"]), "t": float(e.get("t", 0.0))}
                       for e in data.get("ep_info_buffer", []))
        except (TypeError, ValueError, KeyError, AttributeError, OverflowError) as err:
            raise _refuse(Path(path), f"its {DATA!r} entry's counters are not numbers "
                                      f"({type(err).__name__}: {str(err)[:200]})") from None
        model.num_timesteps, model._n_updates, model._episode_num = counters
        model.ep_info_buffer = buf
        model.ep_success_buffer = deque(maxlen=model._stats_window_size)
    return model
