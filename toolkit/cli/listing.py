"""Commands that print what is defined: ``sleepcruise controllers`` (the registry) and
``sleepcruise splits`` (the protocol)."""

from __future__ import annotations

import typer


def list_controllers() -> None:
    """List the registered controller names and their spec syntax."""
    from controllers.registry import available

    for name, text in available().items():
        typer.echo(f"{name:<16} {text}")


def splits_cmd() -> None:
    """Print the protocol's splits (train, validation, held-out test): settings, seeds, strata."""
    from toolkit.protocol import format_splits

    typer.echo(format_splits())
