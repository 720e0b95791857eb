"""The ``sleepcruise`` command line (``main``: the console script; ``app``: the typer app).

It speaks to people: a user error (bad flag value, spec, file or config) is one line on
stderr starting ``error:`` and a non-zero exit (2); anything unexpected is one line too
(exit 1). ``sleepcruise --debug COMMAND`` shows the full traceback instead.

Modules: ``app`` (the root app, its flags and the table of commands), ``errors`` (the error
boundary), ``options`` (flags several commands share), one module per group of commands:
``drive``, ``evaluate``, ``results`` (compare, figures, show), ``studies`` (sensitivity,
diagnose), ``repro``, ``train`` (its flags generated from TrainConfig by ``train_flags``),
``soak``, ``listing`` (controllers, splits), ``bench`` and ``maps`` (the sub-apps).
"""

from toolkit.cli.app import app, main

__all__ = ["app", "main"]
