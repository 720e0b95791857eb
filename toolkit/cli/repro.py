"""``sleepcruise repro``: the paper's figures and claims (:mod:`toolkit.repro`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from toolkit.cli.errors import fail
from toolkit.cli.options import DEFAULT_MAP, ReproMapOpt
from toolkit.repro.options import (
    BUDGET_CPU_H_FULL,
    BUDGET_CPU_H_QUICK,
    results_folders_help,
)

#: What `repro --quick` shortens (tests/test_cli.py checks it against toolkit.repro.stages'
#: quick_description(), which reads the scale itself; kept literal so `--help` stays fast).
REPRO_QUICK_HELP = ("small run instead of the paper's scale: routes 1.5 km, results on 2 test "
                    "settings × 3 seeds (6 trips in Fig. 4), the constant baseline tuned on 4 "
                    "trips, PPO agents 30 iterations × 2 seeds, no nonlinear MPC")


#: The stages of `repro` (toolkit.repro.stages.stage_names(), checked by tests/test_cli.py).
REPRO_STAGES = ("fig3", "fig4", "fig5", "fig6", "reward", "route", "timeseries", "regret",
                "claims", "protocols")
#: The opt-in stages, run only when named (toolkit.repro.stages.OPT_IN_STAGES).
REPRO_OPT_IN_STAGES = ("budget",)


def repro(
    figure: Annotated[
        list[str] | None,
        typer.Argument(
            help=f"stages to run, only these: {' '.join(REPRO_STAGES)} (default: all), and "
            f"only when named {' '.join(REPRO_OPT_IN_STAGES)}. fig3 trains (or reuses) the PPO "
            "agents; fig4-6 and timeseries run (or resume) the evaluation and print the "
            "claims; reward and route need neither; budget tunes every family with the same "
            "CPU hours and prints the equal-budget verdict, RL vs MPC (docs/tuning.md)",
            show_default=False,
        ),
    ] = None,
    quick: Annotated[bool, typer.Option("--quick", help=REPRO_QUICK_HELP)] = False,
    out: Annotated[Path, typer.Option(help="results and figures folder (a quick/ or full/ "
                                      f"subfolder is used; {results_folders_help()})")
                   ] = Path("results/paper"),
    map_kind: ReproMapOpt = DEFAULT_MAP,
    workers: Annotated[int, typer.Option(help="parallel processes", min=1)] = 2,
    protocol: Annotated[str, typer.Option(
        help="agent protocol(s): generalisation (one model across the train settings, tested "
        "on the held-out test settings; joins the main table), paper (one model per setting, "
        "tested on other trips of it; its own table), both, or none")] = "generalisation",
    oracle: Annotated[bool, typer.Option(
        "--oracle/--no-oracle",
        help="join the clairvoyant bound (a beam search that sees each trip's future, ~10 s "
        "a trip) to the comparison; the regret stage measures every controller against it")
    ] = True,
    retrain: Annotated[bool, typer.Option(
        "--retrain", help="train the generalisation agents instead of reusing the shipped "
        "ones (ppo-lstm:gen, ppo-transformer:gen; paper scale on the map they were trained "
        "on only)")] = False,
    budget_cpu_h: Annotated[float | None, typer.Option(
        "--budget-cpu-h", help="the budget stage's tuning budget, CPU hours per family (PPO's "
        f"training included), the same for every family; default {BUDGET_CPU_H_QUICK:g} with "
        f"--quick, {BUDGET_CPU_H_FULL:g} at the paper's scale", show_default=False)] = None,
    status: Annotated[bool, typer.Option(
        "--status", help="with the budget stage: print where its run in --out stands (each "
        "study's trials and CPU hours, each training's iterations and the CPU hours it has "
        "left, the trips driven) and exit; runs nothing")] = False,
) -> None:
    """Reproduce the paper's figures and print its claims with confidence intervals."""
    from toolkit.repro.options import ReproOptions, check_map
    from toolkit.repro.protocols import PROTOCOLS
    from toolkit.repro.stages import check_request, run

    map_kind = map_kind or DEFAULT_MAP
    try:
        check_map(map_kind)
    except ValueError as err:
        fail(f"--{err}")
    choices = {"none": (), "both": tuple(PROTOCOLS), **{p: (p,) for p in PROTOCOLS}}
    if protocol not in choices:
        fail(f"--protocol = {protocol!r}: allowed {', '.join(choices)}")
    try:
        check_request(figure, choices[protocol])
    except ValueError as err:
        fail(str(err))
    if not oracle and "regret" in (figure or []):
        fail("the regret stage needs the bound: drop --no-oracle")
    if budget_cpu_h is not None:
        from toolkit.repro.options import check_budget_cpu_h

        try:
            check_budget_cpu_h(budget_cpu_h)
        except ValueError as err:
            fail(str(err))
        if "budget" not in (figure or []):
            fail(f"--budget-cpu-h = {budget_cpu_h!r}: it sets the budget stage's budget; name "
                 "the stage (sleepcruise repro budget --budget-cpu-h H)")
    if status:
        if "budget" not in (figure or []):
            fail("--status: only the budget stage reports where its run stands; name it "
                 "(sleepcruise repro budget --status)")
        import os

        from toolkit.repro.budget_status import status_text

        typer.echo(status_text(ReproOptions(
            out=out, quick=quick, workers=workers, map_kind=map_kind,
            protocols=choices[protocol], oracle=oracle, retrain=retrain,
            budget_cpu_h=budget_cpu_h), cores=os.cpu_count() or 1))
        return
    paths = run(ReproOptions(out=out, quick=quick, workers=workers, map_kind=map_kind,
                             protocols=choices[protocol], oracle=oracle, retrain=retrain,
                             budget_cpu_h=budget_cpu_h),
                figure or None)
    if paths:
        folders = sorted({str(Path(p).parent) for p in paths})
        typer.echo(f"\nwrote {len(paths)} file(s) in {', '.join(folders)}")
    else:
        typer.echo("\nwrote no files (the stages named only print)")
