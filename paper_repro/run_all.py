"""Reproduce every paper figure (plus the route and time-series figures) in one command,
and print the paper's claims with their confidence intervals."""

from pathlib import Path

from paper_repro.common import options, parser
from toolkit.repro import stages

#: Figure names, in the order they are made (see toolkit.repro.stages.FIGURES).
SCRIPTS = tuple(stages.FIGURES)


def main(argv: list[str] | None = None, figures: list[str] | None = None) -> list[Path]:
    args, _ = parser(__doc__).parse_known_args(argv)
    return stages.run(options(args), figures or None)


if __name__ == "__main__":
    main()
