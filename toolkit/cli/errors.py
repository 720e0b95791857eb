"""The command line's error boundary: a user error (bad flag value, spec, file or config) is
one line on stderr starting ``error:`` and exit 2; anything unexpected is one line too (exit
1); ``sleepcruise --debug COMMAND`` shows the full traceback instead. Output to a pipe whose
reader has gone (``sleepcruise ... | head -1``) ends quietly with exit 141 (128 + SIGPIPE, as
the shell reports a command killed by SIGPIPE)."""

from __future__ import annotations

import os
import sys
from typing import Any, NoReturn

import typer
from typer.core import TyperGroup

try:  # typer >= 0.2x parses with its own copy of click
    from typer._click import exceptions as _cx
except ImportError:  # older typer: click itself
    from click import exceptions as _cx

#: Exceptions that are the user's to fix (bad values, files, configs, a missing optional
#: package, a cluster address that does not answer): exit 2, their message. ValueError covers
#: envs.config.ConfigError and pydantic's ValidationError. Any other exception whose class sets
#: ``user_error = True`` (see :func:`is_user_error`) is one too.
USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError,
               IsADirectoryError, PermissionError, ImportError, ConnectionError)
#: Exit status when stdout's reader has gone: 128 + SIGPIPE (13), the shell's convention.
EXIT_BROKEN_PIPE = 128 + 13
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


def is_user_error(err: BaseException) -> bool:
    """Whether ``err`` is the user's to fix (exit 2): one of USER_ERRORS, or of a class that
    sets ``user_error = True`` (so a module below the CLI can mark, say, a RuntimeError
    subclass without importing this one)."""
    if isinstance(err, BrokenPipeError):  # a ConnectionError, but the output's reader went
        return False
    return isinstance(err, USER_ERRORS) or getattr(type(err), "user_error", False) is True


def closed_output(err: BaseException) -> bool:
    """Whether ``err`` says that stdout's reader has gone: a BrokenPipeError, or the
    SystemExit(1) that rich raises while handling one (``rich.console.Console.on_broken_pipe``,
    e.g. for ``--help``, which typer prints with rich)."""
    if isinstance(err, BrokenPipeError):
        return True
    return isinstance(err, SystemExit) and isinstance(err.__context__, BrokenPipeError)


def output_closed() -> typer.Exit:
    """The exit for output whose reader has gone (BrokenPipeError): stdout is pointed at
    os.devnull so that flushing what is still buffered cannot fail again at exit (the recipe
    of Python's docs, signal module, "Note on SIGPIPE"); no message; exit 141."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, sys.stdout.fileno())
        finally:
            os.close(devnull)
    except (OSError, ValueError, AttributeError):  # stdout is not a file (a test's capture)
        pass
    return typer.Exit(EXIT_BROKEN_PIPE)


class ErrorBoundary(TyperGroup):
    """Turns every exception of a command into one ``error:`` line (``--debug``: traceback)."""

    def make_context(self, info_name: str | None, args: list[str], parent: Any = None,
                     **extra: Any) -> Any:
        """Parse the top-level flags; a bad one is one line too."""
        try:
            return super().make_context(info_name, args, parent=parent, **extra)
        except (BrokenPipeError, SystemExit) as err:  # `--help` (printed while parsing)
            if not closed_output(err):
                raise
            raise output_closed() from None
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
        except (BrokenPipeError, SystemExit) as err:  # the output's reader went (`... | head`)
            if not closed_output(err):
                raise
            raise output_closed() from None
        except Exception as err:
            if STATE["debug"]:
                raise
            if is_user_error(err):
                raise error(str(err) or type(err).__name__, 2) from None
            raise error(f"internal error ({type(err).__name__}: {err}); rerun with "
                        "`sleepcruise --debug ...` for the traceback", 1) from None
