"""``python -m toolkit.cli``: the ``sleepcruise`` command line."""

from toolkit.cli.app import main

main()
