"""Steering experiments: the `experiment` group (run), and what is read off a run (report, frontier)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from . import options as O
from .running import check_crashes, holds_episodes, prepare_run, removed_on_error

PANEL = "Experiments"
app = O.Commands(help="Steering experiments: conditions x tasks x paired seeds.", no_args_is_help=True)
results = O.Commands()


@app.command("run")
def experiment_run_command(
    spec: Annotated[Path, typer.Argument(help="Experiment spec (YAML).")],
    out: Annotated[Path, O.out("Run directory (episodes.jsonl, summary.json, gifs/).", O.DIR)],
    workers: O.Workers = None,
    executor: O.Executor = "local",
    address: O.Address = None,
    overwrite: O.Overwrite = False,
    batch: O.Batch = O.DEFAULT_BATCH,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
    unnorm_key: O.UnnormKey = None,
    device: O.Device = "cpu",
    allow_mismatch: O.AllowMismatch = False,
) -> None:
    """Run (or resume) an experiment; finished episodes are never repeated.

    A resume must match OUT's config.json (model, weights, conditions). Each worker holds one model
    and runs --batch episodes (any tasks and conditions) in lockstep. A condition whose every episode
    crashed is named on stderr; a run whose every episode crashed exits 1."""
    from interp.adapters.inspect import LoadOptions
    from rollouts.batched import default_workers
    from steering.experiment.run import WORKER_PRELOAD, jobs_for, run_experiment
    from steering.experiment.validation import load_spec
    from vla_steer.files import weights_bytes
    from vla_steer.shared_queue import start_server

    loaded = load_spec(spec)
    model = None if loaded.model in ("random", "expert") else loaded.resolve(loaded.model)
    prepare_run(out, overwrite, reads=[spec, model], delete=False)  # run_experiment deletes OUT after its checks
    if workers is None:
        workers = default_workers(len(jobs_for(loaded)), batch, weights_bytes(model), device)
    if workers > 1 and batch > 1 and executor == "local":
        start_server(WORKER_PRELOAD)  # the workers' imports, while this process checks the spec
    with removed_on_error(out, keep=holds_episodes):
        summary = run_experiment(
            loaded,
            out,
            workers=workers,
            quiet=quiet,
            executor=executor,
            address=address,
            overwrite=overwrite,
            batch=batch,
            load=LoadOptions(trust_remote_code, unnorm_key, device),
            allow_mismatch=allow_mismatch,
        )
    for point, s in summary["conditions"].items():
        typer.echo(
            f"{point:<32} success {s['success_rate']:.0%}  displacement/step "
            f"{s['displacement_per_step'] * 1000:.2f} mm  ({s['episodes']} episodes, {s['errors']} crashed)"
        )
    typer.echo(f"-> {out}/summary.json; `vla-steer report {out}` for the HTML report")
    check_crashes(out, summary.get("conditions", {}))


@results.command("report", rich_help_panel=PANEL)
def report_command(
    run: Annotated[Path, typer.Argument(help="Experiment run directory.")],
    out: Annotated[
        Optional[Path],
        O.out("HTML file (default RUN/report.html); with --markdown, also write the table there.", O.FILE),
    ] = None,
    markdown: Annotated[
        bool,
        typer.Option(
            "--markdown",
            help="Print the headline table (success with intervals, "
            "displacement, paired and McNemar columns) as markdown.",
        ),
    ] = False,
    per_task: Annotated[
        Optional[str],
        typer.Option(
            "--per-task",
            help="With --markdown: also each condition against unsteered task by task on this metric "
            "(displacement_per_step or peak_carry_height), with success on the same seeds.",
        ),
    ] = None,
) -> None:
    """Write one self-contained HTML report of an experiment (or, --markdown, its headline table).

    A run with fewer episodes than its spec promises is reported (the page says it is incomplete),
    with one warning line, and exits 1."""
    from steering.experiment.report import incomplete

    if markdown:
        from steering.experiment.report import build_markdown

        typer.echo(build_markdown(run, out, per_task), nl=False)
    else:
        from steering.experiment.report import build_report

        typer.echo(f"wrote {build_report(run, out)}")
    partial = incomplete(run)
    if partial:
        typer.echo(f"warning: {partial}", err=True)
        raise typer.Exit(1)


@results.command("frontier", rich_help_panel=PANEL)
def frontier_command(
    run: Annotated[Path, typer.Argument(help="Experiment run directory with unsteered and alpha-swept conditions.")],
    metric: Annotated[
        str, typer.Option("--metric", help="displacement_per_step (relative change) or peak_height (change in cm).")
    ] = "displacement_per_step",
    out: Annotated[
        Optional[Path], O.out("Directory for frontier.json and frontier.png (default: RUN).", O.DIR, may_be_input=True)
    ] = None,
    task: Annotated[
        Optional[str], typer.Option("--task", help="One task's episodes only (frontier_TASK.json/.png).")
    ] = None,
) -> None:
    """Target effect vs success retained, per method and alpha, paired with unsteered: figure, JSON, markdown table."""
    from steering.experiment.frontier import (
        frontier_files,
        frontier_markdown,
        run_frontier,
    )

    result = run_frontier(run, metric, out, task)
    typer.echo(frontier_markdown(result))
    where = out or run
    typer.echo("wrote " + " and ".join(str(where / name) for name in frontier_files(task)))


@results.command("functional", rich_help_panel=PANEL)
def functional_command(
    run: Annotated[
        Path,
        typer.Argument(
            help="Experiment run: unsteered and direction conditions named faster, higher, open, on, front "
            "(or METHOD:CONCEPT, several methods in one run)."
        ),
    ],
    out: Annotated[
        Optional[Path],
        O.out("Directory for functional.json / .md / .png (default: RUN).", O.DIR, may_be_input=True),
    ] = None,
) -> None:
    """Functional entanglement: steer each concept, the change in every concept's read-out, beside |cos|.

    Each concept is read on the tasks where its read-out can move (speed on every task, the drawer's
    opening on drawer tasks, the knob's turn on stove tasks, carry height and the bowl's place in front of
    the plate on bowl tasks), paired by seed with unsteered; the changes are corrected together (Holm),
    normalised by each read-out's own steering effect, and set beside the directions' |cos|."""
    from steering.experiment.functional import (
        FUNCTIONAL_JSON,
        FUNCTIONAL_MD,
        FUNCTIONAL_PNG,
        functional_entanglement,
        functional_markdown,
    )

    typer.echo(functional_markdown(functional_entanglement(run, out)))
    where = out or run
    typer.echo(f"wrote {where / FUNCTIONAL_JSON}, {where / FUNCTIONAL_MD} and {where / FUNCTIONAL_PNG}")


@results.command("findings", rich_help_panel=PANEL)
def findings_command(
    studies: Annotated[
        list[Path],
        typer.Argument(help="Study directories, one per model: comparison/ (required), prompt/ and eval/ (optional)."),
    ],
    out: Annotated[Path, O.out("Markdown page to write (e.g. docs/findings.md).", O.FILE)],
    functional: Annotated[
        Optional[list[Path]],
        typer.Option(
            "--functional",
            help="A run that `vla-steer functional` has read (its functional.json); repeatable: one section each.",
        ),
    ] = None,
) -> None:
    """The findings page: every method's frontier, collateral at matched effect, geometry beside function."""
    from steering.experiment.findings import write_findings

    typer.echo(f"wrote {write_findings(studies, out, functional or ())}")
