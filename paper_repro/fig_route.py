"""The default route on its Town07-like map, with checkpoints and junction controls."""

import numpy as np

from analysis.figures import fig_route
from envs.config import make_env_config
from envs.maps import build_route
from paper_repro.common import figure_stem, parser, scale


def main(argv=None) -> list:
    args = parser(__doc__).parse_args(argv)
    cfg = make_env_config(scale(args.quick)["env"])
    _, route = build_route(cfg, 0)
    poly = route.polyline_xy_m
    length = route.length_m
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poly, axis=0).T))])
    ratio = cum[-1] / length  # the drawn polyline is approximate at junction corners

    def xy(s):
        return np.column_stack(
            [
                np.interp(np.asarray(s) * ratio, cum, poly[:, 0]),
                np.interp(np.asarray(s) * ratio, cum, poly[:, 1]),
            ]
        )

    paths = fig_route(
        poly,
        xy(route.checkpoints_m),
        xy([j.s_m for j in route.junctions]),
        [j.control for j in route.junctions],
        figure_stem(args, "fig_route"),
    )
    print("\n".join(map(str, paths)))
    return paths


if __name__ == "__main__":
    main()
