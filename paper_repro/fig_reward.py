"""Paper Fig. 2: the reward function R(ε), ε = ETA/ATA, at the configured ε_th and rise rate."""

from pathlib import Path

from paper_repro.common import options, parser, print_paths
from toolkit.repro import figures


def main(argv: list[str] | None = None) -> list[Path]:
    args = parser(__doc__).parse_args(argv)
    return print_paths(figures.fig_reward(options(args)))


if __name__ == "__main__":
    main()
