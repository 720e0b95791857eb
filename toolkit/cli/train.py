"""``sleepcruise train``: one PPO training run; its hyper-parameter flags are TrainConfig's
fields (:mod:`toolkit.cli.train_flags`), the rest (``--out``, ``--train-config``, ``--resume``,
``--config``) are stated here."""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Annotated, Any

import typer

from envs.config import ConfigError, load_config_file
from toolkit.cli.errors import fail
from toolkit.cli.options import ConfigOpt, env_config, int_list
from toolkit.cli.train_flags import LazyFlagsCommand, flag_fields, flag_parameter


def _check_device(device: str) -> None:
    """``--device``: cpu, cuda, cuda:N or mps, and available here (before training starts)."""
    import re

    if not re.fullmatch(r"cpu|cuda(:\d+)?|mps", device):
        fail(f"--device = {device!r}: allowed cpu, cuda, cuda:N or mps")
    if device == "cpu":
        return
    import torch

    if device == "mps":
        if not torch.backends.mps.is_available():
            fail("--device = 'mps': no MPS device on this machine; use --device cpu")
        return
    n = torch.cuda.device_count() if torch.cuda.is_available() else 0
    index = int(device.partition(":")[2] or 0)
    if index >= n:
        fail(f"--device = {device!r}: this machine has {n} CUDA device(s)"
             + ("; use --device cpu" if n == 0 else f"; allowed cuda:0..cuda:{n - 1}"))


def _train_base(train_config: Path | None, policy: str | None) -> dict[str, Any]:
    """The training fields of ``--train-config FILE`` (:meth:`TrainConfig.from_file`; a file
    without ``policy`` takes ``--policy``), as a dict the flags then override."""
    from controllers.ppo.config import TrainConfig, make_train_config

    if train_config is None:
        return {}
    raw = load_config_file(train_config)  # a missing or unreadable file: ConfigError, named
    if isinstance(raw, dict) and "policy" not in raw:
        if policy is None:
            fail(f"--train-config {train_config}: no 'policy' key; add one or give --policy")
        try:
            cfg = make_train_config({**raw, "policy": policy})
        except ConfigError as err:
            fail(f"training config file {str(train_config)!r}: {err}")
    else:
        cfg = TrainConfig.from_file(train_config)
    return {k: getattr(cfg, k) for k in (*raw, "policy") if k in TrainConfig.model_fields}


def train_cmd(
    out: Annotated[Path, typer.Option(help="run folder (train.json, logs/ with TensorBoard "
                                      "events, checkpoints, model/)")],
    train_config: Annotated[Path | None, typer.Option(
        "--train-config", help="training config file (TOML/JSON) of TrainConfig fields, e.g. "
        "a run's train.json; the flags below override it")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="continue from the last checkpoint "
                                         "(the settings must match the run's train.json)")
                      ] = False,
    config: ConfigOpt = None,
    **flags: Any,
) -> None:
    """Train a PPO aggressiveness policy (paper §IV–V); the registry loads it as ppo-POLICY:OUT.

    Hyper-parameters come from --train-config FILE (if given), then the flags; TensorBoard
    logs go to OUT/logs/ (tensorboard --logdir OUT/logs)."""
    from controllers.ppo.config import make_train_config

    setting, settings = flags.pop("setting", None), flags.pop("settings", None)
    fields = _train_base(train_config, flags.get("policy"))
    fields.update({k: v for k, v in flags.items() if v is not None})
    if setting is not None and settings is not None:
        fail("--setting and --settings: give one setting or a multi-setting pool, not both")
    if setting is not None:
        fields.update(setting=setting, settings=None)
    if settings is not None:
        fields.update(settings=int_list(settings, "--settings"), setting=None)
    if config is not None:
        fields["env_config"] = env_config(config)
    if "policy" not in fields:
        fail("--policy is required (lstm | transformer | mlp), or a --train-config file "
             "with a 'policy' key")
    try:
        train_config_obj = make_train_config(**fields)
    except ConfigError as err:
        fail(str(err).replace("invalid training configuration:",
                              "invalid training configuration (flags / --train-config):"))
    _check_device(train_config_obj.device)
    from controllers.ppo.train import train

    try:
        model_dir = train(train_config_obj, out, resume=resume, progress=True)
    except FileExistsError:
        fail(f"--out {out} already holds a training run (train.json): pass --resume to "
             "continue it, or choose another --out")
    typer.echo(f"model: {model_dir}  (use it as ppo-{train_config_obj.policy}:{out}; "
               f"TensorBoard: tensorboard --logdir {out}/logs)")


def full_train_command() -> Any:
    """:func:`train_cmd` with its whole signature: ``--out``, ``--policy``,
    ``--train-config``, the other TrainConfig flags, ``--resume``, ``--config``."""
    own = {n: p.replace(kind=inspect.Parameter.KEYWORD_ONLY)
           for n, p in inspect.signature(train_cmd).parameters.items()}
    fields = flag_fields()
    ordered = [own["out"], *(flag_parameter(n) for n in fields[:1]), own["train_config"],
               *(flag_parameter(n) for n in fields[1:]), own["resume"], own["config"]]
    train_cmd.__signature__ = inspect.Signature(ordered)  # type: ignore[attr-defined]
    return train_cmd


class TrainCommand(LazyFlagsCommand):
    """``train``, its TrainConfig flags built when it is parsed or its help shown."""

    full_command = staticmethod(full_train_command)


def train_stub() -> None:
    ...  # carries train's name and help in the app; TrainCommand swaps in train_cmd


train_stub.__doc__ = train_cmd.__doc__
