"""One trip's time series per baseline: speed, accelerations, wrist (true and sensed), level."""

from analysis.figures import fig_trip_timeseries
from envs.record import TripRecord
from paper_repro.common import ensure_results, figure_stem, parser, results_dir
from toolkit.runner import TripKey


def main(argv=None) -> list:
    args = parser(__doc__).parse_args(argv)
    df = ensure_results(args)
    paths = []
    first = df.sort_values(["setting", "seed"]).iloc[0]
    for ctrl in ("actn:2", "actn:8"):
        key = TripKey(
            ctrl, None if first.setting != first.setting else int(first.setting), int(first.seed)
        )
        rec = TripRecord.load(results_dir(args) / "records" / key.slug)
        paths += fig_trip_timeseries(
            rec,
            rec.meta["wake_threshold_mps2"],
            figure_stem(args, f"fig_timeseries_{ctrl.replace(':', '')}"),
        )
    print("\n".join(map(str, paths)))
    return paths


if __name__ == "__main__":
    main()
