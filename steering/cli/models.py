"""Models: list the shipped checkpoints, inspect (and verify) one, train the embedded ones."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from . import options as O
from .running import prepare_run

PANEL = "Models"
app = O.Commands()


@app.command("models", rich_help_panel=PANEL)
def models_command() -> None:
    """List the shipped checkpoints: every --model takes their names, from any directory."""
    from interp.models import shipped_checkpoints

    rows = shipped_checkpoints()
    width = max(len(row["name"]) for row in rows)
    for row in rows:
        size = f"{row['bytes'] / 1e6:.1f} MB" if row["exists"] else "missing"
        typer.echo(f"{row['name']:<{width}}  {row['kind'] or '-':<8}  {size:>8}  {row['path']}")
        typer.echo(f"{'':<{width}}  {row['description']}")
    typer.echo(
        f"use a name wherever a model directory goes, e.g. `vla-steer inspect --model {rows[0]['name']}` "
        f"(a folder of that name in the working directory takes precedence)"
    )


@app.command("inspect", rich_help_panel=PANEL)
def inspect_command(
    old_model: O.OldModelArgument = None,
    model: O.Model = None,
    verify: Annotated[
        bool,
        typer.Option(
            "--verify",
            help="Only recompute the saved golden outputs (tiny VLA, base "
            "LM): one line if they match, else the first differing sample and exit "
            "2.",
        ),
    ] = False,
    write_golden: Annotated[
        bool,
        typer.Option(
            "--write-golden",
            help="(Re)write the golden outputs from what this environment computes: only in a trusted install.",
        ),
    ] = False,
    sanity: Annotated[
        bool,
        typer.Option(
            "--sanity",
            help="Check the model computes what the toolkit assumes: "
            "actions differ for black vs white frames and for two instructions, "
            "cached decode equals uncached, hooks see prefill / decode, value-vector "
            "shapes; names each failed check, exit 2.",
        ),
    ] = False,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
    unnorm_key: O.UnnormKey = None,
) -> None:
    """Print a model's layers, widths, vocabulary, action tokens and resolved module paths.

    Any model the toolkit loads: a tiny VLA, base LM, tiny pi0.5, OpenVLA or HF causal LM directory."""
    from interp.adapters.inspect import inspect_model

    model_dir = Path(O.the_model(model, old_model, "inspect"))
    if sanity:
        from interp.adapters.inspect import load_adapter
        from interp.adapters.sanity import run_sanity
        from vla_steer.errors import ModelError

        report = run_sanity(load_adapter(model_dir, trust_remote_code, unnorm_key), str(model_dir))
        typer.echo(report.text())
        if report.failed:
            raise ModelError(f"{model_dir} fails the sanity checks: {', '.join(report.failed)} (details above)")
        return
    if verify or write_golden:
        from interp.models.model_dirs import verify_model_dir, write_model_dir_golden

        if write_golden:
            typer.echo(write_model_dir_golden(model_dir))
        if verify:
            typer.echo(verify_model_dir(model_dir))
        return
    typer.echo(inspect_model(model_dir, trust_remote_code, unnorm_key))


@app.command("train-policy", rich_help_panel=PANEL)
def train_policy_command(
    demos: Annotated[
        Path, typer.Option("--demos", help="Directory of LIBERO-format demo files (vla-steer collect --suite).")
    ],
    out: Annotated[Path, O.out("Model directory (resumes from OUT/checkpoint).", O.DIR)],
    preset: Annotated[str, typer.Option("--preset", help="default or micro.")] = "default",
    seed: O.Seed = 0,
    steps: Annotated[
        Optional[int], typer.Option("--steps", min=1, help="Override the preset's VLA training steps.")
    ] = None,
    base_lm: Annotated[
        Optional[Path],
        typer.Option(
            "--base-lm",
            help="Start from this base LM directory or "
            "shipped name, e.g. base-lm (else pretrain one into "
            "OUT/base_lm).",
        ),
    ] = None,
    threads: O.Threads = None,
    overwrite: O.Overwrite = False,
    quiet: O.Quiet = False,
) -> None:
    """Two-stage training of the embedded tiny VLA: base LM pretraining, then VLA fine-tuning.

    A run resumes from OUT/checkpoint with the thread count that checkpoint recorded (a warning
    says so when --threads asks for another); --threads is fixed for the run and recorded (default:
    the CPUs available)."""
    import dataclasses
    import warnings

    from interp.models.train import ThreadCountWarning, get_preset, train_policy
    from vla_steer.errors import VlaSteerError

    if demos.is_file():
        raise VlaSteerError(
            f"--demos {demos}: is a file; expected a directory of LIBERO-format .hdf5 demo files "
            "(every *.hdf5 in it is read): move the file into a folder of its own and pass that, "
            "or collect one with `vla-steer collect --suite default --out DIR`"
        )
    chosen = get_preset(preset)
    overrides = {"steps": steps, "threads": threads}
    chosen = dataclasses.replace(chosen, **{k: v for k, v in overrides.items() if v is not None})
    if base_lm is not None:
        from interp.models import resolve_model

        base_lm = resolve_model(base_lm)  # e.g. --base-lm base-lm, the shipped one
    prepare_run(out, overwrite, reads=[demos, base_lm])
    with warnings.catch_warnings():
        warnings.simplefilter("always", ThreadCountWarning)  # a resume keeping its recorded count says so
        result = train_policy(demos, out, chosen, seed, base_lm=base_lm, quiet=quiet)
    typer.echo(
        f"trained {chosen.name} ({len(result.losses)} steps, {result.threads} threads, "
        f"final loss {result.losses[-1]:.3f}) -> {out}"
    )


@app.command("train-pi05", rich_help_panel=PANEL)
def train_pi05_command(
    demos: Annotated[
        Path, typer.Option("--demos", help="Directory of LIBERO-format demo files (vla-steer collect --suite).")
    ],
    out: Annotated[Path, O.out("Model directory (the base LM goes to OUT/base_lm).", O.DIR)],
    preset: Annotated[
        str,
        typer.Option(
            "--preset",
            help="default, long (4500 steps), perceive / "
            "perceive-keypoints (a scene estimate in the prompt's state), "
            "perceive-keypoints-ordered (its bin numbers embedded in order), short, "
            "ema, uninsulated or micro.",
        ),
    ] = "default",
    seed: O.Seed = 0,
    steps: Annotated[
        Optional[int], typer.Option("--steps", min=1, help="Override the preset's policy training steps.")
    ] = None,
    workers: O.Workers = None,
    overwrite: O.Overwrite = False,
    quiet: O.Quiet = False,
) -> None:
    """Train the embedded tiny pi0.5 (Gemma base LM, then knowledge + flow-matching action expert).

    --workers data-parallel processes, one core each, share every batch (default: the preset's, 2;
    micro's 1); a seed fixes the run, the same for any worker count up to float rounding. A run
    cannot resume: a non-empty OUT needs --overwrite."""
    from interp.models.train_pi05 import train_pi05
    from vla_steer.errors import VlaSteerError

    if not demos.is_dir():
        raise VlaSteerError(
            f"--demos {demos}: expected a directory of LIBERO-format .hdf5 demo files "
            "(`vla-steer collect --suite default --out DIR`)"
        )
    prepare_run(out, overwrite, reads=[demos], resumable=False)
    result = train_pi05(demos, out, preset, seed, quiet, steps, workers)
    losses = ", ".join(f"{k} {v:.3f}" for k, v in result.final_losses.items())
    typer.echo(
        f"trained tiny pi0.5 ({result.steps} steps, {result.seconds:.0f} s, {result.workers} x "
        f"{result.threads} threads; final losses {losses}) -> {result.out}"
    )
