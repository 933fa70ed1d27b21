"""`vla-steer demo`: the whole method on the embedded defaults."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from . import options as O
from .running import prepare_run

PANEL = "Demo"
app = O.Commands()


@app.command("demo", rich_help_panel=PANEL)
def demo_command(
    out: Annotated[Path, O.out("Where every stage writes.", O.DIR)] = Path("runs/demo"),
    quick: Annotated[bool, typer.Option("--quick", help="Fewer demos, epochs and episodes, one task.")] = False,
    micro: Annotated[
        bool,
        typer.Option(
            "--micro",
            help="The smallest sizes, to check the pipeline runs (with a micro --model; its numbers mean nothing).",
        ),
    ] = False,
    workers: O.Workers = 2,
    batch: O.Batch = O.DEFAULT_BATCH,
    model: O.OptionalModel = None,
    base_lm: Annotated[
        Optional[Path],
        typer.Option(
            "--base-lm", help="Its base LM (default: MODEL/base_lm where there is one, else the shipped base-lm)."
        ),
    ] = None,
    seed: O.Seed = 0,
    overwrite: O.Overwrite = False,
    quiet: O.Quiet = False,
) -> None:
    """The whole method on the embedded defaults, ending in OUT/index.html (a page of what it found).

    --model: a tiny VLA or tiny pi0.5 (default: the shipped tiny-vla-default). A rerun resumes: each
    finished stage is kept."""
    from steering.demo.stages import DemoConfig, run_demo

    prepare_run(out, overwrite, reads=[O.as_path(model), base_lm])
    run_demo(DemoConfig(out, quick, seed, workers, O.as_path(model), base_lm, micro, batch), echo=typer.echo)
