"""Paper Fig. 4: relative maximum movement vs late rate over sampled trips."""

from pathlib import Path

from paper_repro.common import options, parser, print_paths
from toolkit import repro


def main(argv: list[str] | None = None) -> list[Path]:
    args = parser(__doc__).parse_args(argv)
    return print_paths(repro.fig4(options(args)))


if __name__ == "__main__":
    main()
