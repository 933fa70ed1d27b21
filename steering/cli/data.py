"""The scene and its data: tasks, collect, convert, render-demo, segment."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from . import options as O
from .running import prepare_run

PANEL = "Scene and data"
app = O.Commands()


@app.command("tasks", rich_help_panel=PANEL)
def tasks_command() -> None:
    """List the embedded scene's tasks, their instructions and the style modifiers."""
    from rollouts.tasks import describe_tasks

    typer.echo(describe_tasks())


@app.command("collect", rich_help_panel=PANEL)
def collect_command(
    out: Annotated[
        Path,
        O.out(
            "HDF5 file (one task) or directory (--suite; --format lerobot: the dataset).",
            O.dir_when(lambda v: v.get("suite") or v.get("fmt") == "lerobot"),
        ),
    ],
    task: Annotated[Optional[str], typer.Option("--task", help="Task name (see `vla-steer tasks`).")] = None,
    style: Annotated[
        str, typer.Option("--style", help="slowly|quickly, and low|high for bowl tasks, e.g. 'quickly,high'.")
    ] = "",
    episodes: Annotated[
        Optional[int], typer.Option("--episodes", min=1, help="Demos per file (default 50; suite 30).")
    ] = None,
    seed: O.Seed = 0,
    suite: Annotated[
        Optional[str], typer.Option("--suite", help="'default': every task and style, into --out/.")
    ] = None,
    image_size: Annotated[
        Optional[int], typer.Option("--image-size", min=16, help="Camera resolution (default 128; suite 64).")
    ] = None,
    workers: O.Workers = 2,
    perturb: Annotated[
        Optional[float],
        typer.Option(
            "--perturb",
            min=0.0,
            max=1.0,
            help="Share of episodes with recovery pushes, marked in each demo's "
            "vla_steer_perturbed attribute (default 0; suite 0.5).",
        ),
    ] = None,
    overwrite: O.Overwrite = False,
    expert_version: Annotated[
        Optional[int],
        typer.Option(
            "--expert-version",
            help="Which mistakes the perturbed episodes act out: 3 (the default: drawer-handle "
            "misses) or 4 (also knob-cap landings and missed bowl grasps).",
        ),
    ] = None,
    fmt: Annotated[
        str,
        typer.Option(
            "--format",
            help="hdf5 (LIBERO's schema) or lerobot (a LeRobotDataset v3 directory, lossless videos; one task).",
        ),
    ] = "hdf5",
    quiet: O.Quiet = False,
) -> None:
    """Collect scripted-expert demonstrations in LIBERO's HDF5 schema (or as a LeRobotDataset v3).

    One task writes one file; an existing one is replaced (as a whole) only with --overwrite. --suite
    writes a folder, one file per task and style (in --workers processes), and resumes it: a file
    collected with the same settings is kept; --overwrite collects every file again."""
    from tqdm import tqdm

    from rollouts import collect as C
    from rollouts.tasks import TASKS
    from vla_steer.errors import UnknownNameError, VlaSteerError

    expert_version = C.EXPERT_VERSION if expert_version is None else expert_version
    if expert_version not in C.COLLECTABLE_VERSIONS:
        raise UnknownNameError("expert version", str(expert_version), [str(v) for v in C.COLLECTABLE_VERSIONS])
    if fmt not in ("hdf5", "lerobot"):
        raise UnknownNameError("format", fmt, ["hdf5", "lerobot"])
    if suite is not None:
        if fmt != "hdf5":
            raise UnknownNameError("format with --suite", fmt, ["hdf5"])
        if suite != "default":
            raise UnknownNameError("suite", suite, ["default"])
        if task is not None or style:
            given = f"--task {task}" if task is not None else f"--style {style}"
            raise VlaSteerError(f"{given} with --suite default: the suite collects every task and style; give one")
        size = image_size or C.SUITE_IMAGE_SIZE
        eps = C.SUITE_EPISODES if episodes is None else episodes
        fraction = C.SUITE_PERTURB_FRACTION if perturb is None else perturb
        result = C.collect_suite(
            out, eps, seed, workers, size, quiet, fraction, overwrite=overwrite, expert_version=expert_version
        )
        typer.echo(f"{result.describe()} ({eps} demos each) to {out}/ (manifest: {result.manifest})")
        return
    if task is None:
        raise UnknownNameError("task (give --task NAME or --suite default)", "", sorted(TASKS))
    prepare_run(out, overwrite, resumable=False, delete=False)  # the file is replaced atomically when done
    episodes = 50 if episodes is None else episodes
    job = C.CollectJob(task, style, episodes, seed, out, image_size or 128, perturb or 0.0, expert_version)
    with tqdm(total=episodes, desc=f"collect {task}", unit="ep", disable=quiet) as bar:
        path = C.collect(job, progress=bar.update, fmt=fmt)
    typer.echo(f"wrote {episodes} demos to {path}")


def _positional_out(help: str) -> typer.models.ArgumentInfo:
    """An output given as an argument, checked as every command's ``--out`` is (outputs.py)."""
    argument = typer.Argument(help=help)
    argument.output_kind = O.out(help).output_kind
    return argument


@app.command("convert", rich_help_panel=PANEL)
def convert_command(
    demos: Annotated[
        Path, typer.Argument(help="LIBERO-format HDF5 file or LeRobotDataset v3 source (DIR, DIR:FIRST-LAST).")
    ],
    out: Annotated[Path, _positional_out("The other format: a v3 directory from HDF5, an HDF5 file from v3.")],
    codec: Annotated[
        str, typer.Option("--codec", help="Videos written: lossless (exact frames) or av1 (lerobot's default).")
    ] = "lossless",
    overwrite: O.Overwrite = False,
    quiet: O.Quiet = False,
) -> None:
    """Convert demonstrations between LIBERO HDF5 and LeRobotDataset v3 (either way)."""
    from tqdm import tqdm

    from rollouts.convert import convert
    from rollouts.datasets import open_demos

    prepare_run(out, overwrite, reads=[demos], resumable=False, delete=False)  # replaced atomically when done
    with open_demos(demos) as opened:
        total = len(opened)
    with tqdm(total=total, desc="convert", unit="ep", disable=quiet) as bar:
        path = convert(demos, out, codec=codec, progress=bar.update)
    typer.echo(f"wrote {total} demos to {path}")


@app.command("render-demo", rich_help_panel=PANEL)
def render_demo_command(
    demos: Annotated[Path, typer.Argument(help="LIBERO-format HDF5 file.")],
    out: Annotated[Path, O.out("Output GIF.", O.FILE)],
    demo: Annotated[str, typer.Option("--demo", help="Demo index or name (demo_3).")] = "0",
    camera: Annotated[str, typer.Option("--camera", help="agentview_rgb or eye_in_hand_rgb.")] = "agentview_rgb",
    fps: Annotated[int, typer.Option("--fps", min=1)] = 20,
    scale: Annotated[int, typer.Option("--scale", min=1)] = 2,
) -> None:
    """Write a GIF of a stored episode."""
    from rollouts.datasets import render_demo_gif

    which: int | str = int(demo) if demo.lstrip("-").isdigit() else demo
    path = render_demo_gif(demos, which, out, camera=camera, fps=fps, scale=scale)
    typer.echo(f"wrote {path}")


@app.command("segment", rich_help_panel=PANEL)
def segment_command(
    a: Annotated[list[Path], typer.Option("--a", help="Demo file(s) of task A (LIBERO HDF5); repeat for several.")],
    b: Annotated[list[Path], typer.Option("--b", help="Demo file(s) of task B.")],
    out: Annotated[Path, O.out("Manifest JSON (a PNG figure is written beside it).", O.FILE)],
    a_task: Annotated[
        Optional[str], typer.Option("--a-task", help="Keep only this task's demos from --a files.")
    ] = None,
    b_task: Annotated[
        Optional[str], typer.Option("--b-task", help="Keep only this task's demos from --b files.")
    ] = None,
    dim: Annotated[
        Optional[int], typer.Option("--dim", help="Force this state column instead of selecting one.")
    ] = None,
    all_dims: Annotated[bool, typer.Option("--all-dims", help="The paper's rule over every state column.")] = False,
    min_displacement: Annotated[float, typer.Option("--min-displacement", min=0)] = 0.01,
    band: Annotated[
        tuple[float, float],
        typer.Option("--band", min=0, max=1, help="Progress fractions that open/close the band."),
    ] = (0.05, 0.95),
    buffer: Annotated[int, typer.Option("--buffer", min=0, help="Steps of padding around each band.")] = 3,
) -> None:
    """Find the state dim that separates two tasks and cut each demo's progress band."""
    from steering.contrastive import SegmentConfig, segment_files

    config = SegmentConfig(min_displacement, tuple(band), buffer, force_dim=dim, all_dims=all_dims)
    manifest = segment_files(a, b, out, a_task, b_task, config)
    typer.echo(
        f"{manifest['a']} vs {manifest['b']}: state dim {manifest['dim']} = {manifest['dim_name']} "
        f"(mean delta {manifest['mean_delta_a']:+.3f} vs {manifest['mean_delta_b']:+.3f}); "
        f"{len(manifest['segments'])} segments -> {out}"
    )
