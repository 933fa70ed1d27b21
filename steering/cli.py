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
    perturb: Optional[float] = typer.Option(None, "--perturb", min=0.0, max=1.0,
                                            help="Share of episodes with recovery pushes, marked in each demo's "
                                                 "vla_steer_perturbed attribute (default 0; suite 0.5)."),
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
        fraction = C.SUITE_PERTURB_FRACTION if perturb is None else perturb
        paths = C.collect_suite(out, eps, seed, workers, size, quiet, fraction)
        typer.echo(f"wrote {len(paths)} files to {out}/ (manifest: {out / 'suite.json'})")
        return
    if task is None:
        from rollouts.tasks import TASKS

        raise UnknownNameError("task (give --task NAME or --suite default)", "", sorted(TASKS))
    from tqdm import tqdm

    job = C.CollectJob(task, style, episodes, seed, out, image_size or 128, perturb or 0.0)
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


@app.command("vectors")
def vectors_command(
    model: Path = typer.Argument(..., help="Local model directory."),
    manifest: Path = typer.Option(..., "--manifest", help="Segmentation manifest (vla-steer segment)."),
    concept: str = typer.Option(..., "--concept", help="Name of the direction, e.g. 'open'."),
    layer: int = typer.Option(..., "--layer"),
    out: Path = typer.Option(..., "--out", help="vectors .safetensors file."),
    positive: str = typer.Option("a", "--positive", help="Which side of the manifest is the concept: a or b."),
    sae: list[str] = typer.Option([], "--sae", help="SAELens directory, optionally NAME=DIR; repeatable."),
    clusters: Optional[Path] = typer.Option(None, "--clusters", help="Token-space cluster YAML (its value vectors)."),
    positions: str = typer.Option("instruction", "--positions"),
    stride: int = typer.Option(1, "--stride", min=1),
) -> None:
    """Mean-difference steering vectors (residual, PCA, SAE latent and decoded, cluster) from segments."""
    import json

    from interp.adapters.inspect import load_adapter
    from interp.token_space import load_cluster
    from sae.io import load_sae
    from steering.files import provenance
    from steering.vectors import compute_vectors, save_vectors

    adapter = load_adapter(model)
    saes = {}
    for item in sae:
        name, _, path = item.rpartition("=")
        saes[name or Path(path).name] = load_sae(path)
    cluster = load_cluster(clusters, adapter) if clusters else None
    data = json.loads(Path(manifest).read_text())
    vectors = compute_vectors(adapter, data, concept, layer, positive=positive, saes=saes, cluster=cluster,
                              positions=positions, stride=stride)
    sources = [manifest, *(Path(p.rpartition("=")[2]) / "cfg.json" for p in sae)] + ([clusters] if clusters else [])
    save_vectors(vectors, out, provenance(sources, model=str(model), layer=layer, positions=positions))
    for name, mv in vectors.methods.items():
        typer.echo(f"{name:<20} {mv.space:<8} width {len(mv.direction):>5}  |v| {float((mv.direction ** 2).sum() ** 0.5):.3f}")
    typer.echo(f"-> {out}")


@app.command("entanglement")
def entanglement_command(
    vectors: Path = typer.Option(..., "--vectors", help="Directory of vectors files (or one file)."),
    pairs: list[str] = typer.Option(..., "--pairs", help="concept:concept pairs: --pairs open:front open:on "
                                                          "(or --pairs repeated)."),
    more_pairs: Optional[list[str]] = typer.Argument(None, hidden=True),   # the words after the first --pairs
    out: Path = typer.Option(..., "--out", help="Directory for scores.json, scores.md and figures."),
    bootstrap: int = typer.Option(1000, "--bootstrap", min=0),
    null_samples: int = typer.Option(1000, "--null-samples", min=1),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """E = |cos| between concept directions per method, with bootstrap intervals and nulls."""
    from steering.entanglement import entanglement_table, format_scores

    files = sorted(vectors.glob("*.safetensors")) if vectors.is_dir() else [vectors]
    parsed = []
    for pair in [*pairs, *(more_pairs or [])]:
        if pair.count(":") != 1:
            raise VlaSteerError(f"--pairs {pair!r}: expected concept:concept, e.g. open:front")
        parsed.append(tuple(pair.split(":")))
    table = entanglement_table(files, parsed, out, bootstrap, seed, null_samples)
    typer.echo(format_scores(table["scores"]))
    typer.echo(f"-> {out}/scores.json")


@app.command("train-policy")
def train_policy_command(
    demos: Path = typer.Option(..., "--demos", help="Directory of LIBERO-format demo files (vla-steer collect --suite)."),
    out: Path = typer.Option(..., "--out", help="Model directory (resumes from OUT/checkpoint)."),
    preset: str = typer.Option("default", "--preset", help="default or micro."),
    seed: int = typer.Option(0, "--seed"),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="Override the preset's VLA training steps."),
    base_lm: Optional[Path] = typer.Option(None, "--base-lm", help="Start from this base LM (else pretrain one)."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1,
                                          help="Pin the torch thread count (default: re-tuned while training)."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Two-stage training of the embedded tiny VLA: base LM pretraining, then VLA fine-tuning."""
    import dataclasses

    from interp.models.train import get_preset, train_policy

    chosen = get_preset(preset)
    overrides = {"steps": steps, "threads": threads}
    chosen = dataclasses.replace(chosen, **{k: v for k, v in overrides.items() if v is not None})
    result = train_policy(demos, out, chosen, seed, base_lm=base_lm, quiet=quiet)
    typer.echo(f"trained {chosen.name} ({len(result.losses)} steps, final loss {result.losses[-1]:.3f}) -> {out}")


@app.command("evaluate")
def evaluate_command(
    model: str = typer.Option(..., "--model", help="Model directory, 'random' (the floor) or 'expert' (scripted)."),
    task: Optional[str] = typer.Option(None, "--task", help="Tabletop task, or a LIBERO task name/index."),
    style: str = typer.Option("", "--style"),
    episodes: int = typer.Option(50, "--episodes", min=1),
    seed: int = typer.Option(0, "--seed", help="Episode i starts from seed + i (paired across models)."),
    out: Path = typer.Option(..., "--out", help="Run directory: episodes.jsonl, summary.json, gifs/."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1, help="Default: 400 (LIBERO: per suite)."),
    gifs: int = typer.Option(0, "--gifs", min=0, help="Save GIFs of the first N episodes."),
    env: str = typer.Option("tabletop", "--env", help="tabletop, or libero:<suite>[:<task>] (the [libero] extra)."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Run seeded closed-loop episodes of a policy; resumable (finished episodes are kept)."""
    from rollouts.runner import EvalConfig, evaluate

    from rollouts.experiment import load_policy

    if task is None and env.count(":") < 2:
        raise VlaSteerError("name the task: --task NAME (see `vla-steer tasks`), or --env libero:<suite>:<task>")
    task = task or env.split(":", 2)[2]
    config = EvalConfig(task, style, episodes, seed, max_steps, gifs=gifs, env=env)
    summary = evaluate(load_policy(model, seed), config, out, quiet=quiet)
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


@app.command("activations")
def activations_command(
    model: Path = typer.Argument(..., help="Local model directory (tiny VLA, base LM or HF causal LM)."),
    out: Path = typer.Option(..., "--out", help="Activation store (HDF5) to create or resume."),
    layer: int = typer.Option(..., "--layer", help="Capture the residual stream after this block."),
    demos: Optional[Path] = typer.Option(None, "--demos", help="LIBERO-format HDF5 file or directory of them."),
    text: Optional[Path] = typer.Option(None, "--text", help="Text corpus, one sequence per line (text-only model)."),
    positions: str = typer.Option("instruction", "--positions", help="all | last | kinds, e.g. 'instruction,image'."),
    batch_size: int = typer.Option(8, "--batch-size", min=1, help="Frames per forward pass."),
    stride: int = typer.Option(1, "--stride", min=1, help="Every N-th demo step."),
    dtype: str = typer.Option("float16", "--dtype", help="float16 | float32."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Start a new store instead of resuming."),
    workers: int = typer.Option(1, "--workers", min=1, help="> 1: shard episodes across workers, then merge."),
    executor: str = typer.Option("local", "--executor", help="local (process pool) or ray."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster address ('auto' or host:port)."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Capture residual-stream activations into an out-of-core store (resumable)."""
    import json

    from tqdm import tqdm

    from interp import activations as A
    from interp.adapters.inspect import load_adapter

    if (demos is None) == (text is None):
        raise VlaSteerError("give exactly one of --demos PATH or --text FILE")
    sources = A.demo_files(demos) if demos is not None else [text]
    record = A.collection_provenance(sources, model=str(model), layer=layer, positions=positions, stride=stride)
    if workers > 1 or executor != "local":
        job = A.ShardJob(str(model), layer, positions, str(out), workers, str(demos) if demos else None,
                         str(text) if text else None, stride, batch_size, dtype, tuple(A.source_tasks(sources, text is not None)),
                         json.dumps(record, default=str))
        with tqdm(total=workers, desc=f"activations L{layer} shards", unit="shard", disable=quiet) as bar:
            merged = A.collect_sharded(job, executor, workers, address, progress=lambda n: bar.update(n - bar.n))
        with A.ActivationStore(merged) as store:
            typer.echo(f"{merged}: {store.n_rows} rows x {store.d_model} from {workers} shards "
                       f"({job.shard_path(0).parent}/)")
        return
    frames = A.demo_frames(demos, stride) if demos is not None else A.text_frames(text)
    adapter = load_adapter(model)
    with tqdm(desc=f"activations L{layer}", unit="frame", disable=quiet) as bar:
        result = A.collect_activations(adapter, frames, layer, positions, out, batch_size=batch_size, dtype=dtype,
                                       model_name=str(model), provenance=record, overwrite=overwrite,
                                       progress=lambda n: bar.update(n - bar.n))
    typer.echo(f"{result.path}: {result.rows} rows x {adapter.d_model} ({result.new_rows} new from {result.frames} "
               f"frames, {result.skipped_frames} frames already stored)")


sae_app = typer.Typer(help="SAELens-format sparse autoencoders: pretrain, finetune, eval, sweep.", no_args_is_help=True)
app.add_typer(sae_app, name="sae")


@sae_app.command("pretrain")
def sae_pretrain_command(
    acts: Path = typer.Option(..., "--acts", help="Activation store of the base LM."),
    out: Path = typer.Option(..., "--out", help="SAELens directory to write."),
    d_sae: int = typer.Option(1024, "--d-sae", min=1),
    architecture: str = typer.Option("standard", "--architecture", help="standard (ReLU + L1) | topk."),
    k: int = typer.Option(32, "--k", min=1, help="Active latents for topk."),
    l1: float = typer.Option(5.0, "--l1", help="L1 coefficient (standard)."),
    lr: float = typer.Option(3e-4, "--lr"),
    batch_size: int = typer.Option(256, "--batch-size", min=1),
    epochs: int = typer.Option(10, "--epochs", min=1),
    normalization: str = typer.Option("expected_average", "--normalization", help="expected_average | none."),
    seed: int = typer.Option(0, "--seed"),
    device: Optional[str] = typer.Option(None, "--device", help="cpu | cuda (default: cuda when present)."),
) -> None:
    """Stage 1: train an SAE on the base LM's residuals with sae-lens's SAETrainer."""
    from sae.train import PretrainConfig, pretrain

    config = PretrainConfig(d_sae=d_sae, architecture=architecture, k=k, l1_coefficient=l1, lr=lr,
                            batch_size=batch_size, epochs=epochs, normalization=normalization, seed=seed, device=device)
    typer.echo(f"wrote {pretrain(acts, out, config)}")


def _finetune_config(lr: float, batch_size: int, l1: float, normalization: str, epochs: int, seed: int,
                     amp: Optional[bool], device: Optional[str], checkpoint_every: int) -> object:
    from sae.finetune import FinetuneConfig

    return FinetuneConfig(lr=lr, batch_size=batch_size, l1_coefficient=l1, normalization=normalization,
                          epochs=epochs, seed=seed, amp=amp, device=device, checkpoint_every=checkpoint_every)


@sae_app.command("finetune")
def sae_finetune_command(
    sae: Path = typer.Option(..., "--sae", help="Base SAELens directory (stage 1, or e.g. Gemma Scope on disk)."),
    acts: Path = typer.Option(..., "--acts", help="Activation store of the VLA."),
    out: Path = typer.Option(..., "--out", help="SAELens directory to write."),
    lr: float = typer.Option(1e-4, "--lr"),
    batch_size: int = typer.Option(128, "--batch-size", min=1),
    l1: float = typer.Option(3e-5, "--l1"),
    normalization: str = typer.Option("none", "--normalization", help="none | l2 | expected_average."),
    epochs: int = typer.Option(10, "--epochs", min=1),
    seed: int = typer.Option(0, "--seed"),
    amp: Optional[bool] = typer.Option(None, "--amp/--no-amp", help="bf16 autocast (default: on with CUDA)."),
    device: Optional[str] = typer.Option(None, "--device"),
    checkpoint_every: int = typer.Option(1000, "--checkpoint-every", min=0, help="Steps (0: epoch ends only)."),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="Continue from OUT.checkpoints if present."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Stage 2: fine-tune only the encoder (decoder frozen) on the VLA's residuals."""
    from sae.finetune import finetune

    config = _finetune_config(lr, batch_size, l1, normalization, epochs, seed, amp, device, checkpoint_every)
    result = finetune(sae, acts, out, config, resume=resume, quiet=quiet)
    last = result.history[-1] if result.history else {}
    typer.echo(f"wrote {out} after {result.steps} steps (last mse {last.get('mse', float('nan')):.4g}, "
               f"l0 {last.get('l0', float('nan')):.1f})")


@sae_app.command("eval")
def sae_eval_command(
    sae: Path = typer.Option(..., "--sae", help="SAELens directory."),
    acts: Path = typer.Option(..., "--acts", help="Activation store."),
    out: Optional[Path] = typer.Option(None, "--out", help="JSON report (default: <sae>/eval.json)."),
    max_rows: Optional[int] = typer.Option(None, "--max-rows", min=1),
    pca: bool = typer.Option(True, "--pca/--no-pca", help="PCA baseline at the SAE's L0."),
    model: Optional[Path] = typer.Option(None, "--model", help="Policy for action fidelity (with --demos)."),
    demos: Optional[Path] = typer.Option(None, "--demos", help="Logged frames (LIBERO HDF5 file or directory) "
                                                               "for action fidelity."),
    frames: int = typer.Option(200, "--frames", min=1, help="Action fidelity: at most this many frames."),
    stride: int = typer.Option(5, "--stride", min=1, help="Action fidelity: every N-th logged step."),
) -> None:
    """Reconstruction and sparsity metrics of an SAE on a store, with a PCA baseline; with
    --model and --demos also action fidelity (the SAE's reconstruction spliced into the policy)."""
    from sae.metrics import evaluate, format_report

    if (model is None) != (demos is None):
        raise VlaSteerError("action fidelity needs both --model and --demos")
    target = out or sae / "eval.json"
    report = evaluate(sae, acts, out=target, max_rows=max_rows, pca=pca, fidelity_model=model,
                      fidelity_demos=demos, fidelity_frames=frames, fidelity_stride=stride)
    typer.echo(format_report(report))
    typer.echo(f"wrote {target}")


@sae_app.command("sweep")
def sae_sweep_command(
    sae: Path = typer.Option(..., "--sae", help="Base SAELens directory."),
    acts: Path = typer.Option(..., "--acts", help="Activation store to fine-tune on."),
    out: Path = typer.Option(..., "--out", help="Sweep directory (resumable)."),
    lrs: str = typer.Option("3e-5,1e-4,3e-4", "--lrs"),
    l1s: str = typer.Option("1e-5,3e-5,1e-4", "--l1s"),
    norms: str = typer.Option("none,l2,expected_average", "--norms"),
    epochs: int = typer.Option(1, "--epochs", min=1),
    batch_size: int = typer.Option(128, "--batch-size", min=1),
    seed: int = typer.Option(0, "--seed"),
    eval_acts: Optional[Path] = typer.Option(None, "--eval-acts", help="Held-out store for the metrics."),
    eval_max_rows: Optional[int] = typer.Option(None, "--eval-max-rows", min=1),
    keep_saes: bool = typer.Option(False, "--keep-saes", help="Also save every point's SAE."),
    workers: int = typer.Option(1, "--workers", min=1),
    executor: str = typer.Option("local", "--executor", help="local (process pool) or ray."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster address ('auto' or host:port)."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """The paper's sweep: lr x L1 x normalisation; CSV + markdown table, loss curves, L0-MSE frontier."""
    from sae.sweep import SweepConfig, run_sweep

    def floats(text: str) -> tuple[float, ...]:
        try:
            return tuple(float(v) for v in text.split(","))
        except ValueError:
            raise VlaSteerError(f"expected comma-separated numbers, got {text!r}") from None

    base = _finetune_config(1e-4, batch_size, 3e-5, "none", epochs, seed, None, None, 0)
    config = SweepConfig(floats(lrs), floats(l1s), tuple(n.strip() for n in norms.split(",")), base,
                         eval_max_rows, keep_saes)
    result = run_sweep(sae, acts, out, config, eval_acts=eval_acts, quiet=quiet, executor=executor,
                       workers=workers, address=address)
    typer.echo(f"{len(result.ran)} points run, {len(result.skipped)} already done -> {result.files['markdown']}")


@app.command("value-vectors")
def value_vectors_command(
    model: Path = typer.Argument(..., help="Local model directory."),
    out: Path = typer.Option(..., "--out", help="Directory for top_tokens.jsonl/.txt, action_token_fraction.json/.png."),
    top_k: int = typer.Option(10, "--top-k", min=1, help="Tokens kept per value vector."),
    final_norm: bool = typer.Option(False, "--final-norm", help="Apply the model's final norm before projecting."),
    layers: str = typer.Option("full", "--layers", help="full, early, late or explicit, e.g. '0-3,7'."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Project every FFN value vector onto the vocabulary; count the neurons dominated by action tokens."""
    from tqdm import tqdm

    from interp.adapters.inspect import load_adapter
    from interp.token_space import layer_range
    from interp.value_vectors import write_value_vector_report

    adapter = load_adapter(model)
    chosen = layer_range(layers, adapter.n_layers)
    with tqdm(total=len(chosen), desc="value vectors", unit="layer", disable=quiet) as bar:
        stats = write_value_vector_report(adapter, out, top_k, final_norm, chosen, source=model,
                                          progress=lambda _layer: bar.update())
    per_layer = ", ".join(f"L{row['layer']} {row['fraction']:.2f}" for row in stats["per_layer"])
    typer.echo(f"wrote {out}/top_tokens.jsonl and top_tokens.txt; value vectors dominated by action tokens: "
               f"{stats['overall_fraction']:.1%} overall ({per_layer}) -> {out}/action_token_fraction.json")


@app.command("clusters")
def clusters_command(
    model: Path = typer.Argument(..., help="Local model directory."),
    out: Path = typer.Option(..., "--out", help="Clusters YAML to write (the t-SNE figure goes beside it)."),
    concept: Optional[str] = typer.Option(None, "--concept", help="A word, or comma-separated synonyms."),
    method: str = typer.Option("knn", "--method", help="knn, kmeans or random."),
    size: Optional[int] = typer.Option(None, "--size", min=1, help="Neurons (default 10; kmeans: whole cluster)."),
    layers: str = typer.Option("full", "--layers", help="full, early, late or explicit, e.g. '0-3,7'."),
    seed: int = typer.Option(0, "--seed"),
    n_clusters: int = typer.Option(10, "--n-clusters", min=1, help="k-means clusters (the paper: 40 for pi0.5)."),
    top_k: int = typer.Option(5, "--top-k", min=1, help="Tokens per neuron in its semantic embedding."),
    final_norm: bool = typer.Option(False, "--final-norm", help="Project after the model's final norm."),
    like: Optional[Path] = typer.Option(None, "--like", help="random: as many neurons per layer as this clusters file."),
    top_tokens: Optional[Path] = typer.Option(None, "--top-tokens", help="Reuse a `value-vectors --out` directory."),
    figure: bool = typer.Option(True, "--figure/--no-figure", help="Write the t-SNE figure (<out>.tsne.png)."),
) -> None:
    """Choose a concept's FFN neurons in token space (Häon et al.'s knn, k-means, or a random control)."""
    from interp.adapters.inspect import load_adapter
    from interp.token_space import cluster_summary, find_cluster, load_cluster, plot_tsne, save_cluster
    from interp.value_vectors import read_top_tokens

    adapter = load_adapter(model)
    reference = load_cluster(like, adapter) if like is not None else None
    top = read_top_tokens(top_tokens) if top_tokens is not None else None
    size = size if size is not None or method == "kmeans" else 10
    search = find_cluster(adapter, concept, method, size, layers, seed, top_k, n_clusters, final_norm,
                          like=reference, top=top, source=model)
    save_cluster(search.cluster, out)
    typer.echo(cluster_summary(search.cluster))
    if figure:
        typer.echo(f"figure {plot_tsne(search, out.with_suffix('.tsne.png'), seed, n_clusters)}")
    typer.echo(f"wrote {search.cluster.size} neurons to {out}")


@app.command("probe-steer")
def probe_steer_command(
    model: Path = typer.Argument(..., help="Local model directory of a policy that acts."),
    clusters: list[Path] = typer.Option(..., "--clusters", help="Clusters YAML (repeatable)."),
    demos: Path = typer.Option(..., "--demos", help="LIBERO-format HDF5 of logged observations."),
    out: Path = typer.Option(..., "--out", help="Directory for probe.json and probe.txt."),
    alpha: list[float] = typer.Option([6.0], "--alpha", help="Override value (repeatable)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random control clusters and the bootstrap."),
    stride: int = typer.Option(1, "--stride", min=1, help="Use every N-th logged step."),
    max_demos: Optional[int] = typer.Option(None, "--max-demos", min=1),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1, help="Steps read per demo."),
    phase: str = typer.Option("every_step", "--phase", help="every_step (OpenVLA hook) or prefill (pi0-FAST)."),
    positions: str = typer.Option("all", "--positions", help="all, last, instruction, image, state or action."),
    dictionary: Optional[str] = typer.Option(None, "--dictionary", help="Dictionary name in a Häon-style file."),
    random_control: bool = typer.Option(True, "--random/--no-random", help="Also steer a random cluster."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Open-loop steering probe: how predicted actions on logged observations shift under neuron overrides."""
    from tqdm import tqdm

    from interp.adapters.inspect import load_adapter
    from interp.token_space import load_cluster
    from steering.interventions import ProbeConfig, format_probe_table, probe_steer

    adapter = load_adapter(model)
    loaded = [load_cluster(path, adapter, dictionary) for path in clusters]
    labels = [c.concept or path.stem for c, path in zip(loaded, clusters)]
    if len(set(labels)) < len(labels):
        labels = [path.stem for path in clusters]
    config = ProbeConfig(alphas=alpha, seed=seed, stride=stride, max_demos=max_demos, max_steps=max_steps,
                         positions=positions, phase=phase, random_control=random_control)
    with tqdm(desc="probe", unit="act", disable=quiet) as bar:
        report = probe_steer(adapter, list(zip(labels, loaded)), demos, out, config, progress=bar.update)
    typer.echo(format_probe_table(report))
    typer.echo(f"wrote {out}/probe.json and {out}/probe.txt")


@app.command("demo")
def demo_command(
    out: Path = typer.Option(Path("runs/demo"), "--out", help="Where every stage writes; reruns resume."),
    quick: bool = typer.Option(False, "--quick", help="Fewer demos, epochs and episodes (about 3 minutes)."),
    workers: int = typer.Option(2, "--workers", min=1),
    model: Optional[Path] = typer.Option(None, "--model", help="Tiny-VLA directory (default: the shipped one)."),
    base_lm: Optional[Path] = typer.Option(None, "--base-lm", help="Its base LM (default: the shipped one)."),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """The whole method on the embedded defaults, ending in OUT/index.html."""
    from steering.pipeline import DemoConfig, run_demo

    run_demo(DemoConfig(out, quick, seed, workers, model, base_lm), echo=typer.echo)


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
