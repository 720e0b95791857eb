"""Paper Fig. 6: wake-up rate per controller (95 % Clopper–Pearson CI)."""

from analysis.figures import fig_wakeup_rate
from analysis.stats import controller_summary
from paper_repro.common import ensure_results, figure_stem, parser


def main(argv=None) -> list:
    args = parser(__doc__).parse_args(argv)
    summary = controller_summary(ensure_results(args))
    paths = fig_wakeup_rate(summary, figure_stem(args, "fig6_wakeup_rate"))
    print("\n".join(map(str, paths)))
    return paths


if __name__ == "__main__":
    main()
