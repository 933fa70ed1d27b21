"""The `vla-steer` command. It only parses arguments and calls library functions.

Heavy imports (torch, mujoco, h5py, sae_lens, matplotlib) happen inside each command so that
`vla-steer --help` stays instant.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from vla_steer.errors import VlaSteerError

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
    episodes: Optional[int] = typer.Option(None, "--episodes", min=1, help="Demos per file (default 50; suite 30)."),
    seed: int = typer.Option(0, "--seed"),
    suite: Optional[str] = typer.Option(None, "--suite", help="'default': every task and style, into --out/."),
    image_size: Optional[int] = typer.Option(None, "--image-size", min=16, help="Camera resolution (default 128; suite 64)."),
    workers: int = typer.Option(2, "--workers", min=1, help="Processes for --suite."),
    perturb: Optional[float] = typer.Option(None, "--perturb", min=0.0, max=1.0,
                                            help="Share of episodes with recovery pushes, marked in each demo's "
                                                 "vla_steer_perturbed attribute (default 0; suite 0.5)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="--suite: collect every file again (a resume keeps "
                                                              "only files made with the same settings)."),
    expert_version: Optional[int] = typer.Option(None, "--expert-version",
                                                 help="Which mistakes the perturbed episodes act out: 3 (the default: "
                                                      "drawer-handle misses, the shipped tiny VLA's suite) or 4 (also "
                                                      "knob-cap landings and missed bowl grasps)."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Collect scripted-expert demonstrations in LIBERO's HDF5 schema."""
    from rollouts import collect as C
    from vla_steer.errors import UnknownNameError

    expert_version = C.EXPERT_VERSION if expert_version is None else expert_version
    if expert_version not in C.COLLECTABLE_VERSIONS:
        raise UnknownNameError("expert version", str(expert_version), [str(v) for v in C.COLLECTABLE_VERSIONS])
    if suite is not None:
        if suite != "default":
            raise UnknownNameError("suite", suite, ["default"])
        size = image_size or C.SUITE_IMAGE_SIZE
        eps = C.SUITE_EPISODES if episodes is None else episodes
        fraction = C.SUITE_PERTURB_FRACTION if perturb is None else perturb
        result = C.collect_suite(out, eps, seed, workers, size, quiet, fraction, overwrite=overwrite,
                                 expert_version=expert_version)
        typer.echo(f"{result.describe()} ({eps} demos each) to {out}/ (manifest: {result.manifest})")
        return
    if task is None:
        from rollouts.tasks import TASKS

        raise UnknownNameError("task (give --task NAME or --suite default)", "", sorted(TASKS))
    from tqdm import tqdm

    episodes = 50 if episodes is None else episodes
    job = C.CollectJob(task, style, episodes, seed, out, image_size or 128, perturb or 0.0, expert_version)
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


def _trust_option() -> object:
    return typer.Option(False, "--trust-remote-code", help="Build a model directory that ships its own Python code "
                        "(config.json auto_map, e.g. an OpenVLA checkpoint) by running that code: only for a "
                        "checkpoint you trust. Off: such a directory is refused.")


def _unnorm_option() -> object:
    return typer.Option(None, "--unnorm-key", help="OpenVLA: the dataset in config.json's norm_stats whose action "
                        "statistics un-normalise actions (needed to act when it has several).")


@app.command("inspect")
def inspect_command(
    model: Path = typer.Argument(..., help="Local model directory (tiny VLA, base LM or HF causal LM), or a "
                                           "shipped checkpoint's name (`vla-steer models`)."),
    verify: bool = typer.Option(False, "--verify", help="Only recompute the saved golden outputs (tiny VLA, base "
                                                        "LM): one line if they match, else the first differing "
                                                        "sample and exit 2."),
    write_golden: bool = typer.Option(False, "--write-golden", help="(Re)write the golden outputs from what this "
                                                                    "environment computes: only in a trusted install."),
    sanity: bool = typer.Option(False, "--sanity", help="Check the model computes what the toolkit assumes: actions "
                                                        "differ for black vs white frames and for two instructions, "
                                                        "cached decode equals uncached, hooks see prefill / decode, "
                                                        "value-vector shapes; names each failed check, exit 2."),
    trust_remote_code: bool = _trust_option(),
    unnorm_key: Optional[str] = _unnorm_option(),
) -> None:
    """Print a model's layers, widths, vocabulary, action tokens and resolved module paths."""
    from interp.adapters.inspect import inspect_model

    if sanity:
        from interp.adapters.inspect import load_adapter
        from interp.adapters.sanity import run_sanity
        from vla_steer.errors import ModelError

        report = run_sanity(load_adapter(model, trust_remote_code, unnorm_key), str(model))
        typer.echo(report.text())
        if report.failed:
            raise ModelError(f"{model} fails the sanity checks: {', '.join(report.failed)} (details above)")
        return
    if verify or write_golden:
        from interp.models.golden import verify_model_dir, write_model_dir_golden

        if write_golden:
            typer.echo(write_model_dir_golden(model))
        if verify:
            typer.echo(verify_model_dir(model))
        return
    typer.echo(inspect_model(model, trust_remote_code, unnorm_key))


@app.command("models")
def models_command() -> None:
    """List the shipped checkpoints: every --model takes their names, from any directory."""
    from interp.models import shipped_checkpoints

    rows = shipped_checkpoints()
    width = max(len(row["name"]) for row in rows)
    for row in rows:
        size = f"{row['bytes'] / 1e6:.1f} MB" if row["exists"] else "missing"
        typer.echo(f"{row['name']:<{width}}  {row['kind'] or '-':<8}  {size:>8}  {row['path']}")
        typer.echo(f"{'':<{width}}  {row['description']}")
    typer.echo(f"use a name wherever a model directory goes, e.g. `vla-steer inspect {rows[0]['name']}` or "
               f"`--model {rows[0]['name']}` (a folder of that name in the working directory takes precedence)")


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
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar, and only the output path."),
    trust_remote_code: bool = _trust_option(),
) -> None:
    """Mean-difference steering vectors (residual, PCA, SAE latent and decoded, cluster) from segments."""
    from interp.adapters.inspect import load_adapter
    from interp.token_space import load_cluster
    from sae.io import load_sae
    from vla_steer.files import provenance
    from steering.vectors import check_sae_widths, compute_vectors, load_manifest, save_vectors

    data = load_manifest(manifest)            # input errors first, before the model loads
    adapter = load_adapter(model, trust_remote_code)
    saes = {}
    for item in sae:
        name, _, path = item.rpartition("=")
        saes[name or Path(path).name] = load_sae(path)
    check_sae_widths(adapter, saes)
    cluster = load_cluster(clusters, adapter) if clusters else None
    from tqdm import tqdm

    with tqdm(desc=f"vectors {concept} L{layer}", unit="frame", disable=quiet) as bar:
        def tick(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        vectors = compute_vectors(adapter, data, concept, layer, positive=positive, saes=saes, cluster=cluster,
                                  positions=positions, stride=stride, progress=tick)
    sources = [manifest, *(Path(p.rpartition("=")[2]) / "cfg.json" for p in sae)] + ([clusters] if clusters else [])
    save_vectors(vectors, out, provenance(sources, model=str(model), layer=layer, positions=positions))
    for name, mv in vectors.methods.items():
        if not quiet:
            typer.echo(f"{name:<20} {mv.space:<8} width {len(mv.direction):>5}  "
                       f"|v| {float((mv.direction ** 2).sum() ** 0.5):.3f}")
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


@app.command("train-pi05")
def train_pi05_command(
    demos: Path = typer.Option(..., "--demos", help="Directory of LIBERO-format demo files (vla-steer collect --suite)."),
    out: Path = typer.Option(..., "--out", help="Model directory (the base LM goes to OUT/base_lm)."),
    preset: str = typer.Option("default", "--preset", help="default, long (4500 steps), perceive / "
                                                            "perceive-keypoints (a scene estimate in the prompt's state), "
                                                            "perceive-keypoints-ordered (its bin numbers "
                                                            "embedded in order), short, ema, uninsulated or micro."),
    seed: int = typer.Option(0, "--seed"),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="Override the preset's policy training steps."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1,
                                          help="Data-parallel processes, one core each, sharing every batch "
                                               "(default: the preset's, 2; micro's 1). A seed fixes the run, the "
                                               "same for any count up to float rounding; on 2 cores, 2 train the "
                                               "default in ~13 min, one process in ~20."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Train the embedded tiny pi0.5 (Gemma base LM, then knowledge + flow-matching action expert)."""
    from interp.models.train_pi05 import train_pi05

    if not demos.is_dir():
        raise VlaSteerError(f"--demos {demos}: expected a directory of LIBERO-format .hdf5 demo files "
                            "(`vla-steer collect --suite default --out DIR`)")
    result = train_pi05(demos, out, preset, seed, quiet, steps, workers)
    losses = ", ".join(f"{k} {v:.3f}" for k, v in result.final_losses.items())
    typer.echo(f"trained tiny pi0.5 ({result.steps} steps, {result.seconds:.0f} s, {result.workers} x "
               f"{result.threads} threads; final losses {losses}) -> {result.out}")


@app.command("train-policy")
def train_policy_command(
    demos: Path = typer.Option(..., "--demos", help="Directory of LIBERO-format demo files (vla-steer collect --suite)."),
    out: Path = typer.Option(..., "--out", help="Model directory (resumes from OUT/checkpoint)."),
    preset: str = typer.Option("default", "--preset", help="default or micro."),
    seed: int = typer.Option(0, "--seed"),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="Override the preset's VLA training steps."),
    base_lm: Optional[Path] = typer.Option(None, "--base-lm", help="Start from this base LM directory or shipped "
                                                                   "name, e.g. base-lm (else pretrain one)."),
    threads: Optional[int] = typer.Option(None, "--threads", min=1,
                                          help="Torch thread count, fixed for the run and recorded (default: the "
                                               "CPUs available); a resume keeps its checkpoint's."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Two-stage training of the embedded tiny VLA: base LM pretraining, then VLA fine-tuning."""
    import dataclasses
    import warnings

    from interp.models.train import ThreadCountWarning, get_preset, train_policy

    if demos.is_file():
        raise VlaSteerError(f"--demos {demos}: is a file; expected a directory of LIBERO-format .hdf5 demo files "
                            "(every *.hdf5 in it is read): move the file into a folder of its own and pass that, "
                            "or collect one with `vla-steer collect --suite default --out DIR`")
    chosen = get_preset(preset)
    overrides = {"steps": steps, "threads": threads}
    chosen = dataclasses.replace(chosen, **{k: v for k, v in overrides.items() if v is not None})
    if base_lm is not None:
        from interp.models import resolve_model

        base_lm = resolve_model(base_lm)             # e.g. --base-lm base-lm, the shipped one
    shown = warnings.showwarning

    def show(message, category, *args, **kwargs):  # a resume keeping its recorded thread count says so, plainly
        if issubclass(category, ThreadCountWarning):
            return typer.echo(f"note: {message}", err=True)
        return shown(message, category, *args, **kwargs)

    with warnings.catch_warnings():
        warnings.simplefilter("always", ThreadCountWarning)
        warnings.showwarning = show
        result = train_policy(demos, out, chosen, seed, base_lm=base_lm, quiet=quiet)
    typer.echo(f"trained {chosen.name} ({len(result.losses)} steps, {result.threads} threads, "
               f"final loss {result.losses[-1]:.3f}) -> {out}")


@app.command("evaluate")
def evaluate_command(
    model: str = typer.Option(..., "--model", help="Model directory, a shipped checkpoint's name (`vla-steer models`), "
                                                   "'random' (the floor) or 'expert' (scripted)."),
    task: Optional[str] = typer.Option(None, "--task", help="Tabletop task, or a LIBERO task name/index."),
    style: str = typer.Option("", "--style"),
    episodes: int = typer.Option(50, "--episodes", min=1),
    seed: int = typer.Option(0, "--seed", help="Episode i starts from seed + i (paired across models)."),
    out: Path = typer.Option(..., "--out", help="Run directory: episodes.jsonl, summary.json, gifs/."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", min=1, help="Default: 400 (LIBERO: per suite)."),
    gifs: int = typer.Option(0, "--gifs", min=0, help="Save GIFs of the first N episodes."),
    env: str = typer.Option("tabletop", "--env", help="tabletop, or libero:<suite>[:<task>] (the \\[libero] extra)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Delete the run in --out and start over (a resume "
                                                              "must match its config.json: model, weights, settings)."),
    batch: int = typer.Option(1, "--batch", min=1, help="Episodes run in lockstep, one batched policy call per step."),
    steer: Optional[Path] = typer.Option(None, "--steer", help="Steering spec (YAML: type, direction file, layer, "
                                                               "positions, phase, alpha) applied in every episode, "
                                                               "e.g. steering/presets/tiny-vla-default/faster.yaml."),
    quiet: bool = typer.Option(False, "--quiet"),
    trust_remote_code: bool = _trust_option(),
    unnorm_key: Optional[str] = _unnorm_option(),
    threads: Optional[int] = typer.Option(None, "--threads", min=1,
                                          help="Torch threads of this process (default: torch's, one per core). "
                                               "Give 1 when several evaluate processes share the machine: with "
                                               "torch's default they spin against each other (~20x slower here)."),
) -> None:
    """Run seeded closed-loop episodes of a policy (optionally steered); resumable (finished episodes are kept)."""
    from rollouts.runner import EvalConfig, evaluate

    if threads is not None:
        import torch

        torch.set_num_threads(threads)

    from interp.adapters.inspect import LoadOptions
    from rollouts.experiment import load_policy

    if task is None and env.count(":") < 2:
        raise VlaSteerError("name the task: --task NAME (see `vla-steer tasks`), or --env libero:<suite>:<task>")
    task = task or env.split(":", 2)[2]
    config = EvalConfig(task, style, episodes, seed, max_steps, gifs=gifs, env=env)
    if model not in ("random", "expert"):
        from interp.models import resolve_model

        model = str(resolve_model(model))            # a shipped checkpoint's name works from any directory
    if steer is not None:
        from rollouts.spec import load_steer_spec

        load_steer_spec(steer)                       # its own errors first, before the model loads
        if model in ("random", "expert"):
            raise VlaSteerError(f"--steer {steer}: steers a model's internals; --model {model!r} has none")
    # load_policy recomputes a saved model's golden outputs (ModelError, exit 2) before any episode starts
    policy = load_policy(model, seed, LoadOptions(trust_remote_code, unnorm_key))
    intervention = identity = None
    if steer is not None:
        from steering.interventions import load_steer_intervention

        intervention, identity = load_steer_intervention(steer, policy, model)
    summary = evaluate(policy, config, out, quiet=quiet, model=model, overwrite=overwrite, batch=batch,
                       intervention=intervention, intervention_identity=identity)
    low, high = summary["success_ci95"]
    typer.echo(f"{task} {style or 'default'}: success {summary['successes']}/{summary['episodes'] - summary['errors']}"
               f" = {summary['success_rate']:.0%} (95% CI {low:.0%}-{high:.0%}), errors {summary['errors']}, "
               f"displacement/step {summary['displacement_per_step'] * 1000:.2f} mm, "
               f"mean length {summary['length']:.0f} -> {out}/summary.json")


@app.command("site-vectors")
def site_vectors_command(
    model: str = typer.Argument(..., help="Model directory or shipped name."),
    a: list[Path] = typer.Option(..., "--a", help="Demo file(s) of side A, the concept (e.g. the quickly demos); "
                                                  "repeatable."),
    b: list[Path] = typer.Option([], "--b", help="Demo file(s) of side B (e.g. the default-style demos); with "
                                                "--a-style / --b-style, more observations for both sides."),
    concept: str = typer.Option(..., "--concept", help="Name of the direction, e.g. 'faster'."),
    layer: int = typer.Option(..., "--layer", min=0, help="Residual stream after this block."),
    out: Path = typer.Option(..., "--out", help="vectors .safetensors file."),
    positions: str = typer.Option("state", "--positions", help="instruction | image | state | action | all | last."),
    phase: str = typer.Option("prefill", "--phase", help="prefill (the prompt pass) or every_step (the whole decode: "
                                                         "needed for action positions)."),
    stride: int = typer.Option(1, "--stride", min=1, help="Every N-th frame of each demo."),
    sae: list[Path] = typer.Option([], "--sae", help="SAE directory (SAELens format, trained at this site); repeatable: "
                                                    "adds its latent mean difference (sae:<dir name>) and the top "
                                                    "features, the choice for a sae_feature condition."),
    a_style: Optional[str] = typer.Option(None, "--a-style", help="Prompt contrast: every frame of the demos with "
                                                                  "its task's instruction in this style (e.g. high) "
                                                                  "as side A ..."),
    b_style: Optional[str] = typer.Option(None, "--b-style", help="... and in this one as side B ('default': no "
                                                                  "style word). Same observations on both sides."),
    quiet: bool = typer.Option(False, "--quiet"),
    trust_remote_code: bool = _trust_option(),
) -> None:
    """Steering directions at one site (layer x positions x phase) from two sets of whole demos: mean difference and
    PCA of A vs B, e.g. quickly vs default demos of the same tasks (no segmentation: a style contrast); with --sae,
    also each SAE's latent mean difference and its features ranked by it. With --a-style/--b-style, a prompt
    contrast instead: the same frames under two instructions, so only the instruction differs."""
    from interp.adapters.inspect import load_adapter
    from interp.hooks import NAMED_POSITIONS, PHASES
    from interp.models import resolve_model
    from steering.vectors import (compute_vectors, demo_manifest, prompt_contrast_vectors, save_vectors,
                                  top_features_line)
    from vla_steer.files import provenance

    if positions not in NAMED_POSITIONS or phase not in PHASES:
        raise VlaSteerError(f"--positions {positions!r} / --phase {phase!r}: expected one of "
                            f"{', '.join(NAMED_POSITIONS)} / {', '.join(PHASES)}")
    prompt_contrast = a_style is not None or b_style is not None
    if prompt_contrast and (a_style is None or b_style is None):
        raise VlaSteerError("give both --a-style and --b-style (a prompt contrast), or neither")
    if not prompt_contrast and not b:
        raise VlaSteerError("--b: give side B's demo files (or --a-style and --b-style for a prompt contrast)")
    manifest = None if prompt_contrast else demo_manifest(a, b, concept, f"not-{concept}")
    path = resolve_model(model)
    adapter = load_adapter(path, trust_remote_code)
    if layer >= adapter.n_layers:
        raise VlaSteerError(f"--layer {layer}: {model} has layers 0..{adapter.n_layers - 1}")
    from tqdm import tqdm

    from rollouts.runner import model_identity

    with tqdm(desc=f"site-vectors {concept} L{layer} {positions}", unit="frame", disable=quiet) as bar:
        def tick(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        options = dict(positions=positions, stride=stride, progress=tick, phase=phase,
                       saes=_site_saes(sae, layer, positions))
        vectors = (prompt_contrast_vectors(adapter, [*a, *b], _style(a_style), _style(b_style), concept, layer, **options)
                   if prompt_contrast else compute_vectors(adapter, manifest, concept, layer, **options))
    vectors.metadata.update({"model": model, "weights_sha256": model_identity(path)["weights_sha256"],
                             "d_model": int(adapter.d_model), "n_layers": int(adapter.n_layers)})
    save_vectors(vectors, out, provenance([*a, *b], model=model, layer=layer, positions=positions, phase=phase,
                                          stride=stride, command=_command_line()))
    typer.echo(f"{concept}: L{layer} {positions} ({phase}), |mean difference| "
               f"{float((vectors.methods['residual'].direction ** 2).sum() ** 0.5):.3f} -> {out}")
    for name in (m for m in vectors.methods if m.startswith("sae:") and not m.endswith(":dec")):
        typer.echo(f"{name}: {top_features_line(vectors.methods[name])}")


def _style(name: str) -> str:
    """A style option's value: 'default' (or empty) is the instruction without a style word."""
    return "" if name in ("default", "") else name


def _site_saes(paths: list[Path], layer: int, positions: str) -> dict:
    """The --sae directories, loaded; one trained at another layer or on other positions is refused (its
    features would be read off a site it never saw)."""
    from sae.io import load_sae, sae_site

    saes = {}
    for path in paths:
        trained = sae_site(path)
        if trained.get("hook_layer") not in (None, layer) or trained.get("positions") not in (None, positions):
            raise VlaSteerError(f"--sae {path}: trained at layer {trained.get('hook_layer')}, positions "
                                f"{trained.get('positions')!r} (cfg.json metadata); expected --layer {layer} "
                                f"--positions {positions}")
        saes[path.name] = load_sae(path)
    return saes


def _command_line() -> str:
    import shlex

    return shlex.join(["vla-steer", *sys.argv[1:]])


@app.command("steer-spec")
def steer_spec_command(
    vectors: Path = typer.Option(..., "--vectors", help="Direction file (vla-steer site-vectors / vectors / probe)."),
    out: Path = typer.Option(..., "--out", help="Steering spec YAML to write (the vectors path is stored relative "
                                                "to it)."),
    model: str = typer.Option(..., "--model", help="The model the direction belongs to (its digest is recorded)."),
    method: str = typer.Option("residual", "--method", help="Method in the vectors file."),
    positions: Optional[str] = typer.Option(None, "--positions", help="Default: the positions the file was made at."),
    phase: str = typer.Option("every_step", "--phase"),
    alpha: Optional[float] = typer.Option(None, "--alpha", help="The scale; or choose it with --tuning."),
    tuning: Optional[Path] = typer.Option(None, "--tuning", help="Experiment run of an alpha sweep of this direction "
                                                                 "(condition --condition): pick the alpha there."),
    condition: Optional[str] = typer.Option(None, "--condition", help="With --tuning: the swept condition's name."),
    metric: str = typer.Option("displacement_per_step", "--metric", help="With --tuning: displacement_per_step or "
                                                                         "peak_height."),
    goal: float = typer.Option(0.4, "--goal", help="With --tuning: the wanted change vs unsteered: relative for "
                                                   "displacement (0.4 = +40 %, -0.3 = -30 %), metres for peak_height."),
    min_success: float = typer.Option(0.8, "--min-success", help="With --tuning: success kept, as a share of "
                                                                 "unsteered's."),
) -> None:
    """Write a steering spec file for a direction; with --tuning, alpha is read off the sweep: of the alphas that
    keep --min-success and reach --goal, the one keeping the most success (none reaching it: the closest)."""
    from steering.steer_specs import choose_alpha, write_steer_spec

    if (alpha is None) == (tuning is None):
        raise VlaSteerError("give exactly one of --alpha or --tuning (with --condition)")
    choice = None
    if tuning is not None:
        if condition is None:
            raise VlaSteerError("--tuning needs --condition, the name of the swept condition in that run")
        choice = choose_alpha(tuning, condition, metric, goal, min_success)
        alpha = choice["alpha"]
    path = write_steer_spec(out, vectors, model, alpha, method=method, positions=positions, phase=phase,
                            command=_command_line(), choice=choice)
    typer.echo(f"alpha {alpha:g}" + (f" ({choice['reason']})" if choice else "") + f" -> {path}")


experiment_app = typer.Typer(help="Steering experiments: conditions x tasks x paired seeds.", no_args_is_help=True)
app.add_typer(experiment_app, name="experiment")


@experiment_app.command("run")
def experiment_run_command(
    spec: Path = typer.Argument(..., help="Experiment spec (YAML)."),
    out: Path = typer.Option(..., "--out", help="Run directory (episodes.jsonl, summary.json, gifs/)."),
    workers: int = typer.Option(1, "--workers", min=1, help="Workers, each holding one model."),
    executor: str = typer.Option("local", "--executor", help="local (process pool) or ray."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster: 'auto' or host:port; none starts a local Ray."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Delete the run in --out and start over (a resume "
                                                              "must match its config.json: model, weights, conditions)."),
    batch: int = typer.Option(1, "--batch", min=1, help="Episodes per worker run in lockstep (any tasks and "
                                                        "conditions), one batched policy call per step."),
    quiet: bool = typer.Option(False, "--quiet"),
    trust_remote_code: bool = _trust_option(),
    unnorm_key: Optional[str] = _unnorm_option(),
) -> None:
    """Run (or resume) an experiment; finished episodes are never repeated."""
    from interp.adapters.inspect import LoadOptions
    from rollouts.experiment import load_spec, run_experiment

    loaded = load_spec(spec)
    with _removed_on_error(out, keep=_holds_episodes):
        summary = run_experiment(loaded, out, workers=workers, quiet=quiet, executor=executor, address=address,
                                 overwrite=overwrite, batch=batch, load=LoadOptions(trust_remote_code, unnorm_key))
    for point, s in summary["conditions"].items():
        typer.echo(f"{point:<32} success {s['success_rate']:.0%}  displacement/step "
                   f"{s['displacement_per_step'] * 1000:.2f} mm  ({s['episodes']} episodes, {s['errors']} crashed)")
    typer.echo(f"-> {out}/summary.json; `vla-steer report {out}` for the HTML report")
    _check_crashes(out, summary)


def _shards_hold_rows(shard_dir: Path) -> bool:
    """Whether a failed sharded collection committed rows worth resuming."""
    from interp.activations import ActivationStore

    for path in shard_dir.glob("*.h5"):
        try:
            with ActivationStore(path) as store:
                if store.n_rows:
                    return True
        except VlaSteerError:
            return True                       # not ours to judge: keep the folder
    return False


def _holds_episodes(run: Path) -> bool:
    from rollouts.runner import EPISODES_FILE

    episodes = run / EPISODES_FILE
    return episodes.is_file() and episodes.stat().st_size > 0


def _removed_on_error(path: Path, keep=None):
    """Bad input leaves nothing behind: a file or folder that did not exist before this command is
    removed again when the command fails, unless ``keep(path)`` says it already holds results."""
    from contextlib import contextmanager

    @contextmanager
    def guard():
        existed = path.exists() or path.is_symlink()
        try:
            yield
        except BaseException:
            if not existed and path.exists() and not (keep is not None and keep(path)):
                import shutil

                shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
            raise

    return guard()


def _check_crashes(out: Path, summary: dict) -> None:
    """A condition whose every episode crashed measured nothing: say so (stderr); when that is
    every episode of the run, fail (exit 2) naming the first error."""
    from rollouts.runner import read_episodes

    conditions = summary.get("conditions", {})
    dead = [point for point, s in conditions.items() if s["episodes"] and s["errors"] == s["episodes"]]
    if not dead:
        return
    errors = {}
    for record in read_episodes(out):
        if record.get("error"):
            errors.setdefault(record["condition"], " ".join(str(record["error"]).split()))
    if len(dead) == len(conditions):
        first = next(iter(errors.values()), "unknown")
        raise VlaSteerError(f"every episode of {out} crashed ({sum(s['episodes'] for s in conditions.values())} "
                            f"episodes); nothing was measured. First error: {first} (all in {out}/episodes.jsonl)")
    for point in dead:
        typer.echo(f"warning: every episode of {point} crashed: {errors.get(point, 'unknown')}", err=True)


@app.command("report")
def report_command(
    run: Path = typer.Argument(..., help="Experiment run directory."),
    out: Optional[Path] = typer.Option(None, "--out", help="HTML file (default RUN/report.html); with --markdown, "
                                                           "also write the table there."),
    markdown: bool = typer.Option(False, "--markdown", help="Print the headline table (success with intervals, "
                                                            "displacement, paired and McNemar columns) as markdown."),
) -> None:
    """Write one self-contained HTML report of an experiment (or, --markdown, its headline table)."""
    if markdown:
        from rollouts.report import build_markdown

        typer.echo(build_markdown(run, out), nl=False)
        return
    from rollouts.report import build_report

    typer.echo(f"wrote {build_report(run, out)}")


@app.command("frontier")
def frontier_command(
    run: Path = typer.Argument(..., help="Experiment run directory with unsteered and alpha-swept conditions."),
    metric: str = typer.Option("displacement_per_step", "--metric", help="displacement_per_step (relative change) "
                                                                         "or peak_height (change in cm)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Directory for frontier.json and frontier.png "
                                                           "(default: RUN)."),
    task: Optional[str] = typer.Option(None, "--task", help="One task's episodes only (frontier_TASK.json/.png)."),
) -> None:
    """Target effect vs success retained, per method and alpha, paired with unsteered: figure, JSON, markdown table."""
    from rollouts.frontier import frontier_files, frontier_markdown, run_frontier

    result = run_frontier(run, metric, out, task)
    typer.echo(frontier_markdown(result))
    where = out or run
    typer.echo("wrote " + " and ".join(str(where / name) for name in frontier_files(task)))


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
    keep_shards: bool = typer.Option(False, "--keep-shards", help="With --workers: keep OUT.shards/ and make OUT a "
                                                                  "view of it (no copy) instead of one file."),
    quiet: bool = typer.Option(False, "--quiet"),
    trust_remote_code: bool = _trust_option(),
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
                         json.dumps(record, default=str), trust_remote_code)
        shard_dir = job.shard_path(0).parent
        with tqdm(total=workers, desc=f"activations L{layer} shards", unit="shard", disable=quiet) as bar, \
                _removed_on_error(shard_dir, keep=_shards_hold_rows):
            merged = A.collect_sharded(job, executor, workers, address, progress=lambda n: bar.update(n - bar.n),
                                       keep_shards=keep_shards)
        with A.ActivationStore(merged) as store:
            where = f"a view of {shard_dir}/" if keep_shards else "merged into one file"
            typer.echo(f"{merged}: {store.n_rows} rows x {store.d_model} from {workers} shards ({where})")
        return
    frames = A.demo_frames(demos, stride) if demos is not None else A.text_frames(text)
    adapter = load_adapter(model, trust_remote_code)
    with tqdm(desc=f"activations L{layer}", unit="frame", disable=quiet) as bar:
        result = A.collect_activations(adapter, frames, layer, positions, out, batch_size=batch_size, dtype=dtype,
                                       model_name=str(model), provenance=record, overwrite=overwrite,
                                       progress=lambda n: bar.update(n - bar.n))
    typer.echo(f"{result.path}: {result.rows} rows x {adapter.d_model} ({result.new_rows} new from {result.frames} "
               f"frames, {result.skipped_frames} frames already stored)")


sae_app = typer.Typer(help="SAELens-format sparse autoencoders: pretrain, finetune, eval, sweep, frontier, browse.",
                      no_args_is_help=True)
app.add_typer(sae_app, name="sae")


@sae_app.command("pretrain")
def sae_pretrain_command(
    acts: Path = typer.Option(..., "--acts", help="Activation store of the base LM."),
    out: Path = typer.Option(..., "--out", help="SAELens directory to write."),
    d_sae: int = typer.Option(1024, "--d-sae", min=1),
    architecture: str = typer.Option("standard", "--architecture",
                                     help="standard (ReLU + L1) | topk | batchtopk | jumprelu (sae-lens classes)."),
    k: Optional[float] = typer.Option(None, "--k", min=1, help="Active latents per token (topk, whole) or on average "
                                                               "(batchtopk); default 32."),
    l1: Optional[float] = typer.Option(None, "--l1", help="Sparsity coefficient: l1_coefficient (standard; default 5) "
                                                          "or l0_coefficient (jumprelu; default 0.5)."),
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
    saved = pretrain(acts, out, config)
    from sae.train import TRAINING_METRICS_FILE, format_training_metrics, read_training_metrics

    typer.echo(format_training_metrics(read_training_metrics(saved)))
    typer.echo(f"wrote {saved} (metrics: {saved / TRAINING_METRICS_FILE})")


def _finetune_config(lr: float, batch_size: int, l1: Optional[float], normalization: str, epochs: int, seed: int,
                     amp: Optional[bool], device: Optional[str], checkpoint_every: int, mode: str = "encoder",
                     architecture: Optional[str] = None, k: Optional[float] = None,
                     dead_feature_window: int = 1000) -> object:
    from sae.finetune import FinetuneConfig

    return FinetuneConfig(lr=lr, batch_size=batch_size, l1_coefficient=l1, normalization=normalization,
                          epochs=epochs, seed=seed, amp=amp, device=device, checkpoint_every=checkpoint_every,
                          mode=mode, architecture=architecture, k=k, dead_feature_window=dead_feature_window)


def _dead_window_option() -> object:
    return typer.Option(1000, "--dead-feature-window", min=1, help="Steps without firing after which a latent counts "
                        "as dead for sae-lens's auxiliary losses (TopK's AuxK, JumpReLU's pre-act loss).")


MODE_HELP = ("encoder (W_dec, b_dec frozen: the paper's) | encoder_bdec (W_dec frozen) | full (all trained, from the "
             "base) | scratch (a fresh SAE of the base's width).")


@sae_app.command("finetune")
def sae_finetune_command(
    sae: Path = typer.Option(..., "--sae", help="Base SAELens directory (stage 1, or e.g. Gemma Scope on disk)."),
    acts: Path = typer.Option(..., "--acts", help="Activation store of the VLA."),
    out: Path = typer.Option(..., "--out", help="SAELens directory to write."),
    lr: float = typer.Option(1e-4, "--lr"),
    batch_size: int = typer.Option(128, "--batch-size", min=1),
    l1: Optional[float] = typer.Option(None, "--l1", help="The base SAE's sparsity coefficient: l1_coefficient for "
                                       "standard/gated (default 3e-5), l0_coefficient for jumprelu (default: the "
                                       "base's); refused for topk (k sets its sparsity)."),
    normalization: str = typer.Option("none", "--normalization", help="none | l2 | expected_average."),
    epochs: int = typer.Option(10, "--epochs", min=1),
    seed: int = typer.Option(0, "--seed"),
    amp: Optional[bool] = typer.Option(None, "--amp/--no-amp", help="bf16 autocast (default: on with CUDA)."),
    device: Optional[str] = typer.Option(None, "--device"),
    checkpoint_every: int = typer.Option(1000, "--checkpoint-every", min=0, help="Steps (0: epoch ends only)."),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="Continue from OUT.checkpoints if present."),
    mode: str = typer.Option("encoder", "--mode", help=MODE_HELP),
    architecture: Optional[str] = typer.Option(None, "--architecture", help="standard | topk | batchtopk | jumprelu "
                                               "(default: the one the base was trained as)."),
    k: Optional[float] = typer.Option(None, "--k", min=1, help="Active latents (topk / batchtopk; default the base's)."),
    dead_feature_window: int = _dead_window_option(),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Stage 2: fine-tune on the VLA's residuals (default: only the encoder, decoder frozen)."""
    from sae.finetune import finetune

    config = _finetune_config(lr, batch_size, l1, normalization, epochs, seed, amp, device, checkpoint_every, mode,
                              architecture, k, dead_feature_window)
    import shlex
    import sys

    result = finetune(sae, acts, out, config, resume=resume, quiet=quiet,
                      command=shlex.join(["vla-steer", *sys.argv[1:]]))
    last = result.history[-1] if result.history else {}
    sparsity = result.provenance.get("sparsity_coefficient") or {}
    used = f"{sparsity['field']} {sparsity['value']:g}" if sparsity.get("field") else "no sparsity coefficient"
    typer.echo(f"wrote {out} after {result.steps} steps (last mse {last.get('mse', float('nan')):.4g}, "
               f"l0 {last.get('l0', float('nan')):.1f}; {used})")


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
    trust_remote_code: bool = _trust_option(),
) -> None:
    """Reconstruction and sparsity metrics of an SAE on a store, with a PCA baseline; with
    --model and --demos also action fidelity (the SAE's reconstruction spliced into the policy)."""
    from sae.metrics import evaluate, format_report

    if (model is None) != (demos is None):
        raise VlaSteerError("action fidelity needs both --model and --demos")
    target = out or sae / "eval.json"
    report = evaluate(sae, acts, out=target, max_rows=max_rows, pca=pca, fidelity_model=model,
                      fidelity_demos=demos, fidelity_frames=frames, fidelity_stride=stride,
                      trust_remote_code=trust_remote_code)
    typer.echo(format_report(report))
    typer.echo(f"wrote {target}")


@sae_app.command("sweep")
def sae_sweep_command(
    sae: Path = typer.Option(..., "--sae", help="Base SAELens directory."),
    acts: Path = typer.Option(..., "--acts", help="Activation store to fine-tune on."),
    out: Path = typer.Option(..., "--out", help="Sweep directory (resumable)."),
    lrs: str = typer.Option("3e-5,1e-4,3e-4", "--lrs"),
    l1s: Optional[str] = typer.Option(None, "--l1s", help="The base SAE's sparsity coefficient (see finetune --l1); "
                                      "default 1e-5,3e-5,1e-4 for standard/gated; required for jumprelu "
                                      "(l0_coefficient); refused for topk (no L1 axis)."),
    norms: str = typer.Option("none,l2,expected_average", "--norms"),
    epochs: int = typer.Option(1, "--epochs", min=1),
    batch_size: int = typer.Option(128, "--batch-size", min=1),
    seed: int = typer.Option(0, "--seed"),
    eval_acts: Optional[Path] = typer.Option(None, "--eval-acts", help="Held-out store for the metrics."),
    eval_max_rows: Optional[int] = typer.Option(None, "--eval-max-rows", min=1),
    keep_saes: bool = typer.Option(False, "--keep-saes", help="Also save every point's SAE."),
    modes: str = typer.Option("encoder", "--modes", help="Comma-separated fine-tuning modes: " + MODE_HELP),
    ks: Optional[str] = typer.Option(None, "--ks", help="k axis of a topk / batchtopk base (default: the base's k)."),
    model: Optional[Path] = typer.Option(None, "--model", help="Policy: also score every point's action fidelity "
                                                               "(with --demos)."),
    demos: Optional[Path] = typer.Option(None, "--demos", help="Logged frames for action fidelity (held-out episodes)."),
    frames: int = typer.Option(150, "--frames", min=1, help="Action fidelity: at most this many frames."),
    stride: int = typer.Option(5, "--stride", min=1, help="Action fidelity: every N-th logged step."),
    dead_feature_window: int = _dead_window_option(),
    workers: int = typer.Option(1, "--workers", min=1),
    executor: str = typer.Option("local", "--executor", help="local (process pool) or ray."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster address ('auto' or host:port)."),
    quiet: bool = typer.Option(False, "--quiet"),
    trust_remote_code: bool = _trust_option(),
) -> None:
    """The paper's sweep: lr x L1 (or k) x normalisation x mode; CSV + markdown tables, loss curves, the L0-MSE
    frontier and the L0 / explained variance / action fidelity / dead fraction frontier (with PCA at k = L0)."""
    from sae.sweep import FidelitySpec, SweepConfig, run_sweep

    def floats(text: str) -> tuple[float, ...]:
        try:
            return tuple(float(v) for v in text.split(","))
        except ValueError:
            raise VlaSteerError(f"expected comma-separated numbers, got {text!r}") from None

    if (model is None) != (demos is None):
        raise VlaSteerError("action fidelity needs both --model and --demos")
    base = _finetune_config(1e-4, batch_size, None, "none", epochs, seed, None, None, 0,
                            dead_feature_window=dead_feature_window)
    grid_l1s = None if l1s is None else floats(l1s)   # None: the base architecture's default axis
    fidelity = None if model is None else FidelitySpec(str(model), str(demos), frames, stride, trust_remote_code)
    config = SweepConfig(floats(lrs), grid_l1s, tuple(n.strip() for n in norms.split(",")), base,
                         eval_max_rows, keep_saes, modes=tuple(m.strip() for m in modes.split(",")),
                         ks=None if ks is None else floats(ks), fidelity=fidelity)
    if eval_acts is None:
        typer.echo(f"warning: no --eval-acts: every point is scored on its training store {acts} (in-sample "
                   "metrics; pass a held-out store to compare points fairly)", err=True)
    result = run_sweep(sae, acts, out, config, eval_acts=eval_acts, quiet=quiet, executor=executor,
                       workers=workers, address=address)
    typer.echo(f"{len(result.ran)} points run, {len(result.skipped)} already done, scored on the "
               f"{result.scored_on} -> {result.files['markdown']}, {result.files['frontier_md']}")


@sae_app.command("frontier")
def sae_frontier_command(
    sweeps: list[Path] = typer.Argument(..., help="Finished `vla-steer sae sweep` directories (one per base SAE)."),
    out: Path = typer.Option(..., "--out", help="Directory for frontier.csv / .md / .png."),
) -> None:
    """One frontier over sweeps: L0, explained variance, action fidelity, dead fraction, PCA at k = L0; marks the
    points meeting issue 15's goal (L0 <= 32, EV >= 0.90, >= 90 % of the mean-ablation gap, <= 10 % dead, > PCA-32)."""
    from sae.frontier import frontier_rows, write_frontier

    rows = frontier_rows(sweeps)
    files = write_frontier(rows, out)
    met = [f"{r['sweep']}/{r['name']}" for r in rows if r["goal"]]
    typer.echo(f"{len(rows)} points, {len(met)} meet the goal{': ' + ', '.join(met) if met else ''} -> "
               f"{files['frontier_md']}")


@sae_app.command("browse")
def sae_browse_command(
    sae: Path = typer.Option(..., "--sae", help="SAELens directory (cfg.json metadata: hook_layer, positions)."),
    model: Path = typer.Option(..., "--model", help="Model directory or shipped name, e.g. tiny-vla-default."),
    demos: Path = typer.Option(..., "--demos", help="LIBERO HDF5 file or directory of them (`vla-steer collect`)."),
    out: Path = typer.Option(..., "--out", help="Directory for the static site (index.html)."),
    pages: Optional[int] = typer.Option(None, "--pages", min=1, help="Features with a page: the N densest live ones "
                                                                     "(default: every live feature)."),
    examples: int = typer.Option(8, "--examples", min=1, help="Top-activating frames per feature."),
    stride: int = typer.Option(1, "--stride", min=1, help="Every N-th demo step."),
    heldout_every: int = typer.Option(4, "--heldout-every", min=2, help="Every N-th episode is held out for "
                                                                        "the steering test."),
    steer_frames: int = typer.Option(16, "--steer-frames", min=2, help="Held-out frames steered open loop."),
    alpha_scale: float = typer.Option(1.0, "--alpha-scale", help="Steer to +/- this x the feature's max activation."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty OUT (whole)."),
    quiet: bool = typer.Option(False, "--quiet"),
    trust_remote_code: bool = _trust_option(),
) -> None:
    """A static feature browser (works from file://): feature list with search; per feature the
    top-activating frames, histogram, decoder tokens and the effect of steering it on the action."""
    from interp.models import resolve_model
    from sae.browse import BrowseConfig, browse

    config = BrowseConfig(pages=pages, examples=examples, stride=stride, heldout_every=heldout_every,
                          steer_frames=steer_frames, alpha_scale=alpha_scale)
    with _Stages("sae browse", quiet) as stage:
        running = [""]

        def tick(name: str, done: int, total: int) -> None:   # a stage per name; counts within it
            if name != running[0]:
                stage(name)
                running[0] = name
            if total > 1:
                stage.bar.set_description_str(f"sae browse: {name} {done}/{total}")

        index = browse(sae, resolve_model(model), demos, out, config, overwrite=overwrite, progress=tick,
                       trust_remote_code=trust_remote_code)
    typer.echo(f"wrote {index}")


@app.command("value-vectors")
def value_vectors_command(
    model: Path = typer.Argument(..., help="Local model directory."),
    out: Path = typer.Option(..., "--out", help="Directory for top_tokens.jsonl/.txt, action_token_fraction.json/.png."),
    top_k: int = typer.Option(10, "--top-k", min=1, help="Tokens kept per value vector."),
    final_norm: bool = typer.Option(False, "--final-norm", help="Apply the model's final norm before projecting."),
    layers: str = typer.Option("full", "--layers", help="full, early, late or explicit, e.g. '0-3,7'."),
    quiet: bool = typer.Option(False, "--quiet"),
    trust_remote_code: bool = _trust_option(),
) -> None:
    """Project every FFN value vector onto the vocabulary; count the neurons dominated by action tokens."""
    from tqdm import tqdm

    from interp.adapters.inspect import load_adapter
    from interp.token_space import layer_range
    from interp.value_vectors import write_value_vector_report

    adapter = load_adapter(model, trust_remote_code)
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
    quiet: bool = typer.Option(False, "--quiet", help="No stage progress on stderr."),
    trust_remote_code: bool = _trust_option(),
) -> None:
    """Choose a concept's FFN neurons in token space (Häon et al.'s knn, k-means, or a random control)."""
    from interp.adapters.inspect import load_adapter
    from interp.token_space import cluster_summary, find_cluster, load_cluster, plot_tsne, save_cluster
    from interp.value_vectors import read_top_tokens

    with _Stages("clusters", quiet) as stage:
        stage(f"loading {model}")
        adapter = load_adapter(model, trust_remote_code)
        reference = load_cluster(like, adapter) if like is not None else None
        top = read_top_tokens(top_tokens) if top_tokens is not None else None
        size = size if size is not None or method == "kmeans" else 10
        search = find_cluster(adapter, concept, method, size, layers, seed, top_k, n_clusters, final_norm,
                              like=reference, top=top, source=model, progress=stage)
        save_cluster(search.cluster, out)
        picture = plot_tsne(search, out.with_suffix(".tsne.png"), seed, n_clusters, progress=stage) if figure else None
    typer.echo(cluster_summary(search.cluster))
    if picture is not None:
        typer.echo(f"figure {picture}")
    typer.echo(f"wrote {search.cluster.size} neurons to {out}")


class _Stages:
    """Stage-by-stage progress on stderr for work made of a few long steps (no per-item count):
    a tqdm line naming the running stage, with elapsed time; ``--quiet`` turns it off."""

    def __init__(self, desc: str, quiet: bool):
        self.desc, self.quiet, self.bar, self.running = desc, quiet, None, False

    def __enter__(self) -> "_Stages":
        from tqdm import tqdm

        self.bar = tqdm(desc=self.desc, unit="stage", disable=self.quiet,
                        bar_format="{desc} ({n_fmt} done, {elapsed})")
        return self

    def __call__(self, stage: str) -> None:
        if self.running:                  # the previous stage is done
            self.bar.update(1)
        self.running = True
        self.bar.set_description_str(f"{self.desc}: {stage}")

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None and self.running:
            self.bar.update(1)
            self.bar.set_description_str(f"{self.desc}: done", refresh=False)
        self.bar.close()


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
    trust_remote_code: bool = _trust_option(),
    unnorm_key: Optional[str] = _unnorm_option(),
) -> None:
    """Open-loop steering probe: how predicted actions on logged observations shift under neuron overrides."""
    from tqdm import tqdm

    from interp.adapters.inspect import load_adapter
    from interp.token_space import load_cluster
    from steering.interventions import ProbeConfig, format_probe_table, probe_steer

    adapter = load_adapter(model, trust_remote_code, unnorm_key)
    loaded = [load_cluster(path, adapter, dictionary) for path in clusters]
    labels = [c.concept or path.stem for c, path in zip(loaded, clusters)]
    if len(set(labels)) < len(labels):
        labels = [path.stem for path in clusters]
    config = ProbeConfig(alphas=alpha, seed=seed, stride=stride, max_demos=max_demos, max_steps=max_steps,
                         positions=positions, phase=phase, random_control=random_control)
    import warnings

    from steering.entanglement import SmallSampleWarning

    with tqdm(desc="probe", unit="act", disable=quiet) as bar, warnings.catch_warnings():
        warnings.simplefilter("ignore", SmallSampleWarning)        # the table below states it
        report = probe_steer(adapter, list(zip(labels, loaded)), demos, out, config, progress=bar.update)
    typer.echo(format_probe_table(report))
    typer.echo(f"wrote {out}/probe.json and {out}/probe.txt")


def _split_option(value: str, what: str) -> list[str]:
    items = [item.strip() for item in value.split(",") if item.strip()]
    if not items:
        raise VlaSteerError(f"{what} {value!r}: expected a comma-separated list")
    return items


def _layers_option(value: Optional[str]) -> Optional[list[int]]:
    if value is None:
        return None
    try:
        return [int(item) for item in _split_option(value, "--layers")]
    except ValueError:
        raise VlaSteerError(f"--layers {value!r}: expected comma-separated layer numbers, e.g. 0,2") from None


@app.command("patch")
def patch_command(
    model: Path = typer.Argument(..., help="Model directory or shipped name (a VLA that acts, or a text LM)."),
    out: Path = typer.Option(..., "--out", help="Directory for patching.json and patching.png."),
    demos: Optional[Path] = typer.Option(None, "--demos", help="LIBERO HDF5 file or directory: one contrast pair "
                                                               "per frame (omit for a text model: one pair)."),
    a: Optional[str] = typer.Option(None, "--a", help="Instruction A, the clean source patched in."),
    b: Optional[str] = typer.Option(None, "--b", help="Instruction B, the run that is patched."),
    a_style: Optional[str] = typer.Option(None, "--a-style", help="Instead of --a: each frame's task with this "
                                                                  "style, e.g. quickly."),
    b_style: Optional[str] = typer.Option(None, "--b-style", help="Instead of --b: e.g. slowly."),
    sites: str = typer.Option("resid,attn,mlp", "--sites", help="Comma-separated: resid, attn, mlp."),
    layers: Optional[str] = typer.Option(None, "--layers", help="Comma-separated layers (default: all)."),
    stride: int = typer.Option(10, "--stride", min=1, help="Use every N-th frame of each demo."),
    max_demos: Optional[int] = typer.Option(None, "--max-demos", min=1),
    singles: bool = typer.Option(True, "--singles/--no-singles", help="Also one column per single position."),
    tokens: int = typer.Option(1, "--tokens", min=1, help="Tokens a text model decodes (a VLA: its action)."),
    batch_size: int = typer.Option(512, "--batch-size", min=1, help="Rows per model call (frames x columns)."),
    resamples: int = typer.Option(1000, "--resamples", min=1, help="Bootstrap resamples (over episodes)."),
    seed: int = typer.Option(0, "--seed"),
    threads: int = typer.Option(1, "--threads", min=1, help="Torch threads (1 is fastest on a shared CPU)."),
    quiet: bool = typer.Option(False, "--quiet"),
    trust_remote_code: bool = _trust_option(),
    unnorm_key: Optional[str] = _unnorm_option(),
) -> None:
    """Activation patching: run B with one site (layer x position) set to A's activation; heatmap of the gap recovered."""
    import torch
    from tqdm import tqdm

    from interp.adapters.inspect import load_adapter
    from interp.patching import (PATCH_JSON, PATCH_PNG, ContrastPair, PatchConfig, Side, demo_pairs,
                                 format_patching, patch_contrast, write_patching)

    torch.set_num_threads(threads)
    if demos is not None:
        pairs = demo_pairs(demos, a, b, a_style, b_style, stride, max_demos)
    elif a is None or b is None:
        raise VlaSteerError("without --demos, give both --a and --b (a text model's two prompts)")
    else:
        pairs = [ContrastPair(Side(a), Side(b))]
    adapter = load_adapter(model, trust_remote_code, unnorm_key)
    config = PatchConfig(_split_option(sites, "--sites"), _layers_option(layers), singles, tokens, batch_size,
                         resamples, seed)
    with tqdm(desc="patch", unit="cell", disable=quiet) as bar:
        def tick(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        result = patch_contrast(adapter, pairs, config, progress=tick)
    report = write_patching(result, config, out, extra={"model": str(model), "demos": str(demos) if demos else None,
                                                        "threads": threads})
    typer.echo(format_patching(report))
    typer.echo(f"wrote {out / PATCH_JSON} and {out / PATCH_PNG}")


@app.command("probe")
def probe_command(
    model: Path = typer.Argument(..., help="Model directory or shipped name."),
    demos: Path = typer.Option(..., "--demos", help="LIBERO HDF5 file or directory of them (labels from their "
                                                    "style / task attributes and steps)."),
    out: Path = typer.Option(..., "--out", help="Directory for probes.json, probes.png and <label>.safetensors."),
    labels: str = typer.Option("speed,height,task,phase,progress,translation", "--labels",
                               help="Comma-separated labels to probe."),
    layers: Optional[str] = typer.Option(None, "--layers", help="Comma-separated layers (default: all)."),
    stride: int = typer.Option(5, "--stride", min=1, help="Use every N-th frame of each demo."),
    max_demos: Optional[int] = typer.Option(None, "--max-demos", min=1),
    folds: int = typer.Option(5, "--folds", min=2, help="Cross-validation folds, split by episode."),
    strength: float = typer.Option(1.0, "--strength", min=1e-6, help="Regularisation: alpha (ridge), 1/C (logistic)."),
    classifier: str = typer.Option("ridge", "--classifier", help="Class labels: ridge (fast) or logistic."),
    resamples: int = typer.Option(1000, "--resamples", min=1, help="Bootstrap resamples (over episodes)."),
    seed: int = typer.Option(0, "--seed"),
    threads: int = typer.Option(1, "--threads", min=1, help="Torch threads (1 is fastest on a shared CPU)."),
    quiet: bool = typer.Option(False, "--quiet"),
    trust_remote_code: bool = _trust_option(),
) -> None:
    """Linear probes per layer and position kind, held out by episode, with control-task selectivity."""
    import torch
    from tqdm import tqdm

    from interp.adapters.inspect import load_adapter
    from interp.probes import PROBES_JSON, PROBES_PNG, ProbeConfig, format_probes, probe_demos

    from threadpoolctl import threadpool_limits

    torch.set_num_threads(threads)
    threadpool_limits(threads)            # sklearn's BLAS too: oversubscribed threads stall a shared CPU
    adapter = load_adapter(model, trust_remote_code)
    config = ProbeConfig(_split_option(labels, "--labels"), _layers_option(layers), folds, strength, classifier,
                         resamples, seed)
    with tqdm(desc="probe", disable=quiet) as bar:
        def tick(stage: str, done: int, total: int) -> None:
            bar.set_description_str(f"probe: {stage}")
            bar.total = total
            bar.update(done - bar.n if done >= bar.n else done)

        report = probe_demos(adapter, demos, out, config, stride, max_demos, str(model), progress=tick)
    typer.echo(format_probes(report))
    typer.echo(f"wrote {out / PROBES_JSON}, {out / PROBES_PNG} and one direction file per label in {out}")


@app.command("prompt-test")
def prompt_test_command(
    out: Path = typer.Option(..., "--out", help="Directory for prompt_tests.json, prompt_tests.png, episodes.jsonl."),
    model: Path = typer.Option(Path("tiny-vla-default"), "--model", help="Tiny-VLA directory or shipped name."),
    tasks: str = typer.Option("open_drawer,stove_on,bowl_on_plate", "--tasks", help="Comma-separated scene tasks; "
                                                                               "each is also the others' source."),
    prompts: str = typer.Option("null,wrong,inject", "--prompts", help="Besides own: some of null, wrong, inject."),
    episodes: int = typer.Option(20, "--episodes", min=1, help="Paired episodes (seeds) per cell."),
    seed: int = typer.Option(0, "--seed"),
    max_steps: int = typer.Option(200, "--max-steps", min=1),
    layer: int = typer.Option(0, "--layer", help="Inject: the residual stream after this block."),
    positions: str = typer.Option("instruction", "--positions", help="Inject: instruction, image or state."),
    batch: int = typer.Option(16, "--batch", min=1, help="Episodes in lockstep, one batched policy call per step."),
    resamples: int = typer.Option(2000, "--resamples", min=1, help="Bootstrap resamples (over episodes)."),
    threads: int = typer.Option(1, "--threads", min=1, help="Torch threads (1 is fastest on a shared CPU)."),
    quiet: bool = typer.Option(False, "--quiet"),
) -> None:
    """Null / wrong prompts and cross-task activation injection in closed loop: success and path alignment."""
    import torch
    from tqdm import tqdm

    from interp.adapters.inspect import load_adapter
    from interp.prompt_tests import RESULT_JSON, RESULT_PNG, PromptTestConfig, format_prompt_tests, run_prompt_tests

    torch.set_num_threads(threads)
    config = PromptTestConfig(_split_option(tasks, "--tasks"), episodes, seed, max_steps,
                              _split_option(prompts, "--prompts"), layer, positions, batch, resamples)
    config.check(10 ** 6)                     # names and sizes before the model loads; the layer after
    adapter = load_adapter(model)
    with tqdm(total=len(config.conditions()) * episodes, desc="prompt-test", unit="ep", disable=quiet) as bar:
        report = run_prompt_tests(adapter, config, out, str(model), progress=bar.update)
    typer.echo(format_prompt_tests(report))
    typer.echo(f"{report['seconds']:.0f} s; wrote {out / RESULT_JSON}, {out / RESULT_PNG}")


@app.command("demo")
def demo_command(
    out: Path = typer.Option(Path("runs/demo"), "--out", help="Where every stage writes; reruns resume."),
    quick: bool = typer.Option(False, "--quick", help="Fewer demos, epochs and episodes, one task."),
    micro: bool = typer.Option(False, "--micro", help="The smallest sizes, to check the pipeline runs (with a "
                                                      "micro --model; its numbers mean nothing)."),
    workers: int = typer.Option(2, "--workers", min=1),
    batch: int = typer.Option(16, "--batch", min=1, help="Closed-loop episodes per worker in lockstep."),
    model: Optional[Path] = typer.Option(None, "--model", help="Tiny-VLA or tiny pi0.5 directory, or a shipped "
                                                               "name (default: tiny-vla-default)."),
    base_lm: Optional[Path] = typer.Option(None, "--base-lm", help="Its base LM (default: MODEL/base_lm where "
                                                                   "there is one, else the shipped base-lm)."),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """The whole method on the embedded defaults, ending in OUT/index.html (a page of what it found)."""
    from steering.pipeline import DemoConfig, run_demo

    run_demo(DemoConfig(out, quick, seed, workers, model, base_lm, micro, batch), echo=typer.echo)


def main(argv: Optional[list[str]] = None) -> None:
    """Entry point: user errors print one clear message (no traceback) and exit with code 2.

    Typer handles usage errors itself (exit 2) and Ctrl-C ("Aborted!", exit 1); our own errors
    propagate out of it and are reported here.
    """
    from vla_steer.interrupts import latched_interrupts

    try:
        with latched_interrupts():   # a Ctrl-C swallowed inside native code still stops the long loops
            app(args=argv)
    except VlaSteerError as err:
        message = "; ".join(line.strip() for line in str(err).splitlines() if line.strip())   # one line
        typer.echo(f"error: {message}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
