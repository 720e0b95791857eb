"""The typed, validated settings of one PPO training run (paper §V-A), saved as ``train.json``.

Every setting that :func:`controllers.ppo.train.train` takes is a field of :class:`TrainConfig`,
with its allowed range as the field's constraints. Bad values are refused with
:class:`envs.config.ConfigError`, whose message names the field, the value and what is allowed.
Unknown fields are refused (a typo must not be ignored silently).

Fields fall into two groups:

* **run fields** decide what is learned (policy, seeds, PPO hyper-parameters, data regime,
  env config); a resumed run must have the same ones (:meth:`TrainConfig.run_key`);
* **execution fields** (:data:`EXECUTION_FIELDS`) say how the run is executed and may change
  when it is resumed; ``iterations`` may grow.

This module imports neither torch nor stable-baselines3.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

from annotated_types import Ge, Gt, Le, Lt
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from controllers.ppo.data import DataRegime
from envs.config import ConfigError, EnvConfig, load_config_file, make_env_config
from envs.gym.record import STATE_FIELDS

PolicyKind = Literal["lstm", "transformer", "mlp"]
#: the feature extractors (:mod:`controllers.ppo.extractors`), in this order
POLICIES: tuple[str, ...] = ("lstm", "transformer", "mlp")
#: initial log σ of the Gaussian policy (normalised action units; σ ≈ 0.22 ≈ 1.1 levels). In
#: this world the infant wakes reliably from level 6 up; with a wider start (−0.5: σ ≈ 3
#: levels) most early episodes end in a wake-up and the policy retreats to level ≈ 0–1.
DEFAULT_LOG_STD_INIT = -1.5
#: fields that say how a run is executed, not what it learns: they may change on resume
EXECUTION_FIELDS: frozenset[str] = frozenset(
    {"iterations", "checkpoint_every", "keep_checkpoints", "vec_env", "num_threads", "device"}
)
#: Upper bounds of the fields that size what a run (or a loaded model) allocates: generous for
#: real use (the paper: 2000 iterations of 20 sections × 1 env), far below what would exhaust
#: memory. A rollout buffer holds n_steps × n_envs observations of K × 14 float32 (at most
#: 65 536 × 64 × 14 × 4 B ≈ 235 MB at the largest history_length); seeds stay below 2**32
#: (numpy's seed range) even with the iteration added on resume.
ITERATIONS_MAX = 10_000_000
N_STEPS_MAX = 10_000
N_ENVS_MAX = 256
ROLLOUT_STEPS_MAX = 65_536
N_EPOCHS_MAX = 1_000
POOL_SIZE_MAX = 1_000_000
SEED_MAX = 2**31 - 1
KEEP_CHECKPOINTS_MAX = 1_000
NUM_THREADS_MAX = 1_024
SETTINGS_MAX = 1_000
_INT_FIELDS = ("iterations", "n_steps", "setting", "seed", "pool_size", "pool_seed", "n_envs",
               "n_epochs", "batch_size", "checkpoint_every", "keep_checkpoints", "num_threads")


class TrainConfig(BaseModel):
    """One PPO training run: network, schedule, PPO hyper-parameters, data, env, execution."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    policy: PolicyKind = Field(
        description="feature extractor: lstm, transformer (the paper's) or mlp (ablation)"
    )
    iterations: int = Field(
        2000, ge=1, le=ITERATIONS_MAX,
        description="PPO iterations (paper: 2000); each = one rollout + one update"
    )
    n_steps: int = Field(
        20, ge=1, le=N_STEPS_MAX,
        description="sections per env per iteration (paper: 20)"
    )
    setting: int | None = Field(
        None, ge=0, description="traffic setting index (one model per setting); None: the env "
        "config's own"
    )
    settings: tuple[int, ...] | None = Field(
        None, description="a multi-setting pool: each episode draws one of these traffic "
        "settings (with its trip); None: the one setting of `setting` / the env config"
    )
    seed: int = Field(
        0, ge=0, le=SEED_MAX,
        description="seeds the weights, the action noise and the trip draw"
    )
    lr: float = Field(1e-4, gt=0.0, lt=1.0, description="Adam learning rate (paper: 1e-4)")
    gamma: float = Field(0.99, gt=0.0, le=1.0, description="discount γ (paper: 0.99)")
    data_regime: DataRegime = Field(
        "fresh", description="pool: the paper's fixed pool of trips; fresh: a new trip each episode"
    )
    pool_size: int = Field(
        100, ge=1, le=POOL_SIZE_MAX,
        description="trips in the pool (paper: 100)"
    )
    pool_seed: int = Field(
        0, ge=0, le=SEED_MAX,
        description="which pool (controllers.ppo.data.trip_pool); independent of seed"
    )
    seeds: tuple[int, ...] | None = Field(
        None, description="the pool's trip seeds, given explicitly (data_regime 'pool'); None: "
        "the pool_size seeds of pool pool_seed"
    )
    n_envs: int = Field(1, ge=1, le=N_ENVS_MAX, description="parallel training envs")
    n_epochs: int = Field(
        10, ge=1, le=N_EPOCHS_MAX,
        description="passes over each rollout per update"
    )
    batch_size: int | None = Field(
        None, ge=1, le=ROLLOUT_STEPS_MAX,
        description="minibatch in sections; None: the whole rollout (n_steps × n_envs)"
    )
    share_features_extractor: bool = Field(
        True, description="one feature extractor for actor and critic"
    )
    log_std_init: float = Field(
        DEFAULT_LOG_STD_INIT, ge=-20.0, le=5.0,
        description="initial log σ of the Gaussian policy, normalised action units",
    )
    transformer_output_scale: float = Field(
        1.0, gt=0.0, le=1.0, description="factor on the Transformer extractor's output (the "
        "class token after the final LayerNorm, whose entries are ~1 each); 1: the paper's "
        "network; 1/sqrt(d_model) gives the action head inputs of the LSTM's scale "
        "(docs/results.md: why the Transformer collapses; at the paper's schedule it saves 4 of "
        "5 seeds on the generated maps, none on Town07); only the transformer policy has it",
    )
    ent_coef: float = Field(
        0.0, ge=0.0, le=1.0, description="entropy bonus coefficient of the PPO loss (sb3: 0.0)"
    )
    clip_range: float = Field(
        0.2, gt=0.0, le=1.0, description="PPO clipping range of the probability ratio (sb3: 0.2)"
    )
    gae_lambda: float = Field(
        0.95, ge=0.0, le=1.0, description="GAE λ of the advantage estimate (sb3: 0.95)"
    )
    vf_coef: float = Field(
        0.5, ge=0.0, le=10.0, description="value-loss coefficient of the PPO loss (sb3: 0.5)"
    )
    max_grad_norm: float = Field(
        0.5, gt=0.0, le=1e6, description="gradient-norm clip of each update step (sb3: 0.5)"
    )
    env_config: EnvConfig = Field(
        default_factory=EnvConfig,
        description="the training env's config; its traffic setting is `setting` when given",
    )
    low_level: str | None = Field(
        None, description="controller spec of the longitudinal seat under the agent, e.g. "
        "'mpc-osqp' or 'mpc-casadi:horizon=6' (the MPC plans at each level the agent picks); "
        "None: the autopilot (controllers.ppo.low_level)",
    )
    checkpoint_every: int = Field(
        100, ge=1, le=ITERATIONS_MAX,
        description="iterations between checkpoints"
    )
    keep_checkpoints: int = Field(
        3, ge=1, le=KEEP_CHECKPOINTS_MAX,
        description="checkpoints kept (the latest ones)"
    )
    vec_env: Literal["dummy", "subproc"] = Field(
        "dummy", description="dummy: all envs in this process; subproc: one worker process each"
    )
    num_threads: int | None = Field(
        1, ge=1, le=NUM_THREADS_MAX,
        description="torch threads of this process; None leaves torch's setting"
    )
    device: str = Field("cpu", min_length=1, description="torch device")

    @field_validator(*_INT_FIELDS, mode="before")
    @classmethod
    def _plain_int(cls, value: Any) -> Any:
        """Refuse bools and non-integral numbers; accept numpy integers."""
        if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
            raise ValueError("must be an integer")
        if hasattr(value, "dtype") and getattr(value.dtype, "kind", "") in "iu":
            return int(value)
        return value

    @field_validator("settings", "seeds", mode="before")
    @classmethod
    def _int_list(cls, value: Any, info: ValidationInfo) -> Any:
        """None, or a non-empty list of distinct integers >= 0 (bools refused), at most
        :data:`POOL_SIZE_MAX` seeds or :data:`SETTINGS_MAX` settings."""
        if value is None:
            return None
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            raise ValueError("must be None or a list of integers >= 0")
        items = list(value)
        if not items:
            raise ValueError("must be None or a non-empty list")
        most = POOL_SIZE_MAX if info.field_name == "seeds" else SETTINGS_MAX
        if len(items) > most:
            raise ValueError(f"{len(items)} entries: allowed at most {most}")
        out = []
        for v in items:
            if hasattr(v, "dtype") and getattr(v.dtype, "kind", "") in "iu":
                v = int(v)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{v!r} is not an integer >= 0")
            out.append(v)
        if len(set(out)) != len(out):
            raise ValueError("must not repeat an entry")
        return tuple(out)

    @field_validator("lr", "gamma", "log_std_init", "ent_coef", "clip_range", "gae_lambda",
                     "vf_coef", "max_grad_norm", "transformer_output_scale")
    @classmethod
    def _finite(cls, value: float) -> float:
        if not math.isfinite(value):
            raise ValueError("must be a finite number")
        return value

    @field_validator("low_level", mode="before")
    @classmethod
    def _low_level(cls, value: Any) -> Any:
        """A spec the registry builds into a controller with a low level (None: autopilot)."""
        from controllers.ppo.low_level import check_low_level

        return check_low_level(value)

    @model_validator(mode="after")
    def _consistent(self) -> TrainConfig:
        rollout = self.n_steps * self.n_envs
        if rollout > ROLLOUT_STEPS_MAX:
            raise ValueError(f"n_steps * n_envs = {self.n_steps} * {self.n_envs} = {rollout}: "
                             f"allowed at most {ROLLOUT_STEPS_MAX} sections per iteration")
        if self.batch_size is not None and self.batch_size > rollout:
            raise ValueError(
                f"batch_size = {self.batch_size}: must be None or 1..n_steps*n_envs = {rollout}"
            )
        if self.policy != "transformer" and self.transformer_output_scale != 1.0:
            raise ValueError(f"transformer_output_scale = {self.transformer_output_scale}: "
                             f"only the transformer policy has it (policy = {self.policy!r})")
        if self.settings is not None and self.setting is not None:
            raise ValueError(f"setting = {self.setting} and settings = {list(self.settings)}: "
                             "give one setting or a multi-setting pool, not both")
        if self.seeds is not None and self.data_regime != "pool":
            raise ValueError(f"seeds = {list(self.seeds)}: an explicit trip pool needs "
                             "data_regime = 'pool'")
        if self.setting is not None and self.env_config.traffic.setting_index != self.setting:
            env = make_env_config(self.env_config, traffic__setting_index=self.setting)
            object.__setattr__(self, "env_config", env)  # the effective env config
        return self

    # --------------------------------------------------------------------------------
    @property
    def rollout_steps(self) -> int:
        """Sections per iteration, all envs together (n_steps × n_envs)."""
        return self.n_steps * self.n_envs

    @property
    def resolved_batch_size(self) -> int:
        """The minibatch in sections (``batch_size``, or the whole rollout)."""
        return self.batch_size or self.rollout_steps

    def run_key(self) -> dict[str, Any]:
        """The fields that decide what is learned (JSON types), normalised: a resumed run must
        have the same. Pool fields are None for ``data_regime="fresh"``; ``batch_size`` is
        resolved."""
        key = self.model_dump(mode="json", exclude=set(EXECUTION_FIELDS))
        key["batch_size"] = self.resolved_batch_size
        if self.data_regime != "pool" or self.seeds is not None:
            key["pool_size"] = key["pool_seed"] = None
        return key

    def pool_seeds(self) -> Any:
        """The pool's trip seeds (int64 array; for every setting of ``settings``), or None for
        the fresh regime."""
        import numpy as np

        from controllers.ppo.data import trip_pool

        if self.data_regime != "pool":
            return None
        if self.seeds is not None:
            return np.asarray(self.seeds, dtype=np.int64)
        return trip_pool(self.pool_size, self.pool_seed)

    @classmethod
    def from_file(cls, path: str | Path) -> TrainConfig:
        """Read a TOML or JSON file (by its suffix; ``train.json`` files of older runs too).

        Raises :class:`envs.config.ConfigError` naming the file and every bad field, its value
        and what is allowed (unknown keys too).
        """
        return load_train_config(path)

    def to_json(self) -> str:
        """The whole config as indented JSON (what ``train.json`` holds)."""
        return self.model_dump_json(indent=2)


def observation_shape(env_config: EnvConfig) -> tuple[int, int]:
    """(K, 14): the observation shape an env with this config produces."""
    return (int(env_config.history_length), len(STATE_FIELDS))


def resolve_env_config(env_config: EnvConfig | dict | None = None,
                       setting: int | None = None) -> EnvConfig:
    """The training env's config: ``env_config`` with ``traffic.setting_index = setting``.

    ``setting=None`` keeps the config's own setting (the default config has none).
    """
    cfg = make_env_config(env_config)
    if setting is not None:
        cfg = make_env_config(cfg, traffic__setting_index=int(setting))
    return cfg


_BOUNDS = ((Gt, "gt", "<"), (Ge, "ge", "<="), (Lt, "lt", "<"), (Le, "le", "<="))


def _allowed(name: str) -> str:
    """The allowed range of a top-level field, e.g. ``'allowed 0.0 < lr < 1.0'``."""
    info = TrainConfig.model_fields.get(name)
    if info is None:
        return ""
    lower, upper = "", ""
    for meta in info.metadata:
        for kind, attr, op in _BOUNDS:
            if isinstance(meta, kind):
                bound = getattr(meta, attr)
                if attr.startswith("g"):
                    lower = f"{bound} {op} "
                else:
                    upper = f" {op} {bound}"
    if not (lower or upper):
        return ""
    optional = " (or None)" if info.default is None else ""
    return f"allowed {lower}{name}{upper}{optional}"


def _format(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = [str(p) for p in e["loc"]]
        field = ".".join(loc)
        msg = "unknown field" if e["type"] == "extra_forbidden" else e["msg"]
        msg = msg.removeprefix("Value error, ")
        allowed = _allowed(loc[0]) if len(loc) == 1 else ""
        if allowed and allowed not in msg:
            msg = f"{msg}; {allowed}"
        if not loc:  # a model-level check names its own field
            lines.append(msg)
        else:
            lines.append(f"{field} = {e.get('input')!r}: {msg}")
    return "invalid training configuration:\n  " + "\n  ".join(lines)


def make_train_config(config: TrainConfig | dict | str | None = None,
                      **overrides: Any) -> TrainConfig:
    """A :class:`TrainConfig` from a config, a dict, a policy name or None, plus field keywords.

    ``make_train_config("lstm", iterations=30)`` is ``TrainConfig(policy="lstm",
    iterations=30)``; ``env_config`` may be an :class:`envs.config.EnvConfig`, a dict or None.
    Raises :class:`envs.config.ConfigError` naming every bad field, its value and what is
    allowed.
    """
    if config is None:
        data: dict[str, Any] = {}
    elif isinstance(config, TrainConfig):
        data = {k: getattr(config, k) for k in TrainConfig.model_fields}
    elif isinstance(config, str):
        data = {"policy": config}
    elif isinstance(config, dict):
        data = dict(config)
    else:
        raise ConfigError(f"config = {config!r}: expected a TrainConfig, a dict, a policy name "
                          "or None")
    data.update(overrides)
    if data.get("env_config") is None:
        data.pop("env_config", None)
    try:
        return TrainConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format(err)) from None


def load_train_config(path: str | Path) -> TrainConfig:
    """Read a training config file: TOML (``.toml``) or JSON (anything else, e.g. a run's
    ``train.json``, also one written before :class:`TrainConfig` existed).

    Older files hold only the run fields, with ``pool_size``/``pool_seed`` None for the fresh
    regime and ``batch_size`` resolved; the execution fields and the PPO coefficients added
    later (``ent_coef``, ``clip_range``, …) then take their defaults, which are what those runs
    used. Raises :class:`envs.config.ConfigError` naming the file, each bad field, its value
    and what is allowed.
    """
    data = load_config_file(path)
    if not isinstance(data, dict):
        raise ConfigError(f"training config file {str(path)!r}: expected a table / JSON object "
                          f"of TrainConfig fields, found {type(data).__name__}")
    for key in ("pool_size", "pool_seed"):
        if key in data and data[key] is None:
            del data[key]
    try:
        return make_train_config(data)
    except ConfigError as err:
        raise ConfigError(f"training config file {str(path)!r}: {err}") from None
