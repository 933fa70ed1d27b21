"""The `vla-steer` command. It only parses arguments and calls library functions.

Heavy imports (torch, mujoco, h5py, sae_lens, matplotlib) happen inside each command so that
`vla-steer --help` stays instant.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from steering.errors import VlaSteerError

app = typer.Typer(
    name="vla-steer",
    help="Look inside Vision-Language-Action policies and steer them at inference time.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.command("tasks")
def tasks_command() -> None:
    """List the embedded scene's tasks, their instructions and the style modifiers."""
    from rollouts.tasks import describe_tasks

    typer.echo(describe_tasks())


@app.command("collect")
def collect_command(
    out: Path = typer.Option(..., "--out", help="HDF5 file (one task) or directory (--suite)."),
    task: Optional[str] = typer.Option(None, "--task", help="Task name (see `vla-steer tasks`)."),
    style: str = typer.Option("", "--style", help="slowly|quickly, and low|high for bowl tasks, e.g. 'quickly,high'."),
    episodes: int = typer.Option(50, "--episodes", min=1),
    seed: int = typer.Option(0, "--seed"),
    suite: Optional[str] = typer.Option(None, "--suite", help="'default': every task and style, into --out/."),
    image_size: Optional[int] = typer.Option(None, "--image-size", min=16, help="Camera resolution (default 128; suite 64)."),
    workers: int = typer.Option(2, "--workers", min=1, help="Processes for --suite."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Collect scripted-expert demonstrations in LIBERO's HDF5 schema."""
    from rollouts import collect as C
    from steering.errors import UnknownNameError

    if suite is not None:
        if suite != "default":
            raise UnknownNameError("suite", suite, ["default"])
        size = image_size or C.SUITE_IMAGE_SIZE
        eps = episodes if episodes != 50 else C.SUITE_EPISODES
        paths = C.collect_suite(out, eps, seed, workers, size, quiet)
        typer.echo(f"wrote {len(paths)} files to {out}/ (manifest: {out / 'suite.json'})")
        return
    if task is None:
        from rollouts.tasks import TASKS

        raise UnknownNameError("task (give --task NAME or --suite default)", "", sorted(TASKS))
    from tqdm import tqdm

    job = C.CollectJob(task, style, episodes, seed, out, image_size or 128)
    with tqdm(total=episodes, desc=f"collect {task}", unit="ep", disable=quiet) as bar:
        path = C.collect(job, progress=bar.update)
    typer.echo(f"wrote {episodes} demos to {path}")


@app.command("render-demo")
def render_demo_command(
    demos: Path = typer.Argument(..., help="LIBERO-format HDF5 file."),
    out: Path = typer.Option(..., "--out", help="Output GIF."),
    demo: str = typer.Option("0", "--demo", help="Demo index or name (demo_3)."),
    camera: str = typer.Option("agentview_rgb", "--camera", help="agentview_rgb or eye_in_hand_rgb."),
    fps: int = typer.Option(20, "--fps", min=1),
    scale: int = typer.Option(2, "--scale", min=1),
) -> None:
    """Write a GIF of a stored episode."""
    from rollouts.datasets import render_demo_gif

    which: int | str = int(demo) if demo.lstrip("-").isdigit() else demo
    path = render_demo_gif(demos, which, out, camera=camera, fps=fps, scale=scale)
    typer.echo(f"wrote {path}")


@app.command("inspect")
def inspect_command(
    model: Path = typer.Argument(..., help="Local model directory (tiny VLA, base LM or HF causal LM)."),
) -> None:
    """Print a model's layers, widths, vocabulary, action tokens and resolved module paths."""
    from interp.adapters.inspect import inspect_model

    typer.echo(inspect_model(model))


@app.command("segment")
def segment_command(
    a: list[Path] = typer.Option(..., "--a", help="Demo file(s) of task A (LIBERO HDF5); repeat for several."),
    b: list[Path] = typer.Option(..., "--b", help="Demo file(s) of task B."),
    out: Path = typer.Option(..., "--out", help="Manifest JSON (a PNG figure is written beside it)."),
    a_task: Optional[str] = typer.Option(None, "--a-task", help="Keep only this task's demos from --a files."),
    b_task: Optional[str] = typer.Option(None, "--b-task", help="Keep only this task's demos from --b files."),
    dim: Optional[int] = typer.Option(None, "--dim", help="Force this state column instead of selecting one."),
    all_dims: bool = typer.Option(False, "--all-dims", help="The paper's rule over every state column."),
    min_displacement: float = typer.Option(0.01, "--min-displacement"),
    band: tuple[float, float] = typer.Option((0.05, 0.95), "--band", help="Progress fractions that open/close the band."),
    buffer: int = typer.Option(3, "--buffer", min=0, help="Steps of padding around each band."),
) -> None:
    """Find the state dim that separates two tasks and cut each demo's progress band."""
    from steering.contrastive import SegmentConfig, segment_files

    config = SegmentConfig(min_displacement, tuple(band), buffer, force_dim=dim, all_dims=all_dims)
    manifest = segment_files(a, b, out, a_task, b_task, config)
    typer.echo(f"{manifest['a']} vs {manifest['b']}: state dim {manifest['dim']} = {manifest['dim_name']} "
               f"(mean delta {manifest['mean_delta_a']:+.3f} vs {manifest['mean_delta_b']:+.3f}); "
               f"{len(manifest['segments'])} segments -> {out}")


@app.command("evaluate")
def evaluate_command(
    model: str = typer.Option(..., "--model", help="Model directory, or 'random' for the random-action baseline."),
    task: str = typer.Option(..., "--task"),
    style: str = typer.Option("", "--style"),
    episodes: int = typer.Option(50, "--episodes", min=1),
    seed: int = typer.Option(0, "--seed", help="Episode i starts from seed + i (paired across models)."),
    out: Path = typer.Option(..., "--out", help="Run directory: episodes.jsonl, summary.json, gifs/."),
    max_steps: int = typer.Option(400, "--max-steps", min=1),
    gifs: int = typer.Option(0, "--gifs", min=0, help="Save GIFs of the first N episodes."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Run seeded closed-loop episodes of a policy; resumable (finished episodes are kept)."""
    from rollouts.runner import EvalConfig, RandomPolicy, evaluate

    config = EvalConfig(task, style, episodes, seed, max_steps, gifs=gifs)
    if model == "random":
        policy = RandomPolicy(seed)
    else:
        from interp.adapters.inspect import load_adapter

        policy = load_adapter(Path(model))
    summary = evaluate(policy, config, out, quiet=quiet)
    low, high = summary["success_ci95"]
    typer.echo(f"{task} {style or 'default'}: success {summary['successes']}/{summary['episodes'] - summary['errors']}"
               f" = {summary['success_rate']:.0%} (95% CI {low:.0%}-{high:.0%}), errors {summary['errors']}, "
               f"displacement/step {summary['displacement_per_step'] * 1000:.2f} mm, "
               f"mean length {summary['length']:.0f} -> {out}/summary.json")


experiment_app = typer.Typer(help="Steering experiments: conditions x tasks x paired seeds.", no_args_is_help=True)
app.add_typer(experiment_app, name="experiment")


@experiment_app.command("run")
def experiment_run_command(
    spec: Path = typer.Argument(..., help="Experiment spec (YAML)."),
    out: Path = typer.Option(..., "--out", help="Run directory (episodes.jsonl, summary.json, gifs/)."),
    workers: int = typer.Option(1, "--workers", min=1, help="Workers, each holding one model."),
    executor: str = typer.Option("local", "--executor", help="local (process pool) or ray."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster: 'auto' or host:port; none starts a local Ray."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Run (or resume) an experiment; finished episodes are never repeated."""
    from rollouts.experiment import load_spec, run_experiment

    summary = run_experiment(load_spec(spec), out, workers=workers, quiet=quiet, executor=executor, address=address)
    for point, s in summary["conditions"].items():
        typer.echo(f"{point:<32} success {s['success_rate']:.0%}  displacement/step "
                   f"{s['displacement_per_step'] * 1000:.2f} mm  ({s['episodes']} episodes, {s['errors']} crashed)")
    typer.echo(f"-> {out}/summary.json; `vla-steer report {out}` for the HTML report")


@app.command("report")
def report_command(
    run: Path = typer.Argument(..., help="Experiment run directory."),
    out: Optional[Path] = typer.Option(None, "--out", help="HTML file (default RUN/report.html)."),
) -> None:
    """Write one self-contained HTML report of an experiment."""
    from rollouts.report import build_report

    typer.echo(f"wrote {build_report(run, out)}")


def main(argv: Optional[list[str]] = None) -> None:
    """Entry point: user errors print one clear message (no traceback) and exit with code 2.

    Typer handles usage errors itself (exit 2) and Ctrl-C ("Aborted!", exit 1); our own errors
    propagate out of it and are reported here.
    """
    try:
        app(args=argv)
    except VlaSteerError as err:
        typer.echo(f"error: {err}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
