"""The stage runner: the stages of ``sleepcruise repro`` (:func:`stage_names`, the default
set, and the opt-in ones, :data:`OPT_IN_STAGES`), checked before any work
(:func:`check_request`), the agents they need trained up front (:func:`pending_training`),
then run in order (:func:`run`)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from analysis.claims import print_claims
from toolkit.repro import (
    fig3,
    figures,
    lineup,
    options,
    protocols,
    regret,
    results,
    tables,
    training,
)
from toolkit.repro.options import Fig3Options, ReproOptions
from toolkit.repro.protocols import PROTOCOLS


def _fig3_in_run(opts: ReproOptions) -> list[Path]:
    result = fig3.fig3(opts.fig3_options(out=opts.results_dir, reuse=True))
    return [*(Path(p) for p in result["figures"]), opts.results_dir / "fig3_convergence.json"]


#: Figure name → maker, in the order :func:`run` makes them. fig3 trains (or reuses) the
#: agents that then join figures 4–6.
FIGURES: dict[str, Callable[[ReproOptions], list[Path]]] = {
    "fig3": _fig3_in_run,
    "fig4": figures.fig4,
    "fig5": figures.fig5,
    "fig6": figures.fig6,
    "reward": figures.fig_reward,
    "route": figures.fig_route,
    "timeseries": figures.fig_timeseries,
    "regret": regret.fig_regret,
}


#: Stages that only print (they write no file): ``claims`` (the paper's claims from the
#: results table) and ``protocols`` (each non-``generalisation`` protocol's own table).
PRINT_STAGES = ("claims", "protocols")


#: Stages that need the main results table (the comparison runs, or resumes, for them).
RESULTS_STAGES = ("fig4", "fig5", "fig6", "timeseries", "regret", "claims")


#: Stages run only when named, never by default (the default reproduction is unchanged):
#: ``budget``, the equal-budget verdict (:func:`toolkit.repro.budget.run_budget`: each family
#: tuned with the same CPU hours, the winners on the held-out trips, RL vs MPC).
OPT_IN_STAGES = ("budget",)


def stage_names() -> list[str]:
    """The default stages (what :func:`run` runs when none is named), in the order it runs
    them; the opt-in ones (:data:`OPT_IN_STAGES`) are not among them."""
    return [*FIGURES, *PRINT_STAGES]


def all_stage_names() -> list[str]:
    """Every stage :func:`run` knows: the default ones, then the opt-in ones."""
    return [*stage_names(), *OPT_IN_STAGES]


def quick_description() -> str:
    """What ``--quick`` shortens, read from :func:`~toolkit.repro.options.scale` and
    :class:`~toolkit.repro.options.Fig3Options`."""
    scaled = options.scale(True)
    seeds, iterations, _ = Fig3Options(quick=True).resolved()
    km = scaled["env"]["route"]["length_m"] / 1000.0
    casadi = "" if lineup.OPTIONAL["mpc-casadi"][1] else ", no nonlinear MPC"
    return (f"routes {km:g} km, results on {len(scaled['settings'])} test settings × "
            f"{len(scaled['seeds'])} seeds ({scaled['cloud_trips']} trips in Fig. 4), the constant "
            f"baseline tuned on {scaled['tune'].n_trips} trips, PPO agents {iterations} iterations "
            f"× {seeds} seeds{casadi}")


def check_request(names: Sequence[str] | None, protocols: Sequence[str]) -> list[str]:
    """The stages to run (default: the default set, :func:`stage_names`; an opt-in stage only
    when named); ValueError naming unknown stages or protocols — checked before any work
    starts."""
    names = list(names or stage_names())
    unknown = [f for f in names if f not in all_stage_names()]
    if unknown:
        raise ValueError(f"unknown figure(s) {unknown}; available: {stage_names()} and, "
                         f"only when named, {list(OPT_IN_STAGES)}")
    bad = [p for p in protocols if p not in PROTOCOLS]
    if bad:
        raise ValueError(f"unknown protocol(s) {bad}; available: {list(PROTOCOLS)}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"figure(s) {dup} named more than once")
    return names


def pending_training(opts: ReproOptions, names: Sequence[str]) -> list[training.TrainJob]:
    """Every agent the stages ``names`` will train (and not reuse): Fig. 3's runs when fig3
    is named, the protocols' agents when a stage needs the results or ``protocols``.
    A run folder that already holds its final model (a shipped agent copied in by
    :func:`~toolkit.repro.training.reuse_shipped`, or a finished run) is no job;
    :func:`~toolkit.repro.training.train_in_parallel` groups the jobs into populations
    (:func:`~toolkit.repro.training.plan_training`: Fig. 3's pending seeds of a policy)."""
    jobs: list[training.TrainJob] = []
    t = training.ppo_train()
    if "fig3" in names:
        f3 = opts.fig3_options(out=opts.results_dir, reuse=True)
        seeds, iterations, _ = f3.resolved()
        for policy in f3.policies:
            for seed in range(seeds):
                run = training.run_dir(f3.out, policy, seed)
                if seed == 0 and not (opts.retrain or opts.quick):
                    training.reuse_shipped(
                        training.SHIPPED_PAPER_NAME, policy, run,
                        training.agent_config(policy, iterations=iterations, seed=0, opts=f3))
                final = run / t.MODEL_DIR / t.MODEL_JSON
                if not (final.is_file()
                        and json.loads(final.read_text()).get("iterations") == iterations):
                    jobs.append(training.TrainJob(policy, run, iterations, seed,
                                         (run / t.TRAIN_JSON).is_file(), f3))
    needs_results = any(n in RESULTS_STAGES for n in names)
    for protocol in opts.protocols:
        # generalisation agents join the main results; the other protocols have own tables
        if not (needs_results if protocol == "generalisation" else "protocols" in names):
            continue
        iterations = opts.agent_iterations or opts.fig3_options().resolved()[1]
        agents = protocols.protocol_agents(protocol, opts.results_dir, opts.quick,
                                           opts.agent_policies,
                                           protocols.agent_seeds(opts, protocol))
        if protocol == "generalisation":
            training.reuse_shipped_agents(opts, agents, iterations)
        for a in agents:
            if not training.model_json(a.run).is_file() or json.loads(
                    training.model_json(a.run).read_text()).get("iterations") != iterations:
                jobs.append(training.TrainJob(a.policy, a.run, iterations, a.seed, True,
                                     opts.fig3_options(),
                                     tuple(sorted(a.overrides.items()))))
    return jobs


def run(opts: ReproOptions, names: Sequence[str] | None = None) -> list[Path]:
    """Run the named stages (default: all of the default set, :func:`stage_names`) and
    nothing else; return the files written.

    Each figure stage prints the paths it wrote (Fig. 3 prints its own report); the paper's
    claims with their CIs are printed when a stage built the results table (fig4, fig5,
    fig6, timeseries) or ``claims`` is named; ``protocols`` (in the default run) prints each
    of ``opts.protocols`` other than ``generalisation`` (which joins the main table) as its
    own table (:func:`~toolkit.repro.protocols.ensure_protocol_results`). ``fig3``,
    ``reward`` and ``route`` alone run no evaluation. ``budget`` (opt-in, run last) is the
    equal-budget verdict (:mod:`toolkit.repro.budget`); alone it writes no ``timing.json``
    of the main run (its own times are in ``budget/budget.json``). Unknown names or
    protocols: SystemExit before any work.
    """
    default = not names
    try:
        names = check_request(names, opts.protocols)
        if default and not opts.oracle:  # the default stages without the bound: no regret
            names = [n for n in names if n != "regret"]
    except ValueError as err:
        raise SystemExit(str(err)) from None
    print(f"map: {options.map_name(opts.map_kind)} (map.kind = {opts.map_kind!r}); results in "
          f"{opts.results_dir}", flush=True)
    main = [n for n in names if n not in OPT_IN_STAGES]
    paths = _run_main(opts, main) if main else []
    if "budget" in names:
        from toolkit.repro.budget import run_budget

        made = run_budget(opts)
        print("\n".join(map(str, made)))
        paths += made
    return paths


def _run_main(opts: ReproOptions, names: Sequence[str]) -> list[Path]:
    """The default set's stages ``names`` (:func:`run`), with the run's ``timing.json`` and,
    where the comparison ran, its results bundle."""
    paths: list[Path] = []
    t_run = time.perf_counter()
    sitting = tables.new_sitting_id()
    with results.one_run() as (built, clock):

        def checkpoint() -> None:  # a sitting killed part-way still counts its finished parts
            tables.write_timing(opts, names, time.perf_counter() - t_run, dict(clock), None,
                                sitting_id=sitting, finished=False)

        # every agent the stages need, trained up front (as populations: Fig. 3's seeds of a
        # policy in one process) in opts.workers processes
        jobs = pending_training(opts, names)
        t0 = time.perf_counter()
        training.train_in_parallel(jobs, opts.workers)
        clock["training"] = time.perf_counter() - t0
        checkpoint()
        for name in names:
            if name in PRINT_STAGES:
                continue
            t0, before = time.perf_counter(), clock.get("evaluation", 0.0)
            made = FIGURES[name](opts)
            clock[name] = (time.perf_counter() - t0
                           - (clock.get("evaluation", 0.0) - before))
            checkpoint()
            if name != "fig3":
                print("\n".join(map(str, made)))
            paths += made
        if any(n in RESULTS_STAGES for n in names):
            print(f"\nmap: {options.map_name(opts.map_kind)}")
            print_claims(results.ensure_results(opts))
        if "protocols" in names:
            for protocol in opts.protocols:
                if protocol != "generalisation":
                    print(f"map: {options.map_name(opts.map_kind)}")
                    tables.print_protocol(protocols.ensure_protocol_results(opts, protocol))
                    table = opts.results_dir / f"protocol_{protocol}.csv"
                    print(table)
                    paths.append(table)
        frames = list(built.values())
        paths.append(tables.write_timing(opts, names, time.perf_counter() - t_run, dict(clock),
                                         frames[0] if frames else None, sitting_id=sitting))
        if frames and (opts.results_dir / "results.parquet").is_file():
            paths.append(write_bundle(opts))
    return paths


def bundle_name(opts: ReproOptions) -> str:
    """The run's bundle name: ``<map>`` with a ``quick-`` prefix at the quick scale
    (``carla-town07``, ``quick-town07``, …)."""
    return ("quick-" if opts.quick else "") + opts.map_kind


def write_bundle(opts: ReproOptions) -> Path:
    """The run's results bundle (:func:`toolkit.report.bundle.export_bundle`) in
    ``<results_dir>/bundle``: the main comparison's per-trip table, its manifest, the timing
    and the constant baseline's tuning; ``sleepcruise report`` reads it. Printed."""
    import sys

    from toolkit.report.bundle import export_bundle

    scale_name = "quick run" if opts.quick else "paper scale"
    aliases_file = opts.results_dir / results.ALIASES_FILE
    aliases = json.loads(aliases_file.read_text()) if aliases_file.is_file() else {}
    out = export_bundle(
        opts.results_dir / "bundle", {"main": opts.results_dir}, name=bundle_name(opts),
        title=f"{options.map_name(opts.map_kind)}, {scale_name}", map_kind=opts.map_kind,
        map_label=options.map_name(opts.map_kind),
        command=" ".join(["sleepcruise", *sys.argv[1:]]) if sys.argv[1:] else "sleepcruise repro",
        results_dir=opts.results_dir, aliases=aliases)
    print(f"results bundle: {out} (sleepcruise report {out})")
    return out
