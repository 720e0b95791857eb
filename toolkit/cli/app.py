"""The root ``sleepcruise`` app: its flags (``--version``, ``--debug``) and the table of its
commands, registered in the order ``--help`` lists them."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Annotated, Any

import typer

from toolkit.cli import drive, evaluate, listing, report, repro, results, soak, studies, train
from toolkit.cli.bench import bench_app
from toolkit.cli.errors import STATE, ErrorBoundary, closed_output, output_closed
from toolkit.cli.maps import maps_app
from toolkit.cli.tune import tune_cmd

app = typer.Typer(
    cls=ErrorBoundary,
    help="sleepcruise: compare cruise controllers that keep an infant asleep yet on schedule.",
    no_args_is_help=True,
    add_completion=False,
)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"sleepcruise {version('sleepcruise')}")
        except PackageNotFoundError:
            typer.echo("sleepcruise (not installed; version unknown)")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option(
        "--version", callback=_version, is_eager=True, help="print the version and exit")
    ] = False,
    debug: Annotated[bool, typer.Option(
        "--debug", help="on an error, show the full traceback instead of one line")
    ] = False,
) -> None:
    """sleepcruise: compare cruise controllers that keep an infant asleep yet on schedule."""
    STATE["debug"] = debug


#: name → (command, extra ``app.command`` keywords), in the order ``sleepcruise --help`` lists
#: them; then the groups ``bench`` and ``maps``.
COMMANDS: dict[str, tuple[Callable[..., Any], dict[str, Any]]] = {
    "drive": (drive.drive, {}),
    "evaluate": (evaluate.evaluate, {}),
    "sensitivity": (studies.sensitivity, {}),
    "diagnose": (studies.diagnose, {}),
    "shield": (studies.shield, {}),
    "compare": (results.compare_cmd, {}),
    "splits": (listing.splits_cmd, {}),
    "figures": (results.figures, {}),
    "report": (report.report, {}),
    "repro": (repro.repro, {}),
    "train": (train.train_stub, {"cls": train.TrainCommand}),
    "tune": (tune_cmd, {}),
    "soak": (soak.soak_cmd, {}),
    "controllers": (listing.list_controllers, {}),
    "show": (results.show_cmd, {}),
}
for _name, (_command, _extra) in COMMANDS.items():
    app.command(_name, **_extra)(_command)
app.add_typer(bench_app, name="bench")
app.add_typer(maps_app, name="maps")


def main() -> None:
    """The console script ``sleepcruise``. Output to a closed pipe ends quietly, exit 141
    (:func:`toolkit.cli.errors.output_closed`), also when it shows only as the last flush."""
    try:
        try:
            app()
        finally:
            sys.stdout.flush()
    except (BrokenPipeError, SystemExit) as err:
        if not closed_output(err):
            raise
        raise SystemExit(output_closed().exit_code) from None
