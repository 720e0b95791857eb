"""The command line's error boundary: a user error (bad flag value, spec, file or config) is
one line on stderr starting ``error:`` and exit 2; anything unexpected is one line too (exit
1); ``sleepcruise --debug COMMAND`` shows the full traceback instead."""

from __future__ import annotations

from typing import Any, NoReturn

import typer
from typer.core import TyperGroup

try:  # typer >= 0.2x parses with its own copy of click
    from typer._click import exceptions as _cx
except ImportError:  # older typer: click itself
    from click import exceptions as _cx

#: Exceptions that are the user's to fix (bad values, files, configs): exit 2, their message.
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError,
               IsADirectoryError, PermissionError, ImportError)
#: ``--debug`` of the current invocation (set by the root callback).
STATE = {"debug": False}


def one_line(msg: str) -> str:
    """A (possibly multi-line) message as one line: ``head: a; b`` for ``head:\n a\n b``."""
    lines = [ln.strip() for ln in str(msg).splitlines() if ln.strip()]
    if not lines:
        return ""
    head, rest = lines[0], lines[1:]
    if not rest:
        return head
    return f"{head} {'; '.join(rest)}" if head.endswith(":") else "; ".join(lines)


def error(msg: str, code: int) -> typer.Exit:
    """Print ``error: <msg>`` (one line, red, stderr); the exit to raise with ``code``."""
    typer.secho(f"error: {one_line(msg)}", fg=typer.colors.RED, err=True)
    return typer.Exit(code)


def fail(msg: str) -> NoReturn:
    """A user error: one ``error:`` line, exit 2."""
    raise error(msg, 2)


class ErrorBoundary(TyperGroup):
    """Turns every exception of a command into one ``error:`` line (``--debug``: traceback)."""

    def make_context(self, info_name: str | None, args: list[str], parent: Any = None,
                     **extra: Any) -> Any:
        """Parse the top-level flags; a bad one is one line too."""
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except getattr(_cx, "NoArgsIsHelpError", ()):
            raise
        except _cx.UsageError as err:
            if "--debug" in args:
                raise
            raise error(f"{err.format_message()} (see `sleepcruise --help`)", 2) from None

    def invoke(self, ctx: typer.Context) -> Any:
        try:
            return super().invoke(ctx)
        except getattr(_cx, "NoArgsIsHelpError", ()):
            raise
        except _cx.UsageError as err:  # a bad or missing flag of a command
            if STATE["debug"]:
                raise
            where = err.ctx.command_path if err.ctx is not None else ctx.command_path
            raise error(f"{err.format_message()} (see `{where} --help`)", 2) from None
        except (_cx.ClickException, typer.Exit, typer.Abort):
            raise
        except KeyboardInterrupt:
            if STATE["debug"]:
                raise
            raise error("interrupted", 130) from None
        except USER_ERRORS as err:
            if STATE["debug"]:
                raise
            raise error(str(err) or type(err).__name__, 2) from None
        except Exception as err:
            if STATE["debug"]:
                raise
            raise error(f"internal error ({type(err).__name__}: {err}); rerun with "
                        "`sleepcruise --debug ...` for the traceback", 1) from None
