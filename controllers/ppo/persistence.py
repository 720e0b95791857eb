"""Saving and loading PPO models, checkpoints and the run's ``train.json`` (all writes atomic).

A run directory (``out_dir`` of :func:`controllers.ppo.train.train`)::

    train.json            the run's TrainConfig (checked on resume)
    rewards.csv           one row per iteration (controllers.ppo.callbacks)
    logs/run_<iter>/      sb3 logger output (progress.csv, TensorBoard events) per (re)start
    checkpoints/iter_<k>.zip + .json   model + optimiser after k iterations, trip-draw states
    model/model.zip + model.json       the final model and its metadata

A directory with a ``model.json`` always holds a complete model: ``model.json`` is removed
first and written last. A checkpoint counts only once its ``.json`` side file exists.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from stable_baselines3 import PPO

from controllers.ppo.config import POLICIES, TrainConfig, load_train_config, observation_shape
from controllers.ppo.extractors import FEATURE_SCALES
from envs.config import EnvConfig, make_env_config
from envs.env import package_versions
from envs.io import atomic_path, atomic_write_text
from envs.record import STATE_FIELDS

MODEL_FORMAT = "sleepcruise-ppo/1"
MODEL_DIR = "model"
MODEL_ZIP = "model.zip"
MODEL_JSON = "model.json"
TRAIN_JSON = "train.json"
CHECKPOINT_DIR = "checkpoints"
_CKPT_RE = re.compile(r"^iter_(\d{6,})\.zip$")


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
    """``model.save(path)`` through a temporary file renamed into place."""
    with atomic_path(path) as tmp:
        model.save(tmp)


# ------------------------------------------------------------------------------ train.json
def write_train_config(out_dir: str | Path, config: TrainConfig) -> Path:
    """Write ``out_dir/train.json`` (the whole config); returns its path."""
    path = Path(out_dir) / TRAIN_JSON
    atomic_write_text(path, config.to_json())
    return path


def read_train_config(out_dir: str | Path) -> TrainConfig | None:
    """The config stored in ``out_dir/train.json`` (older files too), or None if there is none."""
    path = Path(out_dir) / TRAIN_JSON
    return load_train_config(path) if path.exists() else None


# ------------------------------------------------------------------------------ checkpoints
def checkpoints(out_dir: str | Path) -> list[tuple[int, Path]]:
    """Complete checkpoints in ``out_dir`` as (iterations done, zip path), oldest first."""
    d = Path(out_dir) / CHECKPOINT_DIR
    found = []
    if d.is_dir():
        for p in d.iterdir():
            m = _CKPT_RE.match(p.name)
            if m and p.with_suffix(".json").is_file():
                found.append((int(m.group(1)), p))
    return sorted(found)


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


def load_checkpoint(zip_path: Path, env: Any, device: str = "cpu") -> PPO:
    """Load a checkpoint onto ``env`` and restore each env's trip-draw state."""
    model = PPO.load(zip_path, env=env, device=device)
    side = json.loads(zip_path.with_suffix(".json").read_text())
    for i, state in enumerate(side["rng_states"]):
        env.env_method("set_rng_state", state, indices=[i])
    return model


# ------------------------------------------------------------------------------ final model
def save_agent(model: PPO, model_dir: str | Path, env_config: EnvConfig | dict | None,
               policy: str, extra: dict[str, Any] | None = None) -> Path:
    """Write ``model_dir/model.zip`` (sb3) and ``model_dir/model.json`` (metadata); atomic.

    The metadata records the policy kind, observation shape, state fields, feature scales,
    action type and mapping, the whole env config, package versions and ``extra`` (seed,
    iterations, …). Returns ``model_dir``.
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


def find_model(path: Path) -> tuple[Path, Path]:
    """(model.zip, model.json) from a model dir, a run dir or the zip itself."""
    candidates = [path / MODEL_DIR, path] if path.is_dir() else [path.parent]
    for d in candidates:
        if (d / MODEL_JSON).is_file() and (d / MODEL_ZIP).is_file():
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
            have = dict(meta.get("env_config", {}))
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
        ValueError: an unknown format, or the model does not fit (each mismatch named).
    """
    zip_path, json_path = find_model(Path(path))
    meta = json.loads(json_path.read_text())
    if meta.get("format") != MODEL_FORMAT:
        raise ValueError(f"model {str(json_path)!r}: format expected {MODEL_FORMAT!r}, "
                         f"found {meta.get('format')!r}")
    problems = fit_problems(meta, env_config, policy=policy, strict=strict)
    if problems:
        raise ValueError(f"model {str(zip_path.parent)!r} does not fit the env:\n  "
                         + "\n  ".join(problems))
    model = PPO.load(zip_path, device=device)
    if tuple(model.observation_space.shape) != tuple(meta["observation_shape"]):
        raise ValueError(f"model {str(zip_path)!r}: observation space {model.observation_space} "
                         f"disagrees with {MODEL_JSON}'s {meta['observation_shape']}")
    return model, meta
