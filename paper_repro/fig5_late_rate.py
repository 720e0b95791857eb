"""Paper Fig. 5: average late rate per controller (95 % bootstrap CI)."""

from pathlib import Path

from paper_repro.common import options, parser, print_paths
from toolkit.repro import figures


def main(argv: list[str] | None = None) -> list[Path]:
    args = parser(__doc__).parse_args(argv)
    return print_paths(figures.fig5(options(args)))


if __name__ == "__main__":
    main()
