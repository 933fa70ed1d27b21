"""The `vla-steer` command. It only parses arguments and calls library functions.

One module per group of commands (data, models, interp, sae, steer, experiment, demo), the options
they share (options) and how a command runs: exit codes, errors, warnings, the rule for a run's
output, progress (running). Project modules, which pull in torch and mujoco, are imported inside each
command, so `vla-steer --help` stays instant; this package's own modules import only typer (with its
click) and the standard library.
"""

from __future__ import annotations

from typing import Optional

import typer

from . import data, demo, experiment, interp, models, sae, steer
from .running import run

__all__ = ["app", "main"]

app = typer.Typer(
    name="vla-steer",
    help="Look inside Vision-Language-Action policies and steer them at inference time.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
for group in (data, models, interp, steer):
    app.add_typer(group.app)
app.add_typer(sae.app, name="sae", rich_help_panel=sae.PANEL)
app.add_typer(experiment.app, name="experiment", rich_help_panel=experiment.PANEL)
app.add_typer(experiment.results)
app.add_typer(demo.app)


def main(argv: Optional[list[str]] = None) -> None:
    """Entry point of the console script: run ``argv`` (default: the process's arguments) and exit with
    0 (done), 1 (the work could not be done), 2 (a usage or input error, one line on stderr) or 130
    (interrupted)."""
    run(app, argv)
