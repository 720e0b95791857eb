"""Paper Fig. 4: relative maximum movement vs late rate over sampled trips."""

from analysis.figures import fig_cloud
from paper_repro.common import ensure_results, figure_stem, parser, sampled_trips, scale


def main(argv=None) -> list:
    args = parser(__doc__).parse_args(argv)
    df = ensure_results(args)
    paths = fig_cloud(
        sampled_trips(df, scale(args.quick)["cloud_trips"]), figure_stem(args, "fig4_cloud")
    )
    print("\n".join(map(str, paths)))
    return paths


if __name__ == "__main__":
    main()
