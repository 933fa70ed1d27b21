"""`vla-steer demo`: the whole method on the embedded defaults, from a fresh clone to one page.

Stages (each writes under `out/` and is skipped when its output is already there, so a rerun
resumes): demos of the three contrast pairs -> value vectors and fast/slow/up clusters ->
activations of the base LM (text) and the VLA (instruction tokens) -> stage-1 SAE and its
encoder-only fine-tune -> segmentation -> steering vectors -> entanglement -> a closed-loop
experiment (unsteered, fast, slow, a matched random-neuron control for each of
fast and slow, a residual vector) -> its report -> index.html, a page of what the run found (the
headline numbers with intervals read from the run's JSON files, one sentence per stage, the key
figures) that links everything else. ``DemoConfig(micro=True)`` is the smallest run through every
stage (tests/steering/test_pipeline.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from interp.activations import (
    collect_activations,
    collection_provenance,
    demo_frames,
    text_frames,
)
from interp.adapters.inspect import load_adapter
from interp.models import build_corpus, checkpoint_path, resolve_model
from interp.models.io import MARKER_FILE
from interp.models.model_dirs import verify_model_dir
from interp.models.train import train_policy
from interp.token_space import find_cluster, plot_tsne, save_cluster
from interp.value_vectors import project_value_vectors, write_value_vector_report
from rollouts.collect import CollectJob, collect
from rollouts.datasets import demo_files
from sae.finetune import FinetuneConfig, finetune
from sae.io import load_sae, sae_beside_model
from sae.metrics import evaluate
from sae.train import PretrainConfig, pretrain
from steering.contrastive import segment_files
from steering.demo.page import PAIRS, write_index
from steering.entanglement import entanglement_table
from steering.experiment.report import build_report
from steering.experiment.run import run_experiment
from steering.experiment.validation import parse_spec
from steering.vectors import compute_vectors, load_vectors, save_vectors
from vla_steer.files import provenance, read_json_object, read_optional_json, write_json_atomic


@dataclass(frozen=True)
class DemoConfig:
    """Where and how big. ``quick`` shrinks every stage (about half the time); ``micro`` is the
    smallest run that still goes through every stage and file (the pipeline's test uses it with a
    micro model: seconds per stage, numbers that mean nothing)."""

    out: Path = Path("runs/demo")
    quick: bool = False
    seed: int = 0
    workers: int = 2
    model: Path | None = None  # default: the shipped tiny VLA (a directory or a shipped name); a tiny pi0.5 too
    base_lm: Path | None = None  # default: the model's own base_lm folder, else the shipped base LM
    micro: bool = False
    batch: int = 16  # closed-loop episodes per worker in lockstep (rollouts.batched)

    @property
    def demonstration_episodes(self) -> int:
        return 2 if self.micro else 4 if self.quick else 10

    @property
    def demonstration_image_size(self) -> int:
        return 32 if self.micro else 64

    @property
    def experiment_episodes(self) -> int:
        """Paired episodes per condition and task: 30, enough for a minimum detectable effect a
        reader can use (each summary states it), affordable because the episodes run in batches."""
        return 1 if self.micro else 30

    @property
    def max_steps(self) -> int:
        return 8 if self.micro else 120 if self.quick else 200

    @property
    def sae_epochs(self) -> int:
        return 1 if self.micro else 2 if self.quick else 6

    @property
    def d_sae(self) -> int:
        return 64 if self.micro else 512

    @property
    def corpus_sentences(self) -> int:
        return 200 if self.micro else 1500

    @property
    def bootstrap(self) -> int:
        """Bootstrap resamples and null samples of the entanglement stage."""
        return 20 if self.micro else 300

    @property
    def experiment_tasks(self) -> list[str]:
        return ["open_drawer"] if self.quick or self.micro else ["open_drawer", "bowl_on_plate"]


TIMES_FILE = "stage_times.json"


class StageRunner:
    """Runs the demo's named stages once each, skipping a stage whose output is already there,
    printing what it does and how long it took. Times are kept in ``out/stage_times.json`` (a stage
    skipped on a rerun keeps the time it took when it ran)."""

    def __init__(self, out: Path, echo: Callable[[str], None]):
        self.out, self.echo, self.times = out, echo, {}
        recorded = read_optional_json(out / TIMES_FILE)
        self.recorded = recorded if isinstance(recorded, dict) else {}

    def run(self, name: str, done: Path, fn: Callable[[], object]) -> None:
        if done.exists():
            self.echo(f"[skip] {name}: {done} exists")
            return
        start = time.perf_counter()
        self.echo(f"[....] {name}")
        fn()
        self.times[name] = time.perf_counter() - start
        self.echo(f"[done] {name} ({self.times[name]:.0f} s)")
        self.save()

    def save(self) -> None:
        self.recorded.update({name: round(seconds, 2) for name, seconds in self.times.items()})
        write_json_atomic(self.out / TIMES_FILE, self.recorded)


def run_demo(config: DemoConfig = DemoConfig(), echo: Callable[[str], None] = print) -> Path:
    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    # Absolute: the experiment's spec resolves relative paths against its own folder, not the cwd.
    model_dir = (resolve_model(config.model) if config.model else checkpoint_path("tiny-vla-default")).resolve()
    base_dir = (resolve_model(config.base_lm) if config.base_lm else _base_lm_of(model_dir)).resolve()
    stages = StageRunner(out, echo)
    for saved in (model_dir, base_dir):  # seconds, not after minutes of demos: a model that no longer
        if (saved / "vla_steer_tiny_vla.json").is_file():  # computes its golden outputs stops here
            echo(f"[ok  ] {verify_model_dir(saved)}")
    stages.run("collect contrast demos", out / "demos" / "DONE", lambda: _collect(config))
    if not (model_dir / "vla_steer_tiny_vla.json").is_file():
        # No shipped checkpoint in this checkout: train the micro preset on the demos just collected.
        model_dir, base_dir = out / "model", out / "model" / "base_lm"
        stages.run(
            "train a micro tiny VLA (no shipped checkpoint)", model_dir / "model.safetensors", lambda: _train_micro(out)
        )
    stages.run("value vectors + clusters", out / "clusters" / "up.yaml", lambda: _token_space(model_dir, out, config))
    layer = _middle_layer(model_dir)
    stages.run(
        "activations (base LM, VLA)",
        out / "acts" / "vla.h5",
        lambda: _activations(model_dir, base_dir, out, layer, config.corpus_sentences),
    )
    stages.run("stage-1 SAE + encoder fine-tune", out / "saes" / "vla_ft" / "cfg.json", lambda: _saes(config, out))
    stages.run("segmentation", out / "manifests" / "front.json", lambda: _segment(out))
    stages.run("steering vectors", out / "vectors" / "front.safetensors", lambda: _vectors(model_dir, out, layer))
    stages.run("entanglement", out / "entanglement" / "scores.json", lambda: _entanglement(out, config.bootstrap))
    stages.run(
        "closed-loop experiment", out / "experiment" / "summary.json", lambda: _experiment(config, model_dir, layer)
    )
    stages.run("report", out / "experiment" / "report.html", lambda: _report(out))
    index = write_index(out, stages.recorded)
    echo(f"open {index}")
    return index


def _base_lm_of(model_dir: Path) -> Path:
    """The base LM a model was trained from: its own ``base_lm`` folder (``vla-steer train-pi05``
    writes one beside the tiny pi0.5), else the shipped base LM (the shipped tiny VLA's)."""
    own = model_dir / "base_lm"
    return own if (own / MARKER_FILE).is_file() else checkpoint_path("base-lm")


def _train_micro(out: Path) -> None:
    train_policy(out / "demos", out / "model", "micro", 0, quiet=True)


def _middle_layer(model_dir: Path) -> int:
    return load_adapter(model_dir).n_layers // 2


def _collect(config: DemoConfig) -> None:
    demos = config.out / "demos"
    for _, a, b in PAIRS:
        for task in (a, b):
            collect(
                CollectJob(
                    task,
                    "",
                    config.demonstration_episodes,
                    900_000 + config.seed,
                    demos / f"{task}.hdf5",
                    config.demonstration_image_size,
                ),
                only_successes=True,
            )
    (demos / "DONE").write_text("ok\n")


def _token_space(model_dir: Path, out: Path, config: DemoConfig) -> None:
    adapter = load_adapter(model_dir)
    write_value_vector_report(adapter, out / "value_vectors", top_k=10, source=model_dir)
    top = project_value_vectors(adapter, top_k=5)
    for concept, words in (
        ("fast", "fast,quickly,rapidly,swiftly"),
        ("slow", "slow,slowly,gently,carefully"),
        ("up", "up,high,lift,raise"),
    ):
        search = find_cluster(adapter, words.split(","), "knn", size=20, top=top, source=model_dir)
        search.cluster.concept = concept
        save_cluster(search.cluster, out / "clusters" / f"{concept}.yaml")
        if concept == "fast":
            kmeans = find_cluster(adapter, words.split(","), "kmeans", size=None, top=top, source=model_dir)
            plot_tsne(kmeans, out / "clusters" / "tsne_fast.png", max_iter=250 if config.micro else 1000)


def _activations(model_dir: Path, base_dir: Path, out: Path, layer: int, sentences: int = 1500) -> None:
    corpus = out / "acts" / "corpus.txt"
    corpus.parent.mkdir(parents=True, exist_ok=True)
    corpus.write_text("\n".join(build_corpus(seed=1, n_sentences=sentences)) + "\n")
    base = load_adapter(base_dir)
    collect_activations(
        base,
        text_frames(corpus),
        layer,
        "all",
        out / "acts" / "base.h5",
        dtype="float32",
        provenance=collection_provenance([corpus], model=str(base_dir), layer=layer),
    )
    vla = load_adapter(model_dir)
    demos = out / "demos"
    collect_activations(
        vla,
        demo_frames(demos, stride=3),
        layer,
        "instruction",
        out / "acts" / "vla.h5",
        dtype="float32",
        provenance=collection_provenance(demo_files(demos), model=str(model_dir), layer=layer),
    )


def _saes(config: DemoConfig, out: Path) -> None:
    pretrain(
        out / "acts" / "base.h5",
        out / "saes" / "base",
        PretrainConfig(d_sae=config.d_sae, epochs=config.sae_epochs, seed=config.seed),
    )
    finetune(
        out / "saes" / "base",
        out / "acts" / "vla.h5",
        out / "saes" / "vla_ft",
        FinetuneConfig(epochs=config.sae_epochs, seed=config.seed),
        quiet=True,
    )
    for name, sae in (("base", "base"), ("vla_ft", "vla_ft")):
        evaluate(out / "saes" / sae, out / "acts" / "vla.h5", out=out / "saes" / f"eval_{name}_on_vla.json")


def _segment(out: Path) -> None:
    for concept, a, b in PAIRS:
        segment_files(
            [out / "demos" / f"{a}.hdf5"], [out / "demos" / f"{b}.hdf5"], out / "manifests" / f"{concept}.json"
        )


def _vectors(model_dir: Path, out: Path, layer: int) -> None:
    adapter = load_adapter(model_dir)
    saes = {"pretrained": load_sae(out / "saes" / "base"), "finetuned": load_sae(out / "saes" / "vla_ft")}
    sparse = sae_beside_model(model_dir, layer)
    if sparse is not None:  # the shipped sparse SAE of this checkpoint: no training
        saes["sparse"] = load_sae(sparse)
    for concept, _, _ in PAIRS:
        manifest_path = out / "manifests" / f"{concept}.json"
        manifest = read_json_object(manifest_path)
        cluster = _concept_cluster(adapter, concept, out)
        vectors = compute_vectors(adapter, manifest, concept, layer, saes=saes, cluster=cluster, stride=3)
        save_vectors(
            vectors,
            out / "vectors" / f"{concept}.safetensors",
            provenance([manifest_path], model=str(model_dir), layer=layer),
        )


def _concept_cluster(adapter, concept: str, out: Path):
    search = find_cluster(adapter, concept, "knn", size=20)
    save_cluster(search.cluster, out / "clusters" / f"{concept}.yaml")
    return search.cluster


def _entanglement(out: Path, samples: int = 300) -> None:
    files = sorted((out / "vectors").glob("*.safetensors"))
    entanglement_table(
        files,
        [("open", "front"), ("open", "on"), ("on", "front")],
        out / "entanglement",
        bootstrap=samples,
        null_samples=samples,
    )


def _experiment(config: DemoConfig, model_dir: Path, layer: int) -> None:
    run_experiment(
        experiment_spec(config, model_dir, layer),
        config.out.resolve() / "experiment",
        workers=config.workers,
        batch=config.batch,
    )


def experiment_spec(config: DemoConfig, model_dir: Path, layer: int):
    """The demo's closed-loop experiment: each neuron condition has its own matched random-neuron
    control (``matched_to``: that condition's per-layer counts and alpha, the demo's seed)."""
    out = config.out.resolve()
    return parse_spec(
        {
            "name": "demo",
            "model": str(model_dir),
            "tasks": config.experiment_tasks,
            "episodes": config.experiment_episodes,
            "seed": config.seed,
            "max_steps": config.max_steps,
            "gifs": 1,
            "conditions": [
                {"name": "unsteered", "type": "unsteered"},
                {"name": "fast", "type": "neurons", "clusters": str(out / "clusters" / "fast.yaml"), "alpha": [6.0]},
                {"name": "slow", "type": "neurons", "clusters": str(out / "clusters" / "slow.yaml"), "alpha": [6.0]},
                {"name": "random_fast", "type": "random_neurons", "matched_to": "fast", "seed": config.seed},
                {"name": "random_slow", "type": "random_neurons", "matched_to": "slow", "seed": config.seed},
                {
                    "name": "open_vector",
                    "type": "vector",
                    "vectors": str(out / "vectors" / "open.safetensors"),
                    "method": "residual",
                    "alpha": [2.0],
                    "layer": layer,
                },
                *_sae_feature_conditions(out / "vectors" / "open.safetensors", model_dir, layer),
            ],
        },
        out / "experiment.yaml",
    )


#: How far the SAE-feature condition clamps its feature: this many times the feature's mean
#: activation on the concept's side of the contrast (the paper's clamping to a multiple of it).
SAE_CLAMP_FACTOR = 4.0


def _sae_feature_conditions(vectors_file: Path, model_dir: Path, layer: int) -> list[dict]:
    """The open concept steered through the shipped sparse SAE, where the vectors file has it: the
    feature the contrastive segmentation ranks first (largest latent mean difference), clamped to
    SAE_CLAMP_FACTOR x its mean activation on the open side, at the SAE's own site."""
    import numpy as np

    sae = sae_beside_model(model_dir, layer)
    vectors = load_vectors(vectors_file) if sae is not None and vectors_file.is_file() else None
    if vectors is None or "sae:sparse" not in vectors.methods:
        return []
    feature = int(vectors.metadata["sae:sparse:top_feature"])
    active = float(np.mean(vectors.methods["sae:sparse"].samples_a[:, feature]))
    return [
        {
            "name": "open_sae",
            "type": "sae_feature",
            "sae": str(sae),
            "feature": feature,
            "alpha": [round(SAE_CLAMP_FACTOR * active, 3)],
            "layer": layer,
            "positions": "instruction",
            "phase": "prefill",
        }
    ]


def _report(out: Path) -> None:
    build_report(out / "experiment")
