"""Paper Fig. 2: the reward function R(ε), ε = ETA/ATA, at the configured ε_th and rise rate."""

from analysis.figures import fig_reward
from envs.config import RewardConfig
from envs.reward import reward
from paper_repro.common import figure_stem, parser


def main(argv=None) -> list:
    args = parser(__doc__).parse_args(argv)
    cfg = RewardConfig()
    paths = fig_reward(
        cfg.eps_threshold,
        cfg.rise_rate,
        figure_stem(args, "fig_reward"),
        lambda e: reward(e, cfg.eps_threshold, cfg.rise_rate),
    )
    print("\n".join(map(str, paths)))
    return paths


if __name__ == "__main__":
    main()
