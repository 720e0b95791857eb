"""Families ``ppo-lstm``, ``ppo-transformer``, ``ppo-mlp``: PPO's hyper-parameters
(:class:`controllers.ppo.config.TrainConfig`); the paper's observation, action and reward
stay fixed, and so does the network (TrainConfig has no width to tune).

A trial trains on the ``train`` split (its settings × its seeds as a fixed pool of trips,
data regime ``pool``) in stages of ``eval_every`` iterations (:func:`controllers.ppo.train.train`
resumes a run, ``iterations`` may grow); after each stage the agent drives the study's
validation trips and the mean return is reported to the pruner, so a poor trial stops early.
Its CPU time, training included, is the trial's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from controllers.ppo.config import (
    ITERATIONS_MAX,
    N_ENVS_MAX,
    N_EPOCHS_MAX,
    N_STEPS_MAX,
)
from toolkit.tuning.families import Family, FamilyOptions, TrialContext
from toolkit.tuning.space import Choice, Float, Int, Space, as_space
from toolkit.tuning.trips import score_spec, train_trips


class PpoTuneOptions(FamilyOptions):
    """The PPO families' own options (``--option KEY=VALUE``): the schedule is the paper's
    unless changed; they are the same for every trial of a study."""

    iterations: int = Field(2000, ge=1, le=ITERATIONS_MAX,
                            description="PPO iterations per trial (paper: 2000)")
    eval_every: int = Field(500, ge=1, le=ITERATIONS_MAX,
                            description="iterations between validation evaluations (pruning)")
    n_steps: int = Field(20, ge=1, le=N_STEPS_MAX,
                         description="sections per env per iteration (paper: 20)")
    n_envs: int = Field(1, ge=1, le=N_ENVS_MAX, description="parallel training envs")


def _space(policy: str) -> Space:
    params = [
        Float("lr", 1e-5, 1e-3, log=True, limits=(1e-7, 0.5), help="Adam learning rate"),
        Int("n_epochs", 2, 20, limits=(1, N_EPOCHS_MAX), help="passes over each rollout"),
        Choice("batch_size", (5, 10, 20),
               help="minibatch in sections (at most n_steps × n_envs)"),
        Float("gamma", 0.9, 0.999, limits=(0.5, 1.0), help="discount γ"),
        Float("gae_lambda", 0.8, 1.0, limits=(0.0, 1.0), help="GAE λ"),
        Float("clip_range", 0.05, 0.4, limits=(0.01, 1.0), help="PPO clip range"),
        Float("ent_coef", 1e-6, 1e-2, log=True, limits=(1e-9, 1.0),
              help="entropy bonus coefficient"),
        Float("log_std_init", -3.0, -0.5, limits=(-20.0, 5.0),
              help="initial log σ of the Gaussian policy"),
    ]
    if policy == "transformer":
        params.append(Float("transformer_output_scale", 0.03, 1.0, log=True,
                            limits=(1e-3, 1.0), help="factor on the extractor's output"))
    return as_space(params, f"ppo-{policy}")


def train_config(policy: str, params: dict[str, Any], options: PpoTuneOptions, seed: int,
                 env_config: Any = None, iterations: int | None = None) -> dict[str, Any]:
    """The TrainConfig fields of one trial: the train split's trips, the options' schedule,
    the trial's parameters, ``seed`` (the study's)."""
    settings, seeds = train_trips()
    data = {
        "policy": policy, "iterations": iterations or options.iterations,
        "n_steps": options.n_steps, "n_envs": options.n_envs,
        "settings": list(settings), "data_regime": "pool", "seeds": list(seeds),
        "seed": int(seed), "checkpoint_every": min(options.eval_every, options.iterations),
        "keep_checkpoints": 1, "num_threads": 1, **params,
    }
    if env_config is not None:
        data["env_config"] = env_config
    return data


def default_point(policy: str, options: PpoTuneOptions) -> dict[str, Any]:
    """TrainConfig's defaults (the paper's PPO) of the space's parameters; the minibatch
    default (the whole rollout) as its number of sections."""
    from controllers.ppo.config import TrainConfig

    fields = TrainConfig.model_fields
    point = {name: fields[name].default for name in _space(policy).names}
    if point["batch_size"] is None:
        point["batch_size"] = options.n_steps * options.n_envs
    return point


def policy_of(family: str) -> str:
    """The network of a PPO family's name (``ppo-lstm`` → ``lstm``); ValueError for any other
    family."""
    policy = family.removeprefix("ppo-")
    if family == policy or policy not in ("lstm", "transformer", "mlp"):
        raise ValueError(f"family {family!r}: not a PPO family (allowed ppo-lstm, "
                         "ppo-transformer, ppo-mlp)")
    return policy


def stages(options: PpoTuneOptions) -> list[int]:
    """The iteration counts after which a trial is evaluated (the last is ``iterations``)."""
    every, total = options.eval_every, options.iterations
    return [*range(every, total, every), total]


def _family(policy: str) -> Family:
    name = f"ppo-{policy}"

    def spec(params: dict[str, Any], options: Any, run_dir: Path | None = None) -> str:
        if run_dir is None:
            raise ValueError(f"{name}: a tuned point is an agent; train it first (--final)")
        return f"{name}:{Path(run_dir).resolve()}"

    def check(space: Space, options: Any) -> None:
        from controllers.ppo.config import make_train_config

        for point in space.corners():
            try:
                make_train_config(train_config(policy, point, options, 0))
            except ValueError as err:
                raise ValueError(f"--space/--option of {name}: {err}") from None

    def run(ctx: TrialContext, run_dir: Path) -> float:
        from controllers.ppo.config import make_train_config
        from controllers.ppo.train import train

        cfg = make_train_config(train_config(policy, ctx.params, ctx.options, ctx.seed,
                                             ctx.env_config))
        value = float("nan")
        schedule = list(stages(ctx.options))
        for i, it in enumerate(schedule):
            train(cfg, run_dir, resume=True, progress=False, iterations=it)
            returns = score_spec(spec(ctx.params, ctx.options, run_dir), ctx.trips,
                                 ctx.objective, ctx.env_config)
            value = float(np.mean(returns))
            ctx.extra["returns"] = returns
            ctx.report(it, value, last=i == len(schedule) - 1)
        return value

    def score(ctx: TrialContext) -> float:
        return run(ctx, ctx.work_dir / "run")

    def final(ctx: TrialContext) -> dict[str, Any]:
        run_dir = ctx.work_dir / "run"
        value = run(ctx, run_dir)
        return {"value": value, "spec": spec(ctx.params, ctx.options, run_dir)}

    def config(params: dict[str, Any], options: Any, seed: int) -> dict[str, Any]:
        return train_config(policy, params, options, seed)

    def defaults(options: Any) -> dict[str, Any]:
        return default_point(policy, options)

    return Family(
        name=name, description=f"PPO with the {policy} extractor: learning rate, epochs, "
        "minibatch, γ, GAE λ, clip range, entropy coefficient, initial log σ"
        + (", output scale" if policy == "transformer" else ""),
        space=_space(policy), options=PpoTuneOptions, score=score, spec=spec, check=check,
        final=final, config=config, defaults=defaults,
    )


FAMILIES = tuple(_family(policy) for policy in ("lstm", "transformer", "mlp"))
