"""Who is compared: the paper's baselines, the tuned constant baseline, the registered
optional families (MPCs), the trained agents and the clairvoyant bound."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from analysis import labels
from envs.io import atomic_write_text
from toolkit.repro import options, training
from toolkit.repro.options import ReproOptions

#: The paper's baselines (§V-B): fixed levels 2 and 8 and the random level.
PAPER_BASELINES = ("actn:2", "actn:8", "rand")


#: Extra controllers joined when their family is registered: family → (spec, in --quick?).
#: The nonlinear MPC costs ~3 ms a control step (≈ 30 s a trip), so quick runs leave it out.
OPTIONAL = {"mpc-osqp": ("mpc-osqp:level=5", True), "mpc-casadi": ("mpc-casadi:level=5", False)}


#: The clairvoyant bound (controllers/oracle.py): every controller's regret is measured
#: against it; it sees the trip's future and is labelled so.
ORACLE_SPEC = "Bound-clairvoyant=oracle"
#: The bound under each objective (label → spec): the paper's return (:data:`ORACLE_SPEC`),
#: the whole-route objective (envs.gym.reward) and the least late sequence that never wakes
#: the infant. The paper-scale run joins all three (the regrets under both objectives and
#: the bound's own lateness), the quick run the first only.
BOUND_SPECS: dict[str, str] = {
    "Bound-clairvoyant": "oracle",
    "Bound-whole_route": "oracle:objective=whole_route",
    "Bound-late": "oracle:objective=late",
}


def bound_specs(quick: bool) -> list[str]:
    """The labelled specs of the bounds a run joins (:data:`BOUND_SPECS`; quick: the
    paper's return's only)."""
    items = list(BOUND_SPECS.items())[: 1 if quick else None]
    return [f"{label}={spec}" for label, spec in items]


#: The trained agents that join the comparison (Fig. 3's seed-0 runs), when on disk,
#: with their controller labels.
AGENT_POLICIES = {"lstm": "LSTM", "transformer": "TF"}


#: Training-seed labels live in :mod:`analysis.labels` (re-exported here under the same
#: names): ``SEED_TAG``, :func:`seed_label`, :func:`seed_of_label`.
SEED_TAG = labels.SEED_TAG
seed_label = labels.seed_label
seed_of_label = labels.seed_of_label


def controllers(
    extra: Sequence[str] | None = None,
    results: Path | None = None,
    quick: bool = False,
    best_fixed: str | None = None,
    seeds: int = 1,
) -> list[str]:
    """The paper's baselines, the tuned constant baseline ``best_fixed`` (a spec, from
    :func:`best_fixed_spec`) if given, every registered optional family, and the agents
    trained by :func:`~toolkit.repro.fig3.fig3` in ``results`` (if any; Fig. 3's training
    seeds ``0 .. seeds - 1`` each its own row, :func:`seed_label`), then ``extra`` specs not
    already listed."""
    from controllers.registry import available

    names = available()
    specs = list(PAPER_BASELINES)
    if best_fixed is not None:
        specs.append(best_fixed)
    for family, (spec, in_quick) in OPTIONAL.items():
        if family in names and (in_quick or not quick):
            specs.append(spec)
    if results is not None:
        for policy, label in AGENT_POLICIES.items():
            for seed in range(seeds):
                run = training.run_dir(results, policy, seed)
                if training.model_json(run).is_file():
                    specs.append(f"{seed_label(label, seed)}=ppo-{policy}:{run}")
    for spec in extra or []:
        if spec not in specs:
            specs.append(spec)
    return specs


def drive_once(specs: Sequence[str]) -> tuple[list[str], dict[str, str]]:
    """The entries of ``specs`` to drive, and the aliases: an entry that names the same
    controller as one before it (the tuned constant baseline when its level is a paper
    baseline's, ``BestFixed2=actn:2`` beside ``actn:2``) is driven once, and ``aliases``
    maps its label to the driven entry's label. The runner drives a controller on a trip
    deterministically (every seed comes from the trip), so the alias's rows
    (:func:`with_aliases`) are what a second drive would give, bit for bit."""
    from controllers.registry import split_label
    from toolkit.runner import canonical_spec

    driven: list[str] = []
    first: dict[tuple, str] = {}
    aliases: dict[str, str] = {}
    for entry in specs:
        canon = canonical_spec(entry)
        if canon in first:
            aliases[split_label(entry)[0]] = split_label(first[canon])[0]
        else:
            first[canon] = entry
            driven.append(entry)
    return driven, aliases


def with_aliases(results: pd.DataFrame, specs: Sequence[str],
                 aliases: dict[str, str]) -> pd.DataFrame:
    """``results`` (driven by :func:`drive_once`'s entries) with each alias's rows: its
    source's rows under the alias's label, every controller's rows in the order of
    ``specs``."""
    from controllers.registry import split_label

    if not aliases:
        return results
    frames = []
    for entry in specs:
        label = split_label(entry)[0]
        source = aliases.get(label, label)
        frames.append(results[results["controller"] == source].assign(controller=label))
    listed = {split_label(e)[0] for e in specs}
    frames.append(results[~results["controller"].isin(listed)])
    return pd.concat(frames, ignore_index=True)


def best_fixed_spec(opts: ReproOptions) -> str:
    """Tune (or reuse, from ``<results_dir>/tune_fixed``) the constant baseline on the scale's
    ``train`` trips; its labelled spec ``BestFixed<k>=actn:<k>``. Writes ``tune_fixed.csv``."""
    from toolkit import protocol

    scaled = options.scale(opts.quick, opts.map_kind)
    level, table = protocol.tune_fixed_level(
        scaled["tune"], opts.results_dir / "tune_fixed", env_config=scaled["env"],
        workers=opts.workers, progress=True)
    atomic_write_text(opts.results_dir / "tune_fixed.csv", table.to_csv(index=False))
    return protocol.best_fixed_spec(level)


def oracle_label() -> str:
    """The bound's controller label in the results (:data:`ORACLE_SPEC`)."""
    from controllers.registry import split_label

    return split_label(ORACLE_SPEC)[0]
