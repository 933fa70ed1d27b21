"""Steering directions and their closed-loop test: vectors, site-vectors, steer-spec, entanglement, evaluate."""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from . import options as O
from .running import check_crashes, command_line, counting, prepare_run

PANEL = "Steering"
app = O.Commands()


@app.command("vectors", rich_help_panel=PANEL)
def vectors_command(
    old_model: O.OldModelArgument = None,
    model: O.Model = None,
    manifest: Annotated[Path, typer.Option("--manifest", help="Segmentation manifest (vla-steer segment).")] = ...,
    concept: Annotated[str, typer.Option("--concept", help="Name of the direction, e.g. 'open'.")] = ...,
    layer: Annotated[int, typer.Option("--layer")] = ...,
    out: Annotated[Path, O.out("vectors .safetensors file.", O.FILE)] = ...,
    positive: Annotated[
        str, typer.Option("--positive", help="Which side of the manifest is the concept: a or b.")
    ] = "a",
    sae: Annotated[list[str], typer.Option("--sae", help="SAELens directory, optionally NAME=DIR; repeatable.")] = [],  # noqa: B006
    clusters: Annotated[
        Optional[Path], typer.Option("--clusters", help="Token-space cluster YAML (its value vectors).")
    ] = None,
    positions: Annotated[str, typer.Option("--positions")] = "instruction",
    stride: Annotated[int, typer.Option("--stride", min=1)] = 1,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
) -> None:
    """Mean-difference steering vectors (residual, PCA, SAE latent and decoded, cluster) from segments.

    With --quiet, only the output path is printed."""
    from interp.adapters.inspect import load_adapter
    from interp.token_space import load_cluster
    from sae.io import load_sae
    from steering.vectors import (
        check_sae_widths,
        compute_vectors,
        load_manifest,
        save_vectors,
    )
    from vla_steer.files import provenance

    model_dir = Path(O.the_model(model, old_model, "vectors"))
    data = load_manifest(manifest)  # input errors first, before the model loads
    adapter = load_adapter(model_dir, trust_remote_code)
    saes = {}
    for item in sae:
        name, _, path = item.rpartition("=")
        saes[name or Path(path).name] = load_sae(path)
    check_sae_widths(adapter, saes)
    cluster = load_cluster(clusters, adapter) if clusters else None
    with counting(f"vectors {concept} L{layer}", quiet, unit="frame") as tick:
        vectors = compute_vectors(
            adapter,
            data,
            concept,
            layer,
            positive=positive,
            saes=saes,
            cluster=cluster,
            positions=positions,
            stride=stride,
            progress=tick,
        )
    sources = [manifest, *(Path(p.rpartition("=")[2]) / "cfg.json" for p in sae)] + ([clusters] if clusters else [])
    save_vectors(vectors, out, provenance(sources, model=str(model_dir), layer=layer, positions=positions))
    for name, mv in vectors.methods.items():
        if not quiet:
            typer.echo(
                f"{name:<20} {mv.space:<8} width {len(mv.direction):>5}  "
                f"|v| {float((mv.direction**2).sum() ** 0.5):.3f}"
            )
    typer.echo(f"-> {out}")


def _style(name: Optional[str]) -> str:
    """A style option's value: 'default' (or empty) is the instruction without a style word."""
    return "" if name in ("default", "", None) else name


def _site_saes(paths: list[Path], layer: int, positions: str, hook: str) -> dict:
    """The --sae directories, loaded; one trained at another layer, on other positions or in another
    layer group (its hook module ``hook``) is refused (its features would be read off a site it never saw)."""
    from sae.io import load_sae, sae_site
    from vla_steer.errors import VlaSteerError

    saes = {}
    for path in paths:
        trained = sae_site(path)
        if (
            trained["hook_layer"] not in (None, layer)
            or trained["positions"] not in (None, positions)
            or trained["hook_name"] not in (None, hook)
        ):
            raise VlaSteerError(
                f"--sae {path}: trained at layer {trained['hook_layer']}, positions "
                f"{trained['positions']!r}, hook {trained['hook_name']!r} (cfg.json metadata); expected "
                f"--layer {layer} --positions {positions}, hook {hook!r}"
            )
        saes[path.name] = load_sae(path)
    return saes


@app.command("site-vectors", rich_help_panel=PANEL)
def site_vectors_command(
    old_model: O.OldModelArgument = None,
    model: O.Model = None,
    a: Annotated[
        list[Path],
        typer.Option("--a", help="Demo file(s) of side A, the concept (e.g. the quickly demos); repeatable."),
    ] = ...,
    b: Annotated[
        list[Path],
        typer.Option(
            "--b",
            help="Demo file(s) of side B (e.g. the default-style demos); with "
            "--a-style / --b-style, more observations for both sides.",
        ),
    ] = [],  # noqa: B006
    concept: Annotated[str, typer.Option("--concept", help="Name of the direction, e.g. 'faster'.")] = ...,
    layer: Annotated[int, typer.Option("--layer", min=0, help="Residual stream after this block.")] = ...,
    out: Annotated[Path, O.out("vectors .safetensors file.", O.FILE)] = ...,
    positions: Annotated[
        str, typer.Option("--positions", help="instruction | image | state | action | all | last.")
    ] = "state",
    phase: Annotated[
        str,
        typer.Option(
            "--phase", help="prefill (the prompt pass) or every_step (the whole decode: needed for action positions)."
        ),
    ] = "prefill",
    stride: Annotated[int, typer.Option("--stride", min=1, help="Every N-th frame of each demo.")] = 1,
    sae: Annotated[
        list[Path],
        typer.Option(
            "--sae",
            help="SAE directory (SAELens format, trained at this site); "
            "repeatable: adds its latent mean difference (sae:<dir name>) and the "
            "top features, the choice for a sae_feature condition.",
        ),
    ] = [],  # noqa: B006
    sae_top_k: Annotated[
        Optional[int],
        typer.Option(
            "--sae-top-k",
            min=2,
            help="With --sae: also sae:<dir name>:dec_top<K>, the decoder rows of its K top features "
            "(signed, summed): the top-k features added together.",
        ),
    ] = None,
    a_style: Annotated[
        Optional[str],
        typer.Option(
            "--a-style",
            help="Prompt contrast: every frame of the demos "
            "with its task's instruction in this style (e.g. high) as side "
            "A ...",
        ),
    ] = None,
    b_style: Annotated[
        Optional[str],
        typer.Option(
            "--b-style",
            help="... and in this one as side B ('default': no style word). Same observations on both sides.",
        ),
    ] = None,
    expert: Annotated[
        Optional[str],
        typer.Option(
            "--expert",
            help="A layer group of a two-expert policy (`vla-steer inspect` lists them), e.g. pi0.5's "
            "action expert: its residual during denoising, every step and chunk position, from the same "
            "flow noise on both sides. Default: the model's main stack.",
        ),
    ] = None,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
) -> None:
    """Steering directions at one site (layer x positions x phase) from two sets of whole demos.

    The mean difference and PCA of A vs B, e.g. quickly vs default demos of the same tasks (no
    segmentation: a style contrast); with --sae, also each SAE's latent mean difference and its
    features ranked by it. With --a-style/--b-style, a prompt contrast instead: the same frames under
    two instructions, so only the instruction differs."""
    from interp.adapters.inspect import load_adapter
    from interp.hooks import NAMED_POSITIONS, PHASES
    from interp.models import resolve_model
    from rollouts.runner import model_identity
    from steering.vectors import (
        add_top_k_decoded,
        compute_vectors,
        demo_manifest,
        denoising_expert,
        expert_stack,
        prompt_contrast_vectors,
        save_vectors,
        top_features_line,
    )
    from vla_steer.errors import VlaSteerError
    from vla_steer.files import provenance

    model = O.the_model(model, old_model, "site-vectors")
    if positions not in NAMED_POSITIONS or phase not in PHASES:
        raise VlaSteerError(
            f"--positions {positions!r} / --phase {phase!r}: expected one of "
            f"{', '.join(NAMED_POSITIONS)} / {', '.join(PHASES)}"
        )
    prompt_contrast = a_style is not None or b_style is not None
    if prompt_contrast and (a_style is None or b_style is None):
        raise VlaSteerError("give both --a-style and --b-style (a prompt contrast), or neither")
    if sae_top_k is not None and not sae:
        raise VlaSteerError("--sae-top-k needs --sae (the SAEs whose top features are added)")
    if not prompt_contrast and not b:
        raise VlaSteerError("--b: give side B's demo files (or --a-style and --b-style for a prompt contrast)")
    manifest = None if prompt_contrast else demo_manifest(a, b, concept, f"not-{concept}")
    path = resolve_model(model)
    adapter = load_adapter(path, trust_remote_code)
    stack = adapter if expert is None else expert_stack(adapter, expert)
    if layer >= stack.n_layers:
        raise VlaSteerError(
            f"--layer {layer}: {model}{'' if expert is None else ' ' + expert} has layers 0..{stack.n_layers - 1}"
        )
    read_positions = "all" if denoising_expert(adapter, expert) else positions  # a chunk: every position
    with counting(f"site-vectors {concept} L{layer} {positions}", quiet, unit="frame") as tick:
        options: dict[str, Any] = dict(
            positions=positions,
            stride=stride,
            progress=tick,
            phase=phase,
            saes=_site_saes(sae, layer, read_positions, adapter.group(expert).residual_hook(layer)),
            expert=expert,
        )
        vectors = (
            prompt_contrast_vectors(adapter, [*a, *b], _style(a_style), _style(b_style), concept, layer, **options)
            if prompt_contrast
            else compute_vectors(adapter, manifest, concept, layer, **options)
        )
    if sae_top_k is not None:
        add_top_k_decoded(vectors, sae_top_k)
    vectors.metadata.update(
        {
            "model": model,
            "weights_sha256": model_identity(path)["weights_sha256"],
            "d_model": int(adapter.d_model),
            "n_layers": int(adapter.n_layers),
        }
    )
    save_vectors(
        vectors,
        out,
        provenance(
            [*a, *b], model=model, layer=layer, positions=positions, phase=phase, stride=stride, command=command_line()
        ),
    )
    where = vectors.metadata
    # inside the action expert the read is chosen by denoising steps, not by the decode phase
    when = f"denoising steps {where['steps']}" if "steps" in where else where["phase"]
    typer.echo(
        f"{concept}: {where.get('expert', '') + ' ' if 'expert' in where else ''}L{layer} {where['positions']} "
        f"({when}), |mean difference| "
        f"{float((vectors.methods['residual'].direction ** 2).sum() ** 0.5):.3f} -> {out}"
    )
    for name in (m for m, v in vectors.methods.items() if m.startswith("sae:") and v.space == "latent"):
        typer.echo(f"{name}: {top_features_line(vectors.methods[name])}")


@app.command("steer-spec", rich_help_panel=PANEL, one_of=("alpha", "tuning"))
def steer_spec_command(
    vectors_file: Annotated[  # one file (entanglement's --vectors also takes a folder)
        Path, typer.Option("--vectors", help="Direction file (vla-steer site-vectors / vectors / probe).")
    ],
    out: Annotated[Path, O.out("Steering spec YAML to write (the vectors path is stored relative to it).", O.FILE)],
    model: O.RequiredModel,
    method: Annotated[str, typer.Option("--method", help="Method in the vectors file.")] = "residual",
    positions: Annotated[
        Optional[str], typer.Option("--positions", help="Default: the positions the file was made at.")
    ] = None,
    phase: Annotated[str, typer.Option("--phase")] = "every_step",
    alpha: Annotated[Optional[float], typer.Option("--alpha", help="The scale; or choose it with --tuning.")] = None,
    tuning: Annotated[
        Optional[Path],
        typer.Option(
            "--tuning",
            help="Experiment run of an alpha sweep of this direction (condition --condition): pick the alpha there.",
        ),
    ] = None,
    condition: Annotated[
        Optional[str], typer.Option("--condition", help="With --tuning: the swept condition's name.")
    ] = None,
    allow_mismatch: O.AllowMismatch = False,
    metric: Annotated[
        str, typer.Option("--metric", help="With --tuning: displacement_per_step, peak_height or peak_carry_height.")
    ] = "displacement_per_step",
    goal: Annotated[
        float,
        typer.Option(
            "--goal",
            help="With --tuning: the wanted change vs unsteered: relative for "
            "displacement (0.4 = +40 %, -0.3 = -30 %), metres for peak_height.",
        ),
    ] = 0.4,
    min_success: Annotated[
        float, typer.Option("--min-success", min=0, help="With --tuning: success kept, as a share of unsteered's.")
    ] = 0.8,
) -> None:
    """Write a steering spec file for a direction, for `evaluate --steer` and experiment conditions.

    --model is the model the direction belongs to (its digest is recorded). With --tuning, alpha is
    read off the sweep: of the alphas that keep --min-success and reach --goal, the one keeping the
    most success (none reaching it: the closest)."""
    from steering.experiment.steer_specs import choose_alpha, write_steer_spec
    from vla_steer.errors import VlaSteerError

    choice = None
    if tuning is not None:
        if condition is None:
            raise VlaSteerError("--tuning needs --condition, the name of the swept condition in that run")
        choice = choose_alpha(tuning, condition, metric, goal, min_success)
        alpha = choice["alpha"]
    path = write_steer_spec(
        out,
        vectors_file,
        model,
        alpha,
        method=method,
        positions=positions,
        phase=phase,
        command=command_line(),
        choice=choice,
        allow_mismatch=allow_mismatch,
    )
    typer.echo(f"alpha {alpha:g}" + (f" ({choice['reason']})" if choice else "") + f" -> {path}")


@app.command("entanglement", rich_help_panel=PANEL)
def entanglement_command(
    vectors: Annotated[Path, typer.Option("--vectors", help="Directory of vectors files (or one file).")],
    pairs: Annotated[
        list[str],
        typer.Option("--pairs", help="concept:concept pairs: --pairs open:front open:on (or --pairs repeated)."),
    ],
    out: Annotated[Path, O.out("Directory for scores.json, scores.md and figures.", O.DIR)],
    more_pairs: Annotated[Optional[list[str]], typer.Argument(hidden=True)] = None,  # after one --pairs
    bootstrap: Annotated[int, typer.Option("--bootstrap", min=0)] = 1000,
    null_samples: Annotated[int, typer.Option("--null-samples", min=1)] = 1000,
    seed: O.Seed = 0,
) -> None:
    """E = |cos| between concept directions per method, with bootstrap intervals and nulls."""
    from steering.entanglement import entanglement_table, format_scores
    from vla_steer.errors import VlaSteerError

    files = sorted(vectors.glob("*.safetensors")) if vectors.is_dir() else [vectors]
    parsed = []
    for pair in [*pairs, *(more_pairs or [])]:
        if pair.count(":") != 1:
            raise VlaSteerError(f"--pairs {pair!r}: expected concept:concept, e.g. open:front")
        parsed.append(tuple(pair.split(":")))
    table = entanglement_table(files, parsed, out, bootstrap, seed, null_samples)
    typer.echo(format_scores(table["scores"]))
    typer.echo(f"-> {out}/scores.json")


@app.command("evaluate", rich_help_panel=PANEL)
def evaluate_command(
    model: O.PolicyModel,
    out: Annotated[Path, O.out("Run directory: episodes.jsonl, summary.json, gifs/.", O.DIR)],
    task: Annotated[Optional[str], typer.Option("--task", help="Tabletop task, or a LIBERO task name/index.")] = None,
    style: Annotated[str, typer.Option("--style")] = "",
    episodes: Annotated[int, typer.Option("--episodes", min=1)] = 50,
    seed: O.Seed = 0,
    max_steps: Annotated[
        Optional[int], typer.Option("--max-steps", min=1, help="Default: 400 (LIBERO: per suite).")
    ] = None,
    gifs: Annotated[int, typer.Option("--gifs", min=0, help="Save GIFs of the first N episodes.")] = 0,
    env: Annotated[
        str, typer.Option("--env", help="tabletop, or libero:<suite>[:<task>] (the \\[libero] extra).")
    ] = "tabletop",
    overwrite: O.Overwrite = False,
    batch: O.Batch = O.DEFAULT_BATCH,
    workers: O.Workers = None,
    steer: Annotated[
        Optional[Path],
        typer.Option(
            "--steer",
            help="Steering spec (YAML: type, direction file, "
            "layer, positions, phase, alpha) applied in every episode, e.g. "
            "steering/presets/tiny-vla-default/faster.yaml.",
        ),
    ] = None,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
    unnorm_key: O.UnnormKey = None,
    threads: O.Threads = None,
    device: O.Device = "cpu",
    allow_mismatch: O.AllowMismatch = False,
) -> None:
    """Run seeded closed-loop episodes of a policy (optionally steered); resumable.

    Episode i starts from seed + i, so runs of two models are paired. A rerun keeps the finished
    episodes when OUT's config.json matches (model, weights, settings). A run whose every episode
    crashed exits 1."""
    from functools import partial

    from interp.adapters.inspect import LoadOptions
    from rollouts.batched import default_workers, policy_threads
    from rollouts.episode import check_env
    from rollouts.runner import EvalConfig, Workers, evaluate
    from steering.experiment.conditions import steered_policy, steered_policy_setup
    from steering.experiment.run import WORKER_PRELOAD
    from vla_steer.errors import VlaSteerError
    from vla_steer.files import weights_bytes
    from vla_steer.shared_queue import start_server
    from vla_steer.threads import set_torch_threads, torch_threads

    if threads is not None:
        set_torch_threads(threads)

    if task is None and env.count(":") < 2:
        raise VlaSteerError("name the task: --task NAME (see `vla-steer tasks`), or --env libero:<suite>:<task>")
    task = task or env.split(":", 2)[2]
    check_env(env, task, style)  # the env, task and style before the model loads or OUT is touched
    config = EvalConfig(task, style, episodes, seed, max_steps, gifs=gifs, env=env)
    if model not in ("random", "expert"):
        from interp.models import resolve_model

        model = str(resolve_model(model))  # a shipped checkpoint's name works from any directory
    if steer is not None:
        from steering.experiment.validation import load_steer_spec

        load_steer_spec(steer)  # its own errors first, before the model loads
        if model in ("random", "expert"):
            raise VlaSteerError(f"--steer {steer}: steers a model's internals; --model {model!r} has none")
    prepare_run(out, overwrite, reads=[None if model in ("random", "expert") else model, steer], delete=False)
    load = LoadOptions(trust_remote_code, unnorm_key, device)
    workers = workers or default_workers(episodes, batch, weights_bytes(model), device)
    if workers > 1:
        start_server(WORKER_PRELOAD)  # the workers' imports, while this process loads the model
    # load_policy recomputes a saved model's golden outputs (ModelError, exit 2) before any episode starts
    policy, intervention, identity = steered_policy(model, seed, load, steer, allow_mismatch)
    setup = partial(steered_policy_setup, model, seed, load, steer, allow_mismatch)
    # batched, the envs step on threads of their own: the policy keeps the cores they leave
    with torch_threads(policy_threads()) if threads is None and batch > 1 else nullcontext():
        summary = evaluate(
            policy,
            config,
            out,
            quiet=quiet,
            model=model,
            overwrite=overwrite,
            batch=batch,
            intervention=intervention,
            intervention_identity=identity,
            workers=Workers(workers, setup, WORKER_PRELOAD),
        )
    low, high = summary["success_ci95"]
    typer.echo(
        f"{task} {style or 'default'}: success {summary['successes']}/{summary['episodes'] - summary['errors']}"
        f" = {summary['success_rate']:.0%} (95% CI {low:.0%}-{high:.0%}), errors {summary['errors']}, "
        f"displacement/step {summary['displacement_per_step'] * 1000:.2f} mm, "
        f"mean length {summary['length']:.0f} -> {out}/summary.json"
    )
    check_crashes(out, {f"{task} {style or 'default'}": summary})
