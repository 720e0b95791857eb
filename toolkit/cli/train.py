"""``sleepcruise train``: one PPO training run, or a population of runs of one network trained
together in one process (``--each-seed`` / ``--each-setting``,
:func:`controllers.ppo.population.train_population`); its hyper-parameter flags are
TrainConfig's fields (:mod:`toolkit.cli.train_flags`), the rest (``--out``,
``--train-config``, ``--each-seed``, ``--each-setting``, ``--resume``, ``--config``,
``--map``, ``--objective``, ``--wake-penalty``) are stated here."""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Annotated, Any

import typer

from envs.config import ConfigError, load_config_file
from toolkit.cli.errors import fail, one_line
from toolkit.cli.options import (
    DEFAULT_MAP,
    ConfigOpt,
    MapOpt,
    env_config,
    int_list,
    map_line,
    sets_map,
    with_map,
)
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


#: What ``--objective`` sets besides ``reward.objective``: the wake-up's ``sleep.on_wake``
#: (the paper's return ends the episode at a wake-up; the whole-route objective prices each
#: wake-up and drives on).
OBJECTIVE_ON_WAKE = {"paper": "terminate", "whole_route": "continue"}


def _training_env(config: Path | None, train_config: Path | None, base: Any,
                  map_flag: str | None) -> Any:
    """The training env config: ``--config FILE``'s (else the ``--train-config`` file's
    ``env_config``, else EnvConfig's defaults) on the map of ``--map`` (the flag, else the
    file's map if it sets one, else the reproduction's)."""
    from envs.config import make_env_config

    if config is not None:
        return env_config(config, map_flag)
    keeps = False
    if train_config is not None:
        raw = load_config_file(train_config)  # read (and checked) by _train_base already
        keeps = sets_map(raw.get("env_config"))
    return with_map(make_env_config(base), map_flag, keeps)


def _objective_env(env: Any, objective: str | None, wake_penalty: float | None) -> Any:
    """``env`` with ``--objective`` (``reward.objective`` and its ``sleep.on_wake``,
    :data:`OBJECTIVE_ON_WAKE`) and ``--wake-penalty`` (``reward.wake_penalty``, priced by the
    whole-route objective only) applied; a bad value exits 2 naming the flag."""
    from envs.config import make_env_config

    if objective is None and wake_penalty is None:
        return env
    data = env.model_dump(mode="json")
    if objective is not None:
        if objective not in OBJECTIVE_ON_WAKE:
            fail(f"--objective = {objective!r}: allowed {', '.join(OBJECTIVE_ON_WAKE)}")
        data["reward"]["objective"] = objective
        data["sleep"]["on_wake"] = OBJECTIVE_ON_WAKE[objective]
    if wake_penalty is not None:
        if data["reward"]["objective"] != "whole_route":
            fail(f"--wake-penalty = {wake_penalty:g}: only the whole_route objective prices a "
                 f"wake-up (this run's is {data['reward']['objective']!r}); add --objective "
                 "whole_route")
        data["reward"]["wake_penalty"] = wake_penalty
    try:
        return make_env_config(data)
    except ConfigError as err:
        flag = "--wake-penalty" if wake_penalty is not None else "--objective"
        value = wake_penalty if wake_penalty is not None else objective
        fail(f"{flag} = {value!r}: {one_line(str(err))}")


#: The population flags: option name → the TrainConfig field each member gets one value of.
POPULATION_FLAGS = {"--each-seed": "seed", "--each-setting": "setting"}


def _population_axes(each_seed: str | None, each_setting: str | None,
                     flags: dict[str, Any]) -> dict[str, list[int]]:
    """``{"seed": [...], "setting": [...]}`` of the population flags given (empty: a single
    run); a flag that clashes with its single-valued one, or a bad list, exits 2 naming it."""
    axes: dict[str, list[int]] = {}
    if each_seed is not None:
        if flags.get("seed") is not None:
            fail(f"--seed {flags['seed']} and --each-seed {each_seed}: give one training seed "
                 "or one member per seed, not both")
        axes["seed"] = int_list(each_seed, "--each-seed")
    if each_setting is not None:
        for single in ("setting", "settings"):
            if flags.get(single) is not None:
                fail(f"--{single} {flags[single]} and --each-setting {each_setting}: "
                     "--each-setting trains one member per setting; give it or "
                     f"--{single}, not both")
        axes["setting"] = int_list(each_setting, "--each-setting")
    return axes


def _population_members(base: Any, axes: dict[str, list[int]],
                        texts: dict[str, str]) -> list[Any]:
    """One :class:`MemberSpec` per (setting, seed) of ``axes`` (settings outer), named by
    :func:`~controllers.ppo.population.member_name`; a value TrainConfig refuses exits 2
    naming the flag."""
    import re
    from itertools import product

    from controllers.ppo.config import make_train_config
    from controllers.ppo.population import MemberSpec, member_name

    flag_of = {f: n for n, f in POPULATION_FLAGS.items()}
    vary = [f for f in ("setting", "seed") if f in axes]
    members = []
    for values in product(*(axes[f] for f in vary)):
        change = dict(zip(vary, values, strict=True))
        if "setting" in change:
            change["settings"] = None
        try:
            cfg = make_train_config(base, **change)
        except ConfigError as err:
            bad = ", ".join(f"{f} {v}" for f, v in zip(vary, values, strict=True))
            flags = " / ".join(f"{flag_of[f]} = {texts[f]!r}" for f in vary)
            why = re.sub(r"invalid (training )?configuration:\s*", "", str(err)).strip()
            fail(f"{flags}: the member with {bad}: {why}")
        members.append(MemberSpec(member_name(cfg, vary), cfg))
    return members


def _train_population(members: list[Any], out: Path, resume: bool, texts: dict[str, str]
                      ) -> None:
    """Train ``members`` into ``out`` and print each member's controller spec."""
    from controllers.ppo.population import check_members, train_population
    from controllers.ppo.population.trainer import POPULATION_JSON
    from controllers.ppo.train import TRAIN_JSON

    flags = " ".join(f"{n} {texts[f]}" for n, f in POPULATION_FLAGS.items() if f in texts)
    try:
        check_members(members)
    except ValueError as err:
        fail(f"{flags}: these members cannot train as one population: {err}")
    if (out / TRAIN_JSON).is_file():
        fail(f"--out {out} holds a single training run ({TRAIN_JSON}); a population needs "
             "its own folder: choose another --out")
    try:
        train_population(members, out, resume=resume, progress=True)
    except FileExistsError:
        if (out / POPULATION_JSON).is_file():
            fail(f"--out {out} already holds a population ({POPULATION_JSON}): pass --resume "
                 "to continue it, or choose another --out")
        held = [m.name for m in members if (out / m.name / TRAIN_JSON).is_file()]
        fail(f"--out {out}: member folder(s) {held} already hold training runs "
             f"({TRAIN_JSON}) of no population: choose another --out")
    except ValueError as err:
        if not (resume and str(err).startswith("resume in")):
            raise
        fail(f"--resume in --out {out}: {flags} and the other flags must be those the "
             f"population was started with ({POPULATION_JSON}): {err}")
    policy = members[0].config.policy
    typer.echo(f"population of {len(members)} in {out} ({POPULATION_JSON}, checkpoints/; "
               f"TensorBoard: tensorboard --logdir {out})")
    for m in members:
        typer.echo(f"{m.name}: ppo-{policy}:{out / m.name}")


def _population_member(run: Path) -> bool:
    """``run`` is a member folder of the population in its parent folder."""
    import json

    from controllers.ppo.population.trainer import POPULATION_JSON

    record = run.parent / POPULATION_JSON
    try:
        members = json.loads(record.read_text()).get("members", [])
    except (OSError, ValueError, AttributeError):
        return False
    return any(isinstance(m, dict) and m.get("name") == run.name for m in members)


def train_cmd(
    out: Annotated[Path, typer.Option(help="run folder (train.json, logs/ with TensorBoard "
                                      "events, checkpoints, model/); with --each-seed / "
                                      "--each-setting the population's folder "
                                      "(population.json, checkpoints/, one run folder per "
                                      "member: OUT/seed2, OUT/setting5, OUT/setting5-seed2)")],
    train_config: Annotated[Path | None, typer.Option(
        "--train-config", help="training config file (TOML/JSON) of TrainConfig fields, e.g. "
        "a run's train.json; the flags below override it")] = None,
    each_seed: Annotated[str | None, typer.Option(
        "--each-seed", help="a population: one member per training seed (each member's "
        "--seed), e.g. 0-2 or 0,3,5, trained together in one process into OUT/seed<k>; not "
        "the trip pool's `seeds` of a --train-config file; instead of --seed")] = None,
    each_setting: Annotated[str | None, typer.Option(
        "--each-setting", help="a population: one member per traffic setting (each member's "
        "--setting), e.g. 0,5,7 or 0-4, into OUT/setting<k> (with --each-seed: "
        "OUT/setting<k>-seed<s>, settings × seeds); unlike --settings, which trains ONE "
        "agent on a pool mixing those settings; instead of --setting / --settings")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="continue from the last checkpoint "
                                         "(the settings must match the run's train.json; a "
                                         "population: the same members and flags)")
                      ] = False,
    config: ConfigOpt = None,
    map_kind: MapOpt = DEFAULT_MAP,
    objective: Annotated[str | None, typer.Option(
        "--objective", metavar="OBJECTIVE",
        help="what the agent is trained for (the training env's reward.objective): paper, the "
        "paper's return (a wake-up ends the episode: sleep.on_wake = terminate) or "
        "whole_route (every wake-up costs --wake-penalty and the trip drives on to the "
        "route's end: sleep.on_wake = continue); default: the --config / --train-config "
        "file's, else paper")] = None,
    wake_penalty: Annotated[float | None, typer.Option(
        "--wake-penalty", metavar="FLOAT",
        help="whole_route objective: the price of one wake-up, in on-time sections of reward "
        "(reward.wake_penalty, 0..100; default: the file's, else 1.5)")] = None,
    **flags: Any,
) -> None:
    """Train a PPO aggressiveness policy (paper §IV–V); the registry loads it as ppo-POLICY:OUT.

    Hyper-parameters come from --train-config FILE (if given), then the flags; TensorBoard
    logs go to OUT/logs/ (tensorboard --logdir OUT/logs). --each-seed / --each-setting train a
    population of one network (one member per seed / setting, in one process), each member
    loadable as ppo-POLICY:OUT/MEMBER."""
    from controllers.ppo.config import make_train_config

    axes = _population_axes(each_seed, each_setting, flags)
    texts = {f: t for f, t in (("seed", each_seed), ("setting", each_setting)) if t is not None}
    setting, settings = flags.pop("setting", None), flags.pop("settings", None)
    fields = _train_base(train_config, flags.get("policy"))
    fields.update({k: v for k, v in flags.items() if v is not None})
    if setting is not None and settings is not None:
        fail("--setting and --settings: give one setting or a multi-setting pool, not both")
    if setting is not None:
        fields.update(setting=setting, settings=None)
    if settings is not None:
        fields.update(settings=int_list(settings, "--settings"), setting=None)
    env = _training_env(config, train_config, fields.get("env_config"), map_kind)
    fields["env_config"] = _objective_env(env, objective, wake_penalty)
    if "policy" not in fields:
        fail("--policy is required (lstm | transformer | mlp), or a --train-config file "
             "with a 'policy' key")
    try:
        train_config_obj = make_train_config(**fields)
    except ConfigError as err:
        fail(str(err).replace("invalid training configuration:",
                              "invalid training configuration (flags / --train-config):"))
    _check_device(train_config_obj.device)
    typer.echo(map_line(train_config_obj.env_config))
    if axes:
        _train_population(_population_members(train_config_obj, axes, texts), out, resume,
                          texts)
        return
    from controllers.ppo.population.trainer import POPULATION_JSON
    from controllers.ppo.train import train

    if (out / POPULATION_JSON).is_file():
        fail(f"--out {out} holds a population ({POPULATION_JSON}): give the --each-seed / "
             "--each-setting it was started with (and --resume), or choose another --out")
    if resume and _population_member(out):
        fail(f"--out {out} is a member of the population in {out.parent} "
             f"({POPULATION_JSON}): resume the population (--out {out.parent} with the "
             "--each-seed / --each-setting it was started with, and --resume)")
    try:
        model_dir = train(train_config_obj, out, resume=resume, progress=True)
    except FileExistsError:
        fail(f"--out {out} already holds a training run (train.json): pass --resume to "
             "continue it, or choose another --out")
    typer.echo(f"model: {model_dir}  (use it as ppo-{train_config_obj.policy}:{out}; "
               f"TensorBoard: tensorboard --logdir {out}/logs)")


def full_train_command() -> Any:
    """:func:`train_cmd` with its whole signature: ``--out``, ``--policy``,
    ``--train-config``, the other TrainConfig flags, ``--each-seed``, ``--each-setting``,
    ``--resume``, ``--config``, ``--map``, ``--objective``, ``--wake-penalty``."""
    own = {n: p.replace(kind=inspect.Parameter.KEYWORD_ONLY)
           for n, p in inspect.signature(train_cmd).parameters.items()}
    fields = flag_fields()
    ordered = [own["out"], *(flag_parameter(n) for n in fields[:1]), own["train_config"],
               *(flag_parameter(n) for n in fields[1:]), own["each_seed"], own["each_setting"],
               own["resume"], own["config"], own["map_kind"], own["objective"],
               own["wake_penalty"]]
    train_cmd.__signature__ = inspect.Signature(ordered)  # type: ignore[attr-defined]
    return train_cmd


class TrainCommand(LazyFlagsCommand):
    """``train``, its TrainConfig flags built when it is parsed or its help shown."""

    full_command = staticmethod(full_train_command)


def train_stub() -> None:
    ...  # carries train's name and help in the app; TrainCommand swaps in train_cmd


train_stub.__doc__ = train_cmd.__doc__
