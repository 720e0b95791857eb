"""Saving and loading PPO models, checkpoints and the run's ``train.json`` (all writes atomic).

A run directory (``out_dir`` of :func:`controllers.ppo.train.train`)::

    train.json            the run's TrainConfig (checked on resume)
    rewards.csv           one row per iteration (controllers.ppo.callbacks)
    logs/run_<iter>/      sb3 logger output (progress.csv, TensorBoard events) per (re)start
    checkpoints/iter_<k>.zip + .json   model + optimiser after k iterations, trip-draw states
    model/model.zip + model.json       the final model and its metadata

A directory with a ``model.json`` always holds a complete model: ``model.json`` is removed
first and written last. A checkpoint counts only once its ``.json`` side file exists.

Safe loading (issue 14): the zips are :mod:`controllers.ppo.safe_zip` files — tensors and
plain JSON, nothing pickled. Loading rebuilds the network from the validated
:class:`~controllers.ppo.config.TrainConfig` (``model.json``'s ``train_config``, or the run's
``train.json`` for a checkpoint) and reads only the tensors (``torch.load(weights_only=True)``);
stable-baselines3's ``PPO.load``, which un-pickles the zip's ``data`` entry, is never called.
Models of format ``sleepcruise-ppo/1`` (plain sb3 zips) are refused;
:func:`convert_legacy_model` rewrites a trusted one without un-pickling it.

Hostile folders: ``model.zip``, ``model.json``, ``train.json`` and a checkpoint's ``.json``
must be regular files (no symbolic links, FIFOs, devices) and are read with a size cap
(:mod:`controllers.ppo.safe_zip`); the stored training config is validated with
:class:`TrainConfig`'s bounds before any network or buffer is allocated; an agent whose
``low_level`` chain refers back to itself (A → A, A → B → A) or holds more than
:data:`MAX_LOW_LEVEL_DEPTH` agents is refused (:func:`loading`).
"""

from __future__ import annotations

import json
import os
import re
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from controllers.ppo.config import (
    POLICIES,
    TrainConfig,
    load_train_config,
    make_train_config,
    observation_shape,
)
from controllers.ppo.extractors import FEATURE_SCALES
from controllers.ppo.model import model_from_config
from controllers.ppo.safe_zip import (
    MAX_JSON_BYTES,
    OPTIMIZER,
    POLICY,
    UnsafeModelError,
    load_into,
    read_json_file,
    read_model_zip,
    read_regular_file,
    read_tensors,
    write_model_zip,
)
from envs.config import ConfigError, EnvConfig, make_env_config
from envs.gym.env import package_versions
from envs.gym.record import STATE_FIELDS
from envs.io import atomic_write_text
from envs.vehicle.profiles import LEVEL_MAX

MODEL_FORMAT = "sleepcruise-ppo/2"
#: the format before safe loading: ``model.zip`` was a plain sb3 zip (pickles inside)
LEGACY_MODEL_FORMAT = "sleepcruise-ppo/1"
MODEL_DIR = "model"
MODEL_ZIP = "model.zip"
MODEL_JSON = "model.json"
TRAIN_JSON = "train.json"
CHECKPOINT_DIR = "checkpoints"
_CKPT_RE = re.compile(r"^iter_(\d{6,})\.zip$")
#: most agents in a low-level chain (an agent driving over an agent … over an MPC)
MAX_LOW_LEVEL_DEPTH = 4


class _Chain:
    """The model folders being loaded in this context, outermost first, and the first
    refusal of the chain (re-raised as is by the outermost load)."""

    def __init__(self) -> None:
        self.folders: list[Path] = []
        self.error: UnsafeModelError | None = None


_CHAIN: ContextVar[_Chain | None] = ContextVar("sleepcruise_low_level_chain", default=None)


def _chain_text(folders: list[Path]) -> str:
    return " -> ".join(repr(str(f)) for f in folders)


@contextmanager
def loading(model_dir: Path) -> Iterator[None]:
    """Mark ``model_dir`` as being loaded while the block runs: loading it again inside (its
    ``low_level`` names itself, directly or through other agents), or more than
    :data:`MAX_LOW_LEVEL_DEPTH` agents deep, raises :class:`UnsafeModelError` naming the
    chain. The outermost load re-raises that refusal unwrapped (the inner loads' messages
    would otherwise nest it once per level)."""
    chain = _CHAIN.get()
    outermost = chain is None
    if chain is None:
        chain = _Chain()
        token = _CHAIN.set(chain)
    folder = Path(os.path.abspath(model_dir)).resolve()
    try:
        if folder in chain.folders:
            chain.error = UnsafeModelError(
                f"model {str(folder)!r}: low_level chain {_chain_text([*chain.folders, folder])}"
                " refers back to an agent in it; an agent cannot drive over itself, refusing "
                "to load it")
            raise chain.error
        if len(chain.folders) >= MAX_LOW_LEVEL_DEPTH:
            chain.error = UnsafeModelError(
                f"model {str(folder)!r}: low_level chain {_chain_text([*chain.folders, folder])}"
                f" holds more than {MAX_LOW_LEVEL_DEPTH} agents; allowed at most "
                f"{MAX_LOW_LEVEL_DEPTH}, refusing to load it")
            raise chain.error
        chain.folders.append(folder)
        try:
            yield
        finally:
            chain.folders.pop()
    except Exception as err:
        if outermost and chain.error is not None and err is not chain.error:
            raise chain.error from None
        raise
    finally:
        if outermost:
            _CHAIN.reset(token)


def ml_versions() -> dict[str, str]:
    """Versions of the packages that shape results, plus the learning stack."""
    from importlib.metadata import PackageNotFoundError, version

    out = package_versions()
    for name in ("torch", "stable_baselines3", "tensorboard"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def atomic_save_model(model: PPO, path: Path) -> None:
    """Write ``model``'s safe zip (:func:`controllers.ppo.safe_zip.write_model_zip`; atomic)."""
    write_model_zip(model, path)


class _SpacesEnv(gym.Env):
    """An env that only carries the spaces a network is built for (never stepped)."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        raise RuntimeError("a loaded PPO agent has no training env; pass one to train it")

    def step(self, action: Any):
        raise RuntimeError("a loaded PPO agent has no training env; pass one to train it")


def spaces_env(env_config: EnvConfig, n_envs: int = 1) -> VecEnv:
    """A placeholder VecEnv with the training env's spaces (observation (K, 14) in [0, ∞);
    action ``Box(-1, 1, (1,))`` for the continuous level, ``Discrete(11)`` for the discrete)."""
    obs = gym.spaces.Box(0.0, np.inf, shape=observation_shape(env_config), dtype=np.float32)
    act: gym.Space = (gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
                      if env_config.action_type == "continuous"
                      else gym.spaces.Discrete(int(LEVEL_MAX) + 1))
    return DummyVecEnv([lambda: _SpacesEnv(obs, act)] * n_envs)


def build_model(config: TrainConfig, env: VecEnv | None = None) -> PPO:
    """The untrained network of ``config`` on ``env`` (None: a placeholder with its spaces)."""
    return model_from_config(config, env if env is not None
                             else spaces_env(config.env_config, config.n_envs))


# ------------------------------------------------------------------------------ train.json
def write_train_config(out_dir: str | Path, config: TrainConfig) -> Path:
    """Write ``out_dir/train.json`` (the whole config); returns its path."""
    path = Path(out_dir) / TRAIN_JSON
    atomic_write_text(path, config.to_json())
    return path


def read_train_config(out_dir: str | Path) -> TrainConfig | None:
    """The config stored in ``out_dir/train.json`` (older files too), or None if there is none."""
    path = Path(out_dir) / TRAIN_JSON
    if not os.path.lexists(path):
        return None
    read_regular_file(path, TRAIN_JSON, MAX_JSON_BYTES)  # a link, FIFO or huge file: refused
    return load_train_config(path)


# ------------------------------------------------------------------------------ checkpoints
def complete_checkpoints(folder: Path, pattern: re.Pattern[str]) -> list[tuple[int, Path]]:
    """Files in ``folder`` whose name matches ``pattern`` (group 1: the iterations done) and
    that have their ``.json`` side file (written last), as (iterations, path), oldest first."""
    found = []
    if folder.is_dir():
        for p in folder.iterdir():
            m = pattern.match(p.name)
            if m and p.with_suffix(".json").is_file():
                found.append((int(m.group(1)), p))
    return sorted(found)


def checkpoints(out_dir: str | Path) -> list[tuple[int, Path]]:
    """Complete checkpoints in ``out_dir`` as (iterations done, zip path), oldest first."""
    return complete_checkpoints(Path(out_dir) / CHECKPOINT_DIR, _CKPT_RE)


def save_checkpoint(model: PPO, out_dir: str | Path, iteration: int, keep: int) -> Path:
    """Model + optimiser after ``iteration`` iterations and the envs' trip-draw states; keeps
    the latest ``keep`` checkpoints. Returns the zip's path."""
    d = Path(out_dir) / CHECKPOINT_DIR
    d.mkdir(exist_ok=True)
    zip_path = d / f"iter_{iteration:06d}.zip"
    side = {"iteration": iteration, "num_timesteps": int(model.num_timesteps),
            "rng_states": model.get_env().env_method("rng_state")}
    atomic_write_text(zip_path.with_suffix(".json"), json.dumps(side))
    atomic_save_model(model, zip_path)
    for _, old in checkpoints(out_dir)[:-keep]:
        old.unlink(missing_ok=True)
        old.with_suffix(".json").unlink(missing_ok=True)
    return zip_path


def load_checkpoint(zip_path: Path, env: VecEnv, config: TrainConfig) -> PPO:
    """The checkpoint's model on ``env``: the network rebuilt from ``config``, its weights,
    optimiser state and counters read without un-pickling; each env's trip-draw state
    restored (and the pending reset seeds the model's construction set cleared, so that the
    first reset continues the stored draw)."""
    data, params = read_model_zip(zip_path, device=config.device)
    model = load_into(build_model(config, env), zip_path, params, data)
    side_path = zip_path.with_suffix(".json")
    side = read_json_file(side_path, "checkpoint side file")
    states = side.get("rng_states") if isinstance(side, dict) else None
    if not isinstance(states, list) or len(states) != env.num_envs:
        raise ValueError(f"checkpoint {str(side_path)!r}: expected {env.num_envs} trip-draw "
                         f"states (rng_states), found {states!r:.200}")
    if int(side.get("num_timesteps", model.num_timesteps)) != model.num_timesteps:
        raise ValueError(f"checkpoint {str(zip_path)!r}: num_timesteps {model.num_timesteps} "
                         f"disagrees with {side_path.name}'s {side.get('num_timesteps')}")
    env._reset_seeds()  # the model's constructor seeded the envs' next reset: drop that
    for i, state in enumerate(states):
        env.env_method("set_rng_state", state, indices=[i])
    return model


# ------------------------------------------------------------------------------ final model
def save_agent(model: PPO, model_dir: str | Path, env_config: EnvConfig | dict | None,
               policy: str, extra: dict[str, Any] | None = None) -> Path:
    """Write ``model_dir/model.zip`` (sb3) and ``model_dir/model.json`` (metadata); atomic.

    The metadata records the policy kind, observation shape, state fields, feature scales,
    action type and mapping, the whole env config, package versions and ``extra`` (seed,
    iterations, ``low_level`` — the longitudinal seat's spec, None for the autopilot —, …).
    Returns ``model_dir``.
    """
    cfg = make_env_config(env_config)
    if policy not in POLICIES:
        raise ValueError(f"policy = {policy!r}: allowed {POLICIES}")
    meta: dict[str, Any] = {
        "format": MODEL_FORMAT,
        "policy": policy,
        "observation_shape": list(observation_shape(cfg)),
        "state_fields": list(STATE_FIELDS),
        "feature_scales": [FEATURE_SCALES[f] for f in STATE_FIELDS],
        "action_type": cfg.action_type,
        "action_mapping": ("level = 5 + 5*clip(a, -1, 1)" if cfg.action_type == "continuous"
                           else "level = a (Discrete(11))"),
        "env_config": cfg.model_dump(mode="json"),
        "share_features_extractor": bool(model.policy.share_features_extractor),
        "num_timesteps": int(model.num_timesteps),
        "versions": ml_versions(),
        **(extra or {}),
    }
    mdir = Path(model_dir)
    mdir.mkdir(parents=True, exist_ok=True)
    (mdir / MODEL_JSON).unlink(missing_ok=True)
    atomic_save_model(model, mdir / MODEL_ZIP)
    atomic_write_text(mdir / MODEL_JSON, json.dumps(meta, indent=2))
    return mdir


def agent_metadata(config: TrainConfig, wall_s: float,
                   resumed_from_iteration: int | None) -> dict[str, Any]:
    """What a trained agent's ``model.json`` records about its training (beside what
    :func:`~controllers.ppo.persistence.save_agent` adds): setting(s), seed, iterations, the
    low-level seat, the whole config, the trip pool, the last segment's wall time and the
    iteration it resumed from (None: trained in one go)."""
    pool = config.pool_seeds()
    return {
        "setting": config.setting,
        "settings": None if config.settings is None else list(config.settings),
        "seed": config.seed,
        "iterations": config.iterations,
        "low_level": config.low_level,
        "train_args": {**config.run_key(), "iterations": config.iterations},
        "train_config": config.model_dump(mode="json"),
        "trip_pool": None if pool is None else [int(s) for s in pool],
        "wall_s_last_segment": wall_s,
        "resumed_from_iteration": resumed_from_iteration,
    }


def find_model(path: Path) -> tuple[Path, Path]:
    """(model.zip, model.json) from a model dir, a run dir or the zip itself."""
    candidates = [path / MODEL_DIR, path] if path.is_dir() else [path.parent]
    for d in candidates:  # a link or special file is found here and refused when read
        if os.path.lexists(d / MODEL_JSON) and os.path.lexists(d / MODEL_ZIP):
            return d / MODEL_ZIP, d / MODEL_JSON
    raise FileNotFoundError(
        f"no PPO model at {str(path)!r}: expected a directory holding {MODEL_ZIP} and "
        f"{MODEL_JSON} (as written by controllers.ppo.train.train), its run directory, "
        "or the zip itself"
    )


def _config_diff(expected: dict[str, Any], found: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(expected) | set(found)):
        name = f"{prefix}{key}"
        e, f = expected.get(key), found.get(key)
        if isinstance(e, dict) and isinstance(f, dict):
            out += _config_diff(e, f, f"{name}.")
        elif e != f:
            out.append(f"{name}: expected {e!r}, found {f!r}")
    return out


def fit_problems(meta: dict[str, Any], env_config: EnvConfig | dict | None = None, *,
                 policy: str | None = None, strict: bool = False) -> list[str]:
    """Why a model with metadata ``meta`` does not fit an env with ``env_config`` (empty: fits).

    Always checked: the state fields, and ``policy`` when given. With an ``env_config``: the
    observation shape and the action type, and with ``strict`` every env-config field except
    ``record_ticks``. Each problem reads "expected (the caller's) …, found (the model's) …".
    """
    problems = []
    if list(meta.get("state_fields", [])) != list(STATE_FIELDS):
        problems.append(f"state fields: expected {list(STATE_FIELDS)}, "
                        f"found {meta.get('state_fields')}")
    if policy is not None and meta.get("policy") != policy:
        problems.append(f"policy: expected {policy!r}, found {meta.get('policy')!r}")
    if env_config is not None:
        cfg = make_env_config(env_config)
        exp_shape = list(observation_shape(cfg))
        if list(meta["observation_shape"]) != exp_shape:
            problems.append(f"observation shape: expected {tuple(exp_shape)} (history_length = "
                            f"{cfg.history_length}), found {tuple(meta['observation_shape'])}")
        if meta.get("action_type") != cfg.action_type:
            problems.append(f"action_type: expected {cfg.action_type!r}, "
                            f"found {meta.get('action_type')!r}")
        if strict:
            want = cfg.model_dump(mode="json")
            have = dict(meta.get("env_config") or {})
            want.pop("record_ticks", None)
            have.pop("record_ticks", None)
            problems += [f"env config {d}" for d in _config_diff(want, have)]
    return problems


def load_model(path: str | Path, env_config: EnvConfig | dict | None = None, *,
               policy: str | None = None, strict: bool = False,
               device: str = "cpu") -> tuple[PPO, dict[str, Any]]:
    """(sb3 model, metadata) of the saved model at ``path``, after :func:`fit_problems`.

    Raises:
        FileNotFoundError: no model at ``path``.
        controllers.ppo.safe_zip.UnsafeModelError (a ValueError): a zip that holds serialized
            (pickled) objects or anything but tensors and JSON, or a legacy
            ``sleepcruise-ppo/1`` model (see :func:`convert_legacy_model`); names the file.
        ValueError: an unknown format, or the model does not fit (each mismatch named).
    """
    zip_path, json_path = find_model(Path(path))
    with loading(zip_path.parent):
        return load_found_model(zip_path, json_path, env_config, policy=policy, strict=strict,
                                device=device)


def load_found_model(zip_path: Path, json_path: Path,
                     env_config: EnvConfig | dict | None = None, *, policy: str | None = None,
                     strict: bool = False, device: str = "cpu") -> tuple[PPO, dict[str, Any]]:
    """:func:`load_model` of the files :func:`find_model` found, inside the caller's
    :func:`loading` block."""
    meta = _read_meta(json_path)
    problems = fit_problems(meta, env_config, policy=policy, strict=strict)
    if problems:
        raise ValueError(f"model {str(zip_path.parent)!r} does not fit the env:\n  "
                         + "\n  ".join(problems))
    config = config_from_meta(meta, json_path, device=device)
    data, params = read_model_zip(zip_path, device=device)
    model = load_into(build_model(config), zip_path, params, data)
    return model, meta


def _read_meta(json_path: Path) -> dict[str, Any]:
    """``model.json`` as a dict; a legacy (pickling) or unknown format is refused."""
    meta = read_json_file(json_path, MODEL_JSON)
    if not isinstance(meta, dict):
        raise ValueError(f"model {str(json_path)!r}: expected a JSON object")
    if meta.get("format") == LEGACY_MODEL_FORMAT:
        raise UnsafeModelError(
            f"model {str(json_path)!r}: format {LEGACY_MODEL_FORMAT!r} stores the agent as a "
            "stable-baselines3 zip with pickled Python objects, which this version does not "
            "load (un-pickling can run code); if you trust the folder, convert it once with "
            "controllers.ppo.persistence.convert_legacy_model(PATH) (reads only its tensors)")
    if meta.get("format") != MODEL_FORMAT:
        raise ValueError(f"model {str(json_path)!r}: format expected {MODEL_FORMAT!r}, "
                         f"found {meta.get('format')!r}")
    missing = [k for k in ("policy", "observation_shape", "state_fields", "action_type")
               if k not in meta]
    if missing:
        raise ValueError(f"model {str(json_path)!r}: missing fields {missing}")
    for key, ok, allowed in _META_TYPES:
        if key in meta and not ok(meta[key]):
            raise ValueError(f"model {str(json_path)!r}: {key} = {meta[key]!r:.100}; "
                             f"allowed: {allowed}")
    return meta


def _ints(value: Any, n: int) -> bool:
    return (isinstance(value, list) and len(value) == n
            and all(isinstance(v, int) and not isinstance(v, bool) for v in value))


#: the types of model.json's fields that are read before the stored config is validated
_META_TYPES = (
    ("policy", lambda v: isinstance(v, str), "a policy name"),
    ("observation_shape", lambda v: _ints(v, 2), "a list of 2 integers [K, 14]"),
    ("state_fields", lambda v: isinstance(v, list) and all(isinstance(f, str) for f in v),
     "a list of field names"),
    ("action_type", lambda v: isinstance(v, str), "'continuous' or 'discrete'"),
    ("low_level", lambda v: v is None or isinstance(v, str), "a controller spec or null"),
    ("train_config", lambda v: v is None or isinstance(v, dict),
     "an object of TrainConfig fields or null"),
    ("env_config", lambda v: v is None or isinstance(v, dict),
     "an object of EnvConfig sections or null"),
)


def config_from_meta(meta: dict[str, Any], json_path: Path, device: str = "cpu") -> TrainConfig:
    """The validated :class:`TrainConfig` a model was trained with (``model.json``'s
    ``train_config``; for a model saved outside :func:`train`, its policy, env config and
    extractor sharing). Raises ConfigError naming the file."""
    if meta.get("policy") not in POLICIES:
        raise ValueError(f"model {str(json_path)!r}: policy = {meta.get('policy')!r}: "
                         f"allowed {POLICIES}")
    stored = meta.get("train_config")
    data: dict[str, Any] = dict(stored) if isinstance(stored, dict) else {
        "policy": meta["policy"], "env_config": meta.get("env_config"),
        "share_features_extractor": meta.get("share_features_extractor", True)}
    try:
        config = make_train_config(data, device=device)
    except ConfigError as err:  # one line: "invalid training configuration: field = …; …"
        head, *fields = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
        raise ConfigError(f"model {str(json_path)!r}: {head} {'; '.join(fields)}".rstrip()) \
            from None
    if config.policy != meta["policy"]:
        raise ValueError(f"model {str(json_path)!r}: policy {meta['policy']!r} disagrees with "
                         f"its train_config's {config.policy!r}")
    shape = list(observation_shape(config.env_config))
    if list(meta.get("observation_shape", shape)) != shape:
        raise ValueError(f"model {str(json_path)!r}: observation_shape "
                         f"{meta.get('observation_shape')} disagrees with its env config's "
                         f"{shape}")
    return config


def convert_legacy_model(path: str | Path) -> Path:
    """Rewrite a trusted ``sleepcruise-ppo/1`` model (or run) folder in the safe format.

    Only the zip's tensor entries are read (``torch.load(weights_only=True)``); its pickled
    ``data`` entry is never un-pickled (the counters come from ``model.json`` and the
    checkpoints' side files; the last-100-episodes statistics start empty). In a run folder,
    its checkpoints are converted too. Returns the model directory.
    """
    p = Path(path)
    mdir = p / MODEL_DIR if (p / MODEL_DIR / MODEL_JSON).is_file() else p
    meta = read_json_file(mdir / MODEL_JSON, MODEL_JSON)
    if meta.get("format") != LEGACY_MODEL_FORMAT:
        raise ValueError(f"model {str(mdir / MODEL_JSON)!r}: format {meta.get('format')!r}, "
                         f"not the legacy {LEGACY_MODEL_FORMAT!r}: nothing to convert")
    config = config_from_meta(meta, mdir / MODEL_JSON)
    _convert_zip(mdir / MODEL_ZIP, config, int(meta.get("num_timesteps", 0)))
    run = mdir.parent if mdir.name == MODEL_DIR else None
    stored = read_train_config(run) if run is not None else None
    if stored is not None:
        for _, ckpt in checkpoints(run):
            side = read_json_file(ckpt.with_suffix(".json"), "checkpoint side file")
            _convert_zip(ckpt, stored, int(side["num_timesteps"]))
    meta["format"] = MODEL_FORMAT
    meta.setdefault("share_features_extractor", config.share_features_extractor)
    atomic_write_text(mdir / MODEL_JSON, json.dumps(meta, indent=2))
    return mdir


def _convert_zip(zip_path: Path, config: TrainConfig, num_timesteps: int) -> None:
    """An sb3 zip rewritten as a safe zip from its tensor entries only."""
    with zipfile.ZipFile(zip_path) as z:
        params = {"policy": read_tensors(zip_path, z, POLICY)}
        if OPTIMIZER in z.namelist():
            params["policy.optimizer"] = read_tensors(zip_path, z, OPTIMIZER)
    model = load_into(build_model(config), zip_path, params)
    model.num_timesteps = num_timesteps
    write_model_zip(model, zip_path)
