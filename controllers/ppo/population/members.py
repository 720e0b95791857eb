"""Who is in a population: each member's :class:`~controllers.ppo.config.TrainConfig` and
name, checked once for what the members must share.

Members may differ in what the next issue's tuning varies per member — seed, training
setting(s), trip pool, and the scalar hyper-parameters of :data:`MEMBER_SCALARS` — and must
share everything that shapes the stacked tensors or the schedule (:data:`SHARED_FIELDS`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from controllers.ppo.config import TrainConfig, observation_shape

#: per-member scalar hyper-parameters (each member's own value is used)
MEMBER_SCALARS: tuple[str, ...] = ("lr", "clip_range", "ent_coef", "vf_coef", "max_grad_norm",
                                   "log_std_init", "transformer_output_scale")
#: fields every member must have alike: the network, the schedule, the rollout's shape
SHARED_FIELDS: tuple[str, ...] = (
    "policy", "iterations", "n_steps", "n_envs", "n_epochs", "batch_size", "gamma",
    "gae_lambda", "share_features_extractor", "checkpoint_every", "keep_checkpoints",
    "vec_env", "num_threads", "device",
)


@dataclass(frozen=True)
class MemberSpec:
    """One member: its run folder's name (under the population's folder) and config."""

    name: str
    config: TrainConfig


def member_name(config: TrainConfig, vary: Sequence[str]) -> str:
    """A member's folder name from the fields that vary: ``seed2``, ``setting5``,
    ``setting5-seed2`` (``vary``: the varying fields among ``setting``, ``settings``,
    ``seed``)."""
    parts = []
    if "setting" in vary or "settings" in vary:
        if config.settings is not None:
            parts.append("settings" + "_".join(str(k) for k in config.settings))
        else:
            parts.append(f"setting{config.env_config.traffic.setting_index}")
    if "seed" in vary or not parts:
        parts.append(f"seed{config.seed}")
    return "-".join(parts)


def check_names(members: Sequence[MemberSpec]) -> None:
    """Refuse member names that are not distinct plain folder names."""
    if not members:
        raise ValueError("a population needs at least one member")
    names = [m.name for m in members]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"member names {dup}: each member needs its own folder name")
    for n in names:
        if not n or "/" in n or "\\" in n or n in (".", "..") or n.startswith("."):
            raise ValueError(f"member name {n!r}: allowed a plain folder name (no '/', not "
                             "'.', '..' or hidden)")


def check_members(members: Sequence[MemberSpec]) -> None:
    """Refuse a population whose members cannot train together, naming field and values."""
    check_names(members)
    first = members[0].config
    for field in SHARED_FIELDS:
        values = {repr(getattr(m.config, field)) for m in members}
        if len(values) > 1:
            raise ValueError(f"{field}: the members differ ({', '.join(sorted(values))}); a "
                             f"population shares {', '.join(SHARED_FIELDS)}")
    if not first.share_features_extractor:
        raise ValueError("share_features_extractor = False: the population trainer stacks the "
                         "shared-extractor network only; train such a run on its own")
    if first.vec_env != "dummy":
        raise ValueError(f"vec_env = {first.vec_env!r}: a population steps its members' envs "
                         "in its own process (allowed 'dummy'); the members are its parallelism")
    if first.device != "cpu":
        raise ValueError(f"device = {first.device!r}: the population trainer runs on cpu")
    shapes = {(observation_shape(m.config.env_config), m.config.env_config.action_type)
              for m in members}
    if len(shapes) > 1:
        raise ValueError(f"env_config: the members' observation shapes / action types differ "
                         f"({sorted(shapes)}); they must be the same network's inputs")
    if first.env_config.action_type != "continuous":
        raise ValueError("env_config.action_type = 'discrete': the population trainer trains "
                         "the continuous level (the paper's) only")


def population_record(members: Sequence[MemberSpec]) -> dict[str, Any]:
    """What ``population.json`` holds: the members' names and run keys (checked on resume)."""
    return {"members": [{"name": m.name, "run_key": m.config.run_key()} for m in members]}
