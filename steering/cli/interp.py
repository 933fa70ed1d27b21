"""Looking inside a model: value-vectors, clusters, activations, patch, probe, prompt-test, probe-steer."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from . import options as O
from .running import Stages, counting, prepare_run, removed_on_error, shards_hold_rows

PANEL = "Interpretability"
app = O.Commands()

_LAYERS = "full, early, late or explicit, e.g. '0-3,7'."
_RESAMPLES = "Bootstrap resamples (over episodes)."


def _split_option(value: str, what: str) -> list[str]:
    from vla_steer.errors import VlaSteerError

    items = [item.strip() for item in value.split(",") if item.strip()]
    if not items:
        raise VlaSteerError(f"{what} {value!r}: expected a comma-separated list")
    return items


def _layers_option(value: Optional[str]) -> Optional[list[int]]:
    from vla_steer.errors import VlaSteerError

    if value is None:
        return None
    try:
        return [int(item) for item in _split_option(value, "--layers")]
    except ValueError:
        raise VlaSteerError(f"--layers {value!r}: expected comma-separated layer numbers, e.g. 0,2") from None


def _set_threads(threads: Optional[int]) -> None:
    """Torch threads, and the BLAS pools of numpy / scikit-learn: oversubscribed threads stall a shared CPU."""
    if threads is None:
        return
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(threads)
    threadpool_limits(threads)


@app.command("value-vectors", rich_help_panel=PANEL)
def value_vectors_command(
    old_model: O.OldModelArgument = None,
    model: O.Model = None,
    out: Annotated[Path, O.out("Directory for top_tokens.jsonl/.txt, action_token_fraction.json/.png.", O.DIR)] = ...,
    top_k: Annotated[int, typer.Option("--top-k", min=1, help="Tokens kept per value vector.")] = 10,
    final_norm: Annotated[
        bool, typer.Option("--final-norm", help="Apply the model's final norm before projecting.")
    ] = False,
    layers: Annotated[str, typer.Option("--layers", help=_LAYERS)] = "full",
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
) -> None:
    """Project every FFN value vector onto the vocabulary; count the neurons dominated by action tokens."""
    from tqdm import tqdm

    from interp.adapters.inspect import load_adapter
    from interp.token_space import layer_range
    from interp.value_vectors import write_value_vector_report

    model_dir = Path(O.the_model(model, old_model, "value-vectors"))
    adapter = load_adapter(model_dir, trust_remote_code)
    chosen = layer_range(layers, adapter.n_layers)
    with tqdm(total=len(chosen), desc="value vectors", unit="layer", disable=quiet) as bar:
        stats = write_value_vector_report(
            adapter, out, top_k, final_norm, chosen, source=model_dir, progress=lambda _layer: bar.update()
        )
    per_layer = ", ".join(f"L{row['layer']} {row['fraction']:.2f}" for row in stats["per_layer"])
    typer.echo(
        f"wrote {out}/top_tokens.jsonl and top_tokens.txt; value vectors dominated by action tokens: "
        f"{stats['overall_fraction']:.1%} overall ({per_layer}) -> {out}/action_token_fraction.json"
    )


@app.command("clusters", rich_help_panel=PANEL)
def clusters_command(
    old_model: O.OldModelArgument = None,
    model: O.Model = None,
    out: Annotated[Path, O.out("Clusters YAML to write (the t-SNE figure goes beside it).", O.FILE)] = ...,
    concept: Annotated[Optional[str], typer.Option("--concept", help="A word, or comma-separated synonyms.")] = None,
    method: Annotated[str, typer.Option("--method", help="knn, kmeans or random.")] = "knn",
    size: Annotated[
        Optional[int], typer.Option("--size", min=1, help="Neurons (default 10; kmeans: whole cluster).")
    ] = None,
    layers: Annotated[str, typer.Option("--layers", help=_LAYERS)] = "full",
    seed: O.Seed = 0,
    n_clusters: Annotated[
        int, typer.Option("--n-clusters", min=1, help="k-means clusters (the paper: 40 for pi0.5).")
    ] = 10,
    top_k: Annotated[int, typer.Option("--top-k", min=1, help="Tokens per neuron in its semantic embedding.")] = 5,
    final_norm: Annotated[bool, typer.Option("--final-norm", help="Project after the model's final norm.")] = False,
    like: Annotated[
        Optional[Path], typer.Option("--like", help="random: as many neurons per layer as this clusters file.")
    ] = None,
    top_tokens: Annotated[
        Optional[Path], typer.Option("--top-tokens", help="Reuse a `value-vectors --out` directory.")
    ] = None,
    figure: Annotated[
        bool, typer.Option("--figure/--no-figure", help="Write the t-SNE figure (<out>.tsne.png).")
    ] = True,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
) -> None:
    """Choose a concept's FFN neurons in token space (Häon et al.'s knn, k-means, or a random control)."""
    from interp.adapters.inspect import load_adapter
    from interp.token_space import (
        cluster_summary,
        find_cluster,
        load_cluster,
        plot_tsne,
        save_cluster,
    )
    from interp.value_vectors import read_top_tokens

    model_dir = Path(O.the_model(model, old_model, "clusters"))
    with Stages("clusters", quiet) as stage:
        stage(f"loading {model_dir}")
        adapter = load_adapter(model_dir, trust_remote_code)
        reference = load_cluster(like, adapter) if like is not None else None
        top = read_top_tokens(top_tokens) if top_tokens is not None else None
        size = size if size is not None or method == "kmeans" else 10
        search = find_cluster(
            adapter,
            concept,
            method,
            size,
            layers,
            seed,
            top_k,
            n_clusters,
            final_norm,
            like=reference,
            top=top,
            source=model_dir,
            progress=stage,
        )
        save_cluster(search.cluster, out)
        picture = plot_tsne(search, out.with_suffix(".tsne.png"), seed, n_clusters, progress=stage) if figure else None
    typer.echo(cluster_summary(search.cluster))
    if picture is not None:
        typer.echo(f"figure {picture}")
    typer.echo(f"wrote {search.cluster.size} neurons to {out}")


@app.command("activations", rich_help_panel=PANEL, one_of=("demos", "text"))
def activations_command(
    old_model: O.OldModelArgument = None,
    model: O.Model = None,
    out: Annotated[Path, O.out("Activation store (HDF5) to create or resume.", O.FILE)] = ...,
    layer: Annotated[int, typer.Option("--layer", help="Capture the residual stream after this block.")] = ...,
    demos: Annotated[
        Optional[Path],
        typer.Option(
            "--demos", help="LIBERO HDF5 file, LeRobotDataset v3 source (DIR, DIR:FIRST-LAST) or a directory of them."
        ),
    ] = None,
    text: Annotated[
        Optional[Path], typer.Option("--text", help="Text corpus, one sequence per line (text-only model).")
    ] = None,
    positions: Annotated[
        str, typer.Option("--positions", help="all | last | kinds, e.g. 'instruction,image'.")
    ] = "instruction",
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, help="Frames per forward pass.")] = 8,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Every N-th demo step.")] = 1,
    dtype: Annotated[str, typer.Option("--dtype", help="float16 | float32.")] = "float16",
    overwrite: O.Overwrite = False,
    workers: O.Workers = 1,
    executor: O.Executor = "local",
    address: O.Address = None,
    keep_shards: Annotated[
        bool,
        typer.Option(
            "--keep-shards",
            help="With --workers: keep OUT.shards/ and make OUT a view of it (no copy) instead of one file.",
        ),
    ] = False,
    expert: Annotated[
        Optional[str],
        typer.Option(
            "--expert",
            help="A layer group of a two-expert policy (`vla-steer inspect` lists them), e.g. pi0.5's "
            "action expert: each frame's chunk is denoised from the noise its rollout would draw, and "
            "every denoising step's chunk positions are stored (with --positions all). Default: the "
            "model's main stack.",
        ),
    ] = None,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
) -> None:
    """Capture residual-stream activations into an out-of-core store (resumable).

    A rerun skips the frames already stored. With --workers > 1 (or --executor ray) the episodes are
    sharded across workers, then merged."""
    import json

    from tqdm import tqdm

    from interp import activations as A
    from interp.adapters.inspect import load_adapter

    model_dir = Path(O.the_model(model, old_model, "activations"))
    prepare_run(out, overwrite, reads=[model_dir, demos, text], delete=False)  # the store is replaced by the writer
    sources = A.demo_files(demos) if demos is not None else [text]
    where = {"expert": expert} if expert is not None else {}
    record = A.collection_provenance(
        sources, model=str(model_dir), layer=layer, positions=positions, stride=stride, **where
    )
    if workers > 1 or executor != "local":
        job = A.ShardJob(
            str(model_dir),
            layer,
            positions,
            str(out),
            workers,
            str(demos) if demos else None,
            str(text) if text else None,
            stride,
            batch_size,
            dtype,
            tuple(A.source_tasks(sources, text is not None)),
            json.dumps(record, default=str),
            trust_remote_code,
            sources=tuple(str(p) for p in sources) if demos is not None else (),
            expert=expert,
        )
        shard_dir = job.shard_path(0).parent
        with (
            tqdm(total=workers, desc=f"activations L{layer} shards", unit="shard", disable=quiet) as bar,
            removed_on_error(shard_dir, keep=shards_hold_rows),
        ):
            merged = A.collect_sharded(
                job, executor, workers, address, progress=lambda n: bar.update(n - bar.n), keep_shards=keep_shards
            )
        with A.ActivationStore(merged) as store:
            where = f"a view of {shard_dir}/" if keep_shards else "merged into one file"
            typer.echo(f"{merged}: {store.n_rows} rows x {store.d_model} from {workers} shards ({where})")
        return
    frames = A.demo_frames(demos, stride) if demos is not None else A.text_frames(text)
    adapter = load_adapter(model_dir, trust_remote_code)
    with tqdm(desc=f"activations L{layer}", unit="frame", disable=quiet) as bar:
        result = A.collect_activations(
            adapter,
            frames,
            layer,
            positions,
            out,
            batch_size=batch_size,
            dtype=dtype,
            model_name=str(model_dir),
            provenance=record,
            overwrite=overwrite,
            progress=lambda n: bar.update(n - bar.n),
            sources=sources if demos is not None else (),
            expert=expert,
        )
    typer.echo(
        f"{result.path}: {result.rows} rows x {adapter.group(expert).d_model} ({result.new_rows} new from "
        f"{result.frames} frames, {result.skipped_frames} frames already stored)"
    )


@app.command("patch", rich_help_panel=PANEL)
def patch_command(
    old_model: O.OldModelArgument = None,
    model: O.Model = None,
    out: Annotated[Path, O.out("Directory for patching.json and patching.png.", O.DIR)] = ...,
    demos: Annotated[
        Optional[Path],
        typer.Option(
            "--demos",
            help="LIBERO HDF5 file or directory: one contrast pair per frame (omit for a text model: one pair).",
        ),
    ] = None,
    a: Annotated[Optional[str], typer.Option("--a", help="Instruction A, the clean source patched in.")] = None,
    b: Annotated[Optional[str], typer.Option("--b", help="Instruction B, the run that is patched.")] = None,
    a_style: Annotated[
        Optional[str],
        typer.Option("--a-style", help="Instead of --a: each frame's task with this style, e.g. quickly."),
    ] = None,
    b_style: Annotated[Optional[str], typer.Option("--b-style", help="Instead of --b: e.g. slowly.")] = None,
    sites: Annotated[
        Optional[str],
        typer.Option(
            "--sites",
            help="Comma-separated: resid, attn, mlp; on a pi0.5 also kv (its keys and values). Default: all.",
        ),
    ] = None,
    layers: Annotated[Optional[str], typer.Option("--layers", help="Comma-separated layers (default: all).")] = None,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Use every N-th frame of each demo.")] = 10,
    max_demos: Annotated[Optional[int], typer.Option("--max-demos", min=1)] = None,
    singles: Annotated[
        bool, typer.Option("--singles/--no-singles", help="Also one column per single position.")
    ] = True,
    tokens: Annotated[
        int, typer.Option("--tokens", min=1, help="Tokens a text model decodes (a VLA: its action).")
    ] = 1,
    batch_size: Annotated[
        int, typer.Option("--batch-size", min=1, help="Rows per model call (frames x columns).")
    ] = 512,
    resamples: Annotated[int, typer.Option("--resamples", min=1, help=_RESAMPLES)] = 1000,
    seed: O.Seed = 0,
    threads: O.Threads = 1,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
    unnorm_key: O.UnnormKey = None,
) -> None:
    """Activation patching: run B with one site (layer x position) set to A's activation; heatmap of the gap recovered.

    The model: a VLA that acts, or a text LM."""
    import torch

    from interp.adapters.inspect import load_adapter
    from interp.denoising import plans_chunks
    from interp.patching import (
        PATCH_JSON,
        PATCH_PNG,
        ContrastPair,
        PatchConfig,
        Side,
        demo_pairs,
        format_patching,
        patch_contrast,
        write_patching,
    )
    from vla_steer.errors import VlaSteerError

    model_dir = Path(O.the_model(model, old_model, "patch"))
    torch.set_num_threads(threads)
    if demos is not None:
        pairs = demo_pairs(demos, a, b, a_style, b_style, stride, max_demos)
    elif a is None or b is None:
        raise VlaSteerError("without --demos, give both --a and --b (a text model's two prompts)")
    else:
        pairs = [ContrastPair(Side(a), Side(b))]
    adapter = load_adapter(model_dir, trust_remote_code, unnorm_key)
    extra = {"model": str(model_dir), "demos": str(demos) if demos else None, "threads": threads}
    if plans_chunks(adapter):
        _patch_flow(
            adapter,
            demos,
            a,
            b,
            a_style,
            b_style,
            stride,
            max_demos,
            out,
            quiet,
            extra,
            sites=sites,
            layers=layers,
            singles=singles,
            batch_size=batch_size,
            resamples=resamples,
            seed=seed,
        )
        return
    config = PatchConfig(
        _split_option(sites or "resid,attn,mlp", "--sites"),
        _layers_option(layers),
        singles,
        tokens,
        batch_size,
        resamples,
        seed,
    )
    with counting("patch", quiet, unit="cell") as tick:
        result = patch_contrast(adapter, pairs, config, progress=tick)
    report = write_patching(result, config, out, extra=extra)
    typer.echo(format_patching(report))
    typer.echo(f"wrote {out / PATCH_JSON} and {out / PATCH_PNG}")


def _patch_flow(adapter, demos, a, b, a_style, b_style, stride, max_demos, out, quiet, extra, **options) -> None:
    """``patch`` on a policy of two experts that samples chunks (pi0.5): both experts, on the chunk."""
    from interp.flow_patching import (
        FLOW_SITES,
        PATCH_ACTION_PNG,
        FlowPatchConfig,
        flow_patch_contrast,
        format_flow_patching,
        write_flow_patching,
    )
    from interp.patching import PATCH_JSON, PATCH_PNG, demo_pairs
    from vla_steer.errors import VlaSteerError

    if demos is None:
        raise VlaSteerError(f"{adapter.name} acts on observations: give --demos (one contrast pair per frame)")
    pairs, where = demo_pairs(demos, a, b, a_style, b_style, stride, max_demos, with_steps=True)
    config = FlowPatchConfig(
        _split_option(options["sites"] or ",".join(FLOW_SITES), "--sites"),
        _layers_option(options["layers"]),
        options["singles"],
        options["batch_size"],
        options["resamples"],
        options["seed"],
    )
    with counting("patch", quiet, unit="run") as tick:
        result = flow_patch_contrast(adapter, pairs, where, config, progress=tick)
    report = write_flow_patching(result, config, out, extra=extra)
    written = _save_flow_directions(result, adapter, out, a or a_style, b or b_style, str(extra["model"]))
    typer.echo(format_flow_patching(report))
    typer.echo(
        f"wrote {out / PATCH_JSON}, {out / PATCH_PNG}, {out / PATCH_ACTION_PNG} and {len(written)} direction files"
    )


def _save_flow_directions(result, adapter, out: Path, a: str, b: str, model: str) -> list[Path]:
    """One steering vectors file per action-expert layer: A's mean residual minus B's during denoising
    (``method: residual``; a vector condition with ``expert`` set to that expert applies it)."""
    from interp.denoising import expert_groups
    from steering.vectors import ConceptVectors, MethodVectors, save_vectors

    _, action = expert_groups(adapter)
    meta = {"source": "patching", "expert": action, "positions": "action", "a": a, "b": b, "model": model}
    return [
        save_vectors(
            ConceptVectors(f"{a} - {b}", layer, {"residual": MethodVectors(direction, "residual")}, meta),
            out / f"direction_{action}_L{layer}.safetensors",
        )
        for layer, direction in sorted(result.directions.items())
    ]


@app.command("probe", rich_help_panel=PANEL)
def probe_command(
    old_model: O.OldModelArgument = None,
    model: O.Model = None,
    demos: Annotated[
        Path,
        typer.Option(
            "--demos",
            help="LIBERO HDF5 file or directory of them (labels from their style / task attributes and steps).",
        ),
    ] = ...,
    out: Annotated[Path, O.out("Directory for probes.json, probes.png and <label>.safetensors.", O.DIR)] = ...,
    labels: Annotated[str, typer.Option("--labels", help="Comma-separated labels to probe.")] = (
        "speed,height,task,phase,progress,translation"
    ),
    layers: Annotated[Optional[str], typer.Option("--layers", help="Comma-separated layers (default: all).")] = None,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Use every N-th frame of each demo.")] = 5,
    max_demos: Annotated[Optional[int], typer.Option("--max-demos", min=1)] = None,
    folds: Annotated[int, typer.Option("--folds", min=2, help="Cross-validation folds, split by episode.")] = 5,
    strength: Annotated[
        float, typer.Option("--strength", min=1e-6, help="Regularisation: alpha (ridge), 1/C (logistic).")
    ] = 1.0,
    classifier: Annotated[str, typer.Option("--classifier", help="Class labels: ridge (fast) or logistic.")] = "ridge",
    resamples: Annotated[int, typer.Option("--resamples", min=1, help=_RESAMPLES)] = 1000,
    seed: O.Seed = 0,
    threads: O.Threads = 1,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
) -> None:
    """Linear probes per layer and position kind, held out by episode, with control-task selectivity.

    Writes one direction file per label, for `steer-spec` or a vector condition."""
    from interp.adapters.inspect import load_adapter
    from interp.probes import (
        PROBES_JSON,
        PROBES_PNG,
        ProbeConfig,
        format_probes,
        probe_demos,
    )
    from steering.vectors import probe_direction_writer

    model_dir = Path(O.the_model(model, old_model, "probe"))
    _set_threads(threads)
    adapter = load_adapter(model_dir, trust_remote_code)
    config = ProbeConfig(
        _split_option(labels, "--labels"), _layers_option(layers), folds, strength, classifier, resamples, seed
    )
    from tqdm import tqdm

    with tqdm(desc="probe", disable=quiet) as bar:

        def tick(stage: str, done: int, total: int) -> None:
            bar.set_description_str(f"probe: {stage}")
            bar.total = total
            bar.update(done - bar.n if done >= bar.n else done)

        report = probe_demos(
            adapter,
            demos,
            out,
            config,
            stride,
            max_demos,
            str(model_dir),
            progress=tick,
            save_direction=probe_direction_writer(out),
        )
    typer.echo(format_probes(report))
    typer.echo(f"wrote {out / PROBES_JSON}, {out / PROBES_PNG} and one direction file per label in {out}")


@app.command("prompt-test", rich_help_panel=PANEL)
def prompt_test_command(
    out: Annotated[Path, O.out("Directory for prompt_tests.json, prompt_tests.png, episodes.jsonl.", O.DIR)],
    model: O.OptionalModel = "tiny-vla-default",
    tasks: Annotated[
        str, typer.Option("--tasks", help="Comma-separated scene tasks; each is also the others' source.")
    ] = "open_drawer,stove_on,bowl_on_plate",
    prompts: Annotated[
        str, typer.Option("--prompts", help="Besides own: some of null, wrong, inject.")
    ] = "null,wrong,inject",
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Paired episodes (seeds) per cell.")] = 20,
    seed: O.Seed = 0,
    max_steps: Annotated[int, typer.Option("--max-steps", min=1)] = 200,
    layer: Annotated[int, typer.Option("--layer", help="Inject: the residual stream after this block.")] = 0,
    positions: Annotated[str, typer.Option("--positions", help="Inject: instruction, image or state.")] = "instruction",
    site: Annotated[
        str,
        typer.Option(
            "--site",
            help="Inject: resid (the residual after --layer) or kv (the keys and values of --kv-layers: "
            "pi0.5's KV cache, read by every denoising step).",
        ),
    ] = "resid",
    kv_layers: Annotated[
        Optional[str], typer.Option("--kv-layers", help="Inject kv: comma-separated blocks (default: all).")
    ] = None,
    batch: O.Batch = O.DEFAULT_BATCH,
    resamples: Annotated[int, typer.Option("--resamples", min=1, help=_RESAMPLES)] = 2000,
    threads: O.Threads = 1,
    overwrite: O.Overwrite = False,
    quiet: O.Quiet = False,
) -> None:
    """Null / wrong prompts and cross-task activation injection in closed loop: success and path alignment.

    The model: a tiny VLA or a tiny pi0.5. A run cannot resume: a non-empty OUT needs --overwrite."""
    import torch

    from interp.adapters.inspect import load_adapter
    from interp.prompt_tests import (
        RESULT_JSON,
        RESULT_PNG,
        PromptTestConfig,
        format_prompt_tests,
        run_prompt_tests,
    )

    model_dir = Path(model or "tiny-vla-default")
    torch.set_num_threads(threads)
    config = PromptTestConfig(
        _split_option(tasks, "--tasks"),
        episodes,
        seed,
        max_steps,
        _split_option(prompts, "--prompts"),
        layer,
        positions,
        batch,
        resamples,
        site,
        _layers_option(kv_layers),
    )
    config.check(10**6)  # names and sizes before the model loads; the layer after
    prepare_run(out, overwrite, reads=[model_dir], resumable=False)
    adapter = load_adapter(model_dir)
    from tqdm import tqdm

    with tqdm(total=len(config.conditions()) * episodes, desc="prompt-test", unit="ep", disable=quiet) as bar:
        report = run_prompt_tests(adapter, config, out, str(model_dir), progress=bar.update)
    typer.echo(format_prompt_tests(report))
    typer.echo(f"{report['seconds']:.0f} s; wrote {out / RESULT_JSON}, {out / RESULT_PNG}")


@app.command("probe-steer", rich_help_panel=PANEL)
def probe_steer_command(
    old_model: O.OldModelArgument = None,
    model: O.Model = None,
    clusters: Annotated[list[Path], typer.Option("--clusters", help="Clusters YAML (repeatable).")] = ...,
    demos: Annotated[Path, typer.Option("--demos", help="LIBERO-format HDF5 of logged observations.")] = ...,
    out: Annotated[Path, O.out("Directory for probe.json and probe.txt.", O.DIR)] = ...,
    alpha: Annotated[list[float], typer.Option("--alpha", help="Override value (repeatable).")] = [6.0],  # noqa: B006
    seed: O.Seed = 0,
    stride: Annotated[int, typer.Option("--stride", min=1, help="Use every N-th logged step.")] = 1,
    max_demos: Annotated[Optional[int], typer.Option("--max-demos", min=1)] = None,
    max_steps: Annotated[Optional[int], typer.Option("--max-steps", min=1, help="Steps read per demo.")] = None,
    phase: Annotated[
        str, typer.Option("--phase", help="every_step (OpenVLA hook) or prefill (pi0-FAST).")
    ] = "every_step",
    positions: Annotated[
        str, typer.Option("--positions", help="all, last, instruction, image, state or action.")
    ] = "all",
    dictionary: Annotated[
        Optional[str], typer.Option("--dictionary", help="Dictionary name in a Häon-style file.")
    ] = None,
    random_control: Annotated[bool, typer.Option("--random/--no-random", help="Also steer a random cluster.")] = True,
    quiet: O.Quiet = False,
    trust_remote_code: O.TrustRemoteCode = False,
    unnorm_key: O.UnnormKey = None,
) -> None:
    """Open-loop steering probe: how predicted actions on logged observations shift under neuron overrides.

    The model: a policy that acts. --seed seeds the random control clusters and the bootstrap."""
    import warnings

    from tqdm import tqdm

    from interp.adapters.inspect import load_adapter
    from interp.token_space import load_cluster
    from steering.entanglement import SmallSampleWarning
    from steering.probe_steer import SteerProbeConfig, format_probe_table, probe_steer

    model_dir = Path(O.the_model(model, old_model, "probe-steer"))
    adapter = load_adapter(model_dir, trust_remote_code, unnorm_key)
    loaded = [load_cluster(path, adapter, dictionary) for path in clusters]
    labels = [c.concept or path.stem for c, path in zip(loaded, clusters, strict=True)]
    if len(set(labels)) < len(labels):
        labels = [path.stem for path in clusters]
    config = SteerProbeConfig(
        alphas=alpha,
        seed=seed,
        stride=stride,
        max_demos=max_demos,
        max_steps=max_steps,
        positions=positions,
        phase=phase,
        random_control=random_control,
    )
    with tqdm(desc="probe", unit="act", disable=quiet) as bar, warnings.catch_warnings():
        warnings.simplefilter("ignore", SmallSampleWarning)  # the table below states it
        report = probe_steer(adapter, list(zip(labels, loaded, strict=True)), demos, out, config, progress=bar.update)
    typer.echo(format_probe_table(report))
    typer.echo(f"wrote {out}/probe.json and {out}/probe.txt")
