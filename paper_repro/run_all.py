"""Reproduce every paper figure (plus the route and time-series figures) in one command,
and print the paper's claims with their confidence intervals."""

from analysis.claims import print_claims
from paper_repro import (
    fig4_cloud,
    fig5_late_rate,
    fig6_wakeup_rate,
    fig_reward,
    fig_route,
    fig_timeseries,
)
from paper_repro.common import ensure_results, parser, results_dir

SCRIPTS = {
    "fig3": None,  # trains (or reuses) the agents that then join figures 4–6
    "fig4": fig4_cloud,
    "fig5": fig5_late_rate,
    "fig6": fig6_wakeup_rate,
    "reward": fig_reward,
    "route": fig_route,
    "timeseries": fig_timeseries,
}


def main(argv=None, figures: list[str] | None = None) -> list:
    p = parser(__doc__)
    args, rest = p.parse_known_args(argv)
    figures = figures or list(SCRIPTS)
    unknown = [f for f in figures if f not in SCRIPTS]
    if unknown:
        raise SystemExit(f"unknown figure(s) {unknown}; available: {list(SCRIPTS)}")
    paths = []
    for name in figures:
        if name == "fig3":
            from paper_repro import fig3_convergence

            fig3_argv = ["--out", str(results_dir(args)), "--reuse"]
            fig3_argv += ["--quick"] if args.quick else []
            paths += fig3_convergence.main(fig3_argv)["figures"]
        else:
            paths += SCRIPTS[name].main(argv)
    print_claims(ensure_results(args))
    return paths


if __name__ == "__main__":
    main()
