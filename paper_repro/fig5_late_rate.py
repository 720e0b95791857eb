"""Paper Fig. 5: average late rate per controller (95 % bootstrap CI)."""

from analysis.figures import fig_late_rate
from analysis.stats import controller_summary
from paper_repro.common import ensure_results, figure_stem, parser


def main(argv=None) -> list:
    args = parser(__doc__).parse_args(argv)
    summary = controller_summary(ensure_results(args))
    paths = fig_late_rate(summary, figure_stem(args, "fig5_late_rate"))
    print("\n".join(map(str, paths)))
    return paths


if __name__ == "__main__":
    main()
