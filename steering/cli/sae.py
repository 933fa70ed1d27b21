"""The `sae` group: SAELens-format sparse autoencoders (pretrain, finetune, eval, sweep, frontier, browse, ship)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from . import options as O
from .running import Stages, command_line, prepare_run

PANEL = "Sparse autoencoders"
app = O.Commands(
    help="SAELens-format sparse autoencoders: pretrain, finetune, eval, sweep, frontier, browse, ship.",
    no_args_is_help=True,
)

MODE_HELP = (
    "encoder (W_dec, b_dec frozen: the paper's) | encoder_bdec (W_dec frozen) | full (all trained, from the "
    "base) | scratch (a fresh SAE of the base's width)."
)
DeadFeatureWindow = Annotated[
    int,
    typer.Option(
        "--dead-feature-window",
        min=1,
        help="Steps without firing after which a latent counts as dead for sae-lens's "
        "auxiliary losses (TopK's AuxK, JumpReLU's pre-act loss).",
    ),
]
Device = Annotated[Optional[str], typer.Option("--device", help="cpu | cuda (default: cuda when present).")]


def _finetune_config(
    lr: float,
    batch_size: int,
    l1: Optional[float],
    normalization: str,
    epochs: int,
    seed: int,
    amp: Optional[bool],
    device: Optional[str],
    checkpoint_every: int,
    mode: str = "encoder",
    architecture: Optional[str] = None,
    k: Optional[float] = None,
    dead_feature_window: int = 1000,
) -> Any:
    from sae.finetune import FinetuneConfig

    return FinetuneConfig(
        lr=lr,
        batch_size=batch_size,
        l1_coefficient=l1,
        normalization=normalization,
        epochs=epochs,
        seed=seed,
        amp=amp,
        device=device,
        checkpoint_every=checkpoint_every,
        mode=mode,
        architecture=architecture,
        k=k,
        dead_feature_window=dead_feature_window,
    )


@app.command("pretrain")
def sae_pretrain_command(
    acts: Annotated[Path, typer.Option("--acts", help="Activation store of the base LM.")],
    out: Annotated[Path, O.out("SAELens directory to write.", O.DIR)],
    d_sae: Annotated[int, typer.Option("--d-sae", min=1)] = 1024,
    architecture: Annotated[
        str,
        typer.Option("--architecture", help="standard (ReLU + L1) | topk | batchtopk | jumprelu (sae-lens classes)."),
    ] = "standard",
    k: Annotated[
        Optional[float],
        typer.Option(
            "--k", min=1, help="Active latents per token (topk, whole) or on average (batchtopk); default 32."
        ),
    ] = None,
    l1: Annotated[
        Optional[float],
        typer.Option(
            "--l1",
            min=0,
            help="Sparsity coefficient: l1_coefficient (standard; "
            "default 5) or l0_coefficient (jumprelu; default 0.5).",
        ),
    ] = None,
    lr: O.LearningRate = 3e-4,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1)] = 256,
    epochs: Annotated[int, typer.Option("--epochs", min=1)] = 10,
    normalization: Annotated[
        str, typer.Option("--normalization", help="expected_average | none.")
    ] = "expected_average",
    seed: O.Seed = 0,
    device: Device = None,
    overwrite: O.Overwrite = False,
    quiet: O.Quiet = False,
) -> None:
    """Stage 1: train an SAE on the base LM's residuals with sae-lens's SAETrainer.

    A run cannot resume: a non-empty OUT needs --overwrite."""
    from sae.train import (
        TRAINING_METRICS_FILE,
        PretrainConfig,
        format_training_metrics,
        pretrain,
        read_training_metrics,
    )

    config = PretrainConfig(
        d_sae=d_sae,
        architecture=architecture,
        k=k,
        l1_coefficient=l1,
        lr=lr,
        batch_size=batch_size,
        epochs=epochs,
        normalization=normalization,
        seed=seed,
        device=device,
    )
    config.validate()  # the settings' own errors first
    prepare_run(out, overwrite, reads=[acts], resumable=False)
    saved = pretrain(acts, out, config)
    typer.echo(format_training_metrics(read_training_metrics(saved)))
    typer.echo(f"wrote {saved} (metrics: {saved / TRAINING_METRICS_FILE})")


@app.command("finetune")
def sae_finetune_command(
    sae: Annotated[Path, typer.Option("--sae", help="Base SAELens directory (stage 1, or e.g. Gemma Scope on disk).")],
    acts: Annotated[Path, typer.Option("--acts", help="Activation store of the VLA.")],
    out: Annotated[Path, O.out("SAELens directory to write (checkpoints go to OUT.checkpoints beside it).", O.DIR)],
    lr: O.LearningRate = 1e-4,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1)] = 128,
    l1: Annotated[
        Optional[float],
        typer.Option(
            "--l1",
            min=0,
            help="The base SAE's sparsity coefficient: l1_coefficient "
            "for standard/gated (default 3e-5), l0_coefficient for jumprelu "
            "(default: the base's); refused for topk (k sets its "
            "sparsity).",
        ),
    ] = None,
    normalization: Annotated[str, typer.Option("--normalization", help="none | l2 | expected_average.")] = "none",
    epochs: Annotated[int, typer.Option("--epochs", min=1)] = 10,
    seed: O.Seed = 0,
    amp: Annotated[
        Optional[bool], typer.Option("--amp/--no-amp", help="bf16 autocast (default: on with CUDA).")
    ] = None,
    device: Device = None,
    checkpoint_every: Annotated[
        int, typer.Option("--checkpoint-every", min=0, help="Steps (0: epoch ends only).")
    ] = 1000,
    overwrite: O.Overwrite = False,
    resume: Annotated[Optional[bool], typer.Option("--resume/--no-resume", hidden=True)] = None,
    mode: Annotated[str, typer.Option("--mode", help=MODE_HELP)] = "encoder",
    architecture: Annotated[
        Optional[str],
        typer.Option(
            "--architecture", help="standard | topk | batchtopk | jumprelu (default: the one the base was trained as)."
        ),
    ] = None,
    k: Annotated[
        Optional[float], typer.Option("--k", min=1, help="Active latents (topk / batchtopk; default the base's).")
    ] = None,
    dead_feature_window: DeadFeatureWindow = 1000,
    quiet: O.Quiet = False,
) -> None:
    """Stage 2: fine-tune on the VLA's residuals (default: only the encoder, decoder frozen).

    A run resumes from OUT.checkpoints; --overwrite deletes OUT and its checkpoints and starts over."""
    from sae.finetune import finetune

    if resume is not None:
        O.deprecated("--resume / --no-resume is deprecated: a finetune resumes by default; --overwrite starts over")
        overwrite = overwrite or not resume
    config = _finetune_config(
        lr,
        batch_size,
        l1,
        normalization,
        epochs,
        seed,
        amp,
        device,
        checkpoint_every,
        mode,
        architecture,
        k,
        dead_feature_window,
    )
    checkpoints = out.with_name(out.name + ".checkpoints")
    prepare_run(out, overwrite, reads=[sae, acts], also=[checkpoints])
    result = finetune(sae, acts, out, config, resume=not overwrite, quiet=quiet, command=command_line())
    last = result.history[-1] if result.history else {}
    sparsity = result.provenance.get("sparsity_coefficient") or {}
    used = f"{sparsity['field']} {sparsity['value']:g}" if sparsity.get("field") else "no sparsity coefficient"
    typer.echo(
        f"wrote {out} after {result.steps} steps (last mse {last.get('mse', float('nan')):.4g}, "
        f"l0 {last.get('l0', float('nan')):.1f}; {used})"
    )


@app.command("eval")
def sae_eval_command(
    sae: Annotated[Path, typer.Option("--sae", help="SAELens directory.")],
    acts: Annotated[Path, typer.Option("--acts", help="Activation store.")],
    out: Annotated[Optional[Path], O.out("JSON report (default: <sae>/eval.json).", O.FILE)] = None,
    max_rows: Annotated[Optional[int], typer.Option("--max-rows", min=1)] = None,
    pca: Annotated[bool, typer.Option("--pca/--no-pca", help="PCA baseline at the SAE's L0.")] = True,
    model: O.OptionalModel = None,
    demos: Annotated[
        Optional[Path],
        typer.Option("--demos", help="Logged frames (LIBERO HDF5 file or directory) for action fidelity."),
    ] = None,
    frames: Annotated[int, typer.Option("--frames", min=1, help="Action fidelity: at most this many frames.")] = 200,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Action fidelity: every N-th logged step.")] = 5,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
    allow_mismatch: O.AllowMismatch = False,
) -> None:
    """Reconstruction and sparsity metrics of an SAE on a store, with a PCA baseline.

    With --model (a policy) and --demos, also action fidelity: the SAE's reconstruction spliced into
    the policy."""
    from sae.metrics import evaluate, format_report
    from vla_steer.errors import VlaSteerError

    if (model is None) != (demos is None):
        raise VlaSteerError("action fidelity needs both --model and --demos")
    target = out or sae / "eval.json"
    report = evaluate(
        sae,
        acts,
        out=target,
        max_rows=max_rows,
        pca=pca,
        fidelity_model=O.as_path(model),
        fidelity_demos=demos,
        fidelity_frames=frames,
        fidelity_stride=stride,
        trust_remote_code=trust_remote_code,
        allow_mismatch=allow_mismatch,
    )
    typer.echo(format_report(report))
    typer.echo(f"wrote {target}")


@app.command("sweep")
def sae_sweep_command(
    sae: Annotated[Path, typer.Option("--sae", help="Base SAELens directory.")],
    acts: Annotated[Path, typer.Option("--acts", help="Activation store to fine-tune on.")],
    out: Annotated[Path, O.out("Sweep directory (resumable: finished points are kept).", O.DIR)],
    lrs: Annotated[str, typer.Option("--lrs")] = "3e-5,1e-4,3e-4",
    l1s: Annotated[
        Optional[str],
        typer.Option(
            "--l1s",
            help="The base SAE's sparsity coefficient (see finetune "
            "--l1); default 1e-5,3e-5,1e-4 for standard/gated; required for "
            "jumprelu (l0_coefficient); refused for topk (no L1 axis).",
        ),
    ] = None,
    norms: Annotated[str, typer.Option("--norms")] = "none,l2,expected_average",
    epochs: Annotated[int, typer.Option("--epochs", min=1)] = 1,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1)] = 128,
    seed: O.Seed = 0,
    eval_acts: Annotated[Optional[Path], typer.Option("--eval-acts", help="Held-out store for the metrics.")] = None,
    eval_max_rows: Annotated[Optional[int], typer.Option("--eval-max-rows", min=1)] = None,
    keep_saes: Annotated[bool, typer.Option("--keep-saes", help="Also save every point's SAE.")] = False,
    modes: Annotated[str, typer.Option("--modes", help="Comma-separated fine-tuning modes: " + MODE_HELP)] = "encoder",
    ks: Annotated[
        Optional[str], typer.Option("--ks", help="k axis of a topk / batchtopk base (default: the base's k).")
    ] = None,
    model: O.OptionalModel = None,
    demos: Annotated[
        Optional[Path], typer.Option("--demos", help="Logged frames for action fidelity (held-out episodes).")
    ] = None,
    frames: Annotated[int, typer.Option("--frames", min=1, help="Action fidelity: at most this many frames.")] = 150,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Action fidelity: every N-th logged step.")] = 5,
    dead_feature_window: DeadFeatureWindow = 1000,
    workers: O.Workers = 1,
    executor: O.Executor = "local",
    address: O.Address = None,
    overwrite: O.Overwrite = False,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
) -> None:
    """Fine-tuning sweep: lr x L1 (or k) x normalisation x mode, resumable.

    Writes CSV + markdown tables, loss curves, the L0-MSE frontier and the L0 / explained variance /
    action fidelity / dead fraction frontier (with PCA at k = L0). With --model (a policy) and
    --demos, every point's action fidelity too."""
    from sae.sweep import FidelitySpec, SweepConfig, run_sweep
    from vla_steer.errors import VlaSteerError

    def floats(text: str, flag: str) -> tuple[float, ...]:
        import math

        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise VlaSteerError(f"{flag} is {text!r}; expected comma-separated numbers") from None
        if not all(math.isfinite(v) for v in values):
            raise VlaSteerError(f"{flag} is {text!r}; expected comma-separated finite numbers")
        return values

    if (model is None) != (demos is None):
        raise VlaSteerError("action fidelity needs both --model and --demos")
    base = _finetune_config(
        1e-4, batch_size, None, "none", epochs, seed, None, None, 0, dead_feature_window=dead_feature_window
    )
    grid_l1s = None if l1s is None else floats(l1s, "--l1s")  # None: the base architecture's default axis
    fidelity = None if model is None else FidelitySpec(str(model), str(demos), frames, stride, trust_remote_code)
    config = SweepConfig(
        floats(lrs, "--lrs"),
        grid_l1s,
        tuple(n.strip() for n in norms.split(",")),
        base,
        eval_max_rows,
        keep_saes,
        modes=tuple(m.strip() for m in modes.split(",")),
        ks=None if ks is None else floats(ks, "--ks"),
        fidelity=fidelity,
    )
    prepare_run(out, overwrite, reads=[sae, acts, eval_acts, O.as_path(model), demos])
    if eval_acts is None:
        typer.echo(
            f"warning: no --eval-acts: every point is scored on its training store {acts} (in-sample "
            "metrics; pass a held-out store to compare points fairly)",
            err=True,
        )
    result = run_sweep(
        sae, acts, out, config, eval_acts=eval_acts, quiet=quiet, executor=executor, workers=workers, address=address
    )
    typer.echo(
        f"{len(result.ran)} points run, {len(result.skipped)} already done, scored on the "
        f"{result.scored_on} -> {result.files['markdown']}, {result.files['frontier_md']}"
    )


@app.command("frontier")
def sae_frontier_command(
    sweeps: Annotated[
        list[Path], typer.Argument(help="Finished `vla-steer sae sweep` directories (one per base SAE).")
    ],
    out: Annotated[Path, O.out("Directory for frontier.csv / .md / .png.", O.DIR)],
) -> None:
    """One frontier over sweeps: L0, explained variance, action fidelity, dead fraction, PCA at k = L0.

    Marks the points meeting the goal: L0 <= 32, explained variance >= 0.90, >= 90 % of the
    mean-ablation gap recovered, <= 10 % dead latents, and more variance explained than PCA with 32
    components."""
    from sae.frontier import sae_frontier_rows, write_sae_frontier

    rows = sae_frontier_rows(sweeps)
    files = write_sae_frontier(rows, out)
    met = [f"{r['sweep']}/{r['name']}" for r in rows if r["goal"]]
    typer.echo(
        f"{len(rows)} points, {len(met)} meet the goal{': ' + ', '.join(met) if met else ''} -> {files['frontier_md']}"
    )


@app.command("browse")
def sae_browse_command(
    sae: Annotated[Path, typer.Option("--sae", help="SAELens directory (cfg.json metadata: hook_layer, positions).")],
    model: O.RequiredModel,
    demos: Annotated[
        Path, typer.Option("--demos", help="LIBERO HDF5 file or directory of them (`vla-steer collect`).")
    ],
    out: Annotated[Path, O.out("Directory for the static site (index.html).", O.DIR)],
    pages: Annotated[
        Optional[int],
        typer.Option(
            "--pages", min=1, help="Features with a page: the N densest live ones (default: every live feature)."
        ),
    ] = None,
    examples: Annotated[int, typer.Option("--examples", min=1, help="Top-activating frames per feature.")] = 8,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Every N-th demo step.")] = 1,
    heldout_every: Annotated[
        int, typer.Option("--heldout-every", min=2, help="Every N-th episode is held out for the steering test.")
    ] = 4,
    steer_frames: Annotated[int, typer.Option("--steer-frames", min=2, help="Held-out frames steered open loop.")] = 16,
    alpha_scale: Annotated[
        float,
        typer.Option(
            "--alpha-scale", callback=O.above_zero, help="Steer to +/- this (above 0) x the feature's max activation."
        ),
    ] = 1.0,
    overwrite: O.Overwrite = False,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
) -> None:
    """A static feature browser (works from file://) of an SAE's features on a policy.

    A feature list with search; per feature the top-activating frames, histogram, decoder tokens and
    the effect of steering it on the action. A site cannot resume: a non-empty OUT needs --overwrite
    (old pages would mix with new ones)."""
    from interp.models import resolve_model
    from sae.browse import BrowseConfig, browse

    model_dir = resolve_model(model)
    prepare_run(out, overwrite, reads=[sae, model_dir, demos], delete=False)  # browse replaces OUT itself
    config = BrowseConfig(
        pages=pages,
        examples=examples,
        stride=stride,
        heldout_every=heldout_every,
        steer_frames=steer_frames,
        alpha_scale=alpha_scale,
    )
    with Stages("sae browse", quiet) as stage:
        running = [""]

        def tick(name: str, done: int, total: int) -> None:  # a stage per name; counts within it
            if name != running[0]:
                stage(name)
                running[0] = name
            if total > 1:
                stage.bar.set_description_str(f"sae browse: {name} {done}/{total}")

        index = browse(
            sae, model_dir, demos, out, config, overwrite=overwrite, progress=tick, trust_remote_code=trust_remote_code
        )
    typer.echo(f"wrote {index}")


@app.command("ship")
def sae_ship_command(
    sae: Annotated[Path, typer.Option("--sae", help="SAELens directory.")],
    model: O.RequiredModel,
    out: Annotated[Path, O.out("The shipped SAE's directory (e.g. <model dir>-saes/<name>).", O.DIR)],
    overwrite: O.Overwrite = False,
) -> None:
    """Copy an SAE beside the checkpoint it was trained on, its cfg.json stamped with the model's
    weights digest (an SAE recording another model's digest or name is refused).

    Nothing is retrained: the weights are the same bytes. OUT is replaced as a whole (--overwrite)."""
    from interp.models import resolve_model
    from sae.io import MODEL_DIGEST_KEY, ship_sae

    model_dir = resolve_model(model)
    prepare_run(out, overwrite, reads=[sae, model_dir], resumable=False, delete=False)  # replaced atomically
    shipped = ship_sae(sae, model_dir, out)
    typer.echo(f"wrote {shipped} ({MODEL_DIGEST_KEY} of {model_dir})")
