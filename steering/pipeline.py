"""`vla-steer demo`: the whole method on the embedded defaults, from a fresh clone to one page.

Stages (each writes under `out/` and is skipped when its output is already there, so a rerun
resumes): demos of the three contrast pairs -> value vectors and fast/slow/up clusters ->
activations of the base LM (text) and the VLA (instruction tokens) -> stage-1 SAE and its
encoder-only fine-tune -> segmentation -> steering vectors -> entanglement -> a closed-loop
experiment (unsteered, fast, slow, random neurons, a residual vector) -> its report -> index.html.
"""
from __future__ import annotations

import html
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

PAIRS = (("open", "open_drawer", "close_drawer"), ("on", "stove_on", "stove_off"),
         ("front", "bowl_front_of_plate", "bowl_behind_plate"))


@dataclass(frozen=True)
class DemoConfig:
    out: Path = Path("runs/demo")
    quick: bool = False
    seed: int = 0
    workers: int = 2
    model: Path | None = None          # default: the shipped tiny VLA
    base_lm: Path | None = None        # default: the shipped base LM it was fine-tuned from

    @property
    def demo_episodes(self) -> int:
        return 4 if self.quick else 10

    @property
    def experiment_episodes(self) -> int:
        return 10

    @property
    def sae_epochs(self) -> int:
        return 2 if self.quick else 6

    @property
    def experiment_tasks(self) -> list[str]:
        return ["open_drawer"] if self.quick else ["open_drawer", "bowl_on_plate"]


class Stages:
    """Runs named stages once each, printing what it does and how long it took."""

    def __init__(self, out: Path, echo: Callable[[str], None]):
        self.out, self.echo, self.times = out, echo, {}

    def run(self, name: str, done: Path, fn: Callable[[], object]) -> None:
        if done.exists():
            self.echo(f"[skip] {name}: {done} exists")
            return
        start = time.perf_counter()
        self.echo(f"[....] {name}")
        fn()
        self.times[name] = time.perf_counter() - start
        self.echo(f"[done] {name} ({self.times[name]:.0f} s)")


def run_demo(config: DemoConfig = DemoConfig(), echo: Callable[[str], None] = print) -> Path:
    from interp.models import checkpoint_path

    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    model_dir = config.model or checkpoint_path("tiny-vla-default")
    base_dir = config.base_lm or checkpoint_path("base-lm")
    stages = Stages(out, echo)
    stages.run("collect contrast demos", out / "demos" / "DONE", lambda: _collect(config))
    if not (model_dir / "vla_steer_tiny_vla.json").is_file():
        # No shipped checkpoint in this checkout: train the micro preset on the demos just collected.
        model_dir, base_dir = out / "model", out / "model" / "base_lm"
        stages.run("train a micro tiny VLA (no shipped checkpoint)", model_dir / "model.safetensors",
                   lambda: _train_micro(out))
    stages.run("value vectors + clusters", out / "clusters" / "up.yaml", lambda: _token_space(model_dir, out))
    layer = _middle_layer(model_dir)
    stages.run("activations (base LM, VLA)", out / "acts" / "vla.h5", lambda: _activations(model_dir, base_dir, out, layer))
    stages.run("stage-1 SAE + encoder fine-tune", out / "saes" / "vla_ft" / "cfg.json", lambda: _saes(config, out))
    stages.run("segmentation", out / "manifests" / "front.json", lambda: _segment(out))
    stages.run("steering vectors", out / "vectors" / "front.safetensors", lambda: _vectors(model_dir, out, layer))
    stages.run("entanglement", out / "entanglement" / "scores.json", lambda: _entanglement(out))
    stages.run("closed-loop experiment", out / "experiment" / "summary.json", lambda: _experiment(config, model_dir, layer))
    stages.run("report", out / "experiment" / "report.html", lambda: _report(out))
    index = write_index(out, stages.times)
    echo(f"open {index}")
    return index


def _train_micro(out: Path) -> None:
    from interp.models.train import train_policy

    train_policy(out / "demos", out / "model", "micro", 0, quiet=True)


def _middle_layer(model_dir: Path) -> int:
    from interp.adapters.inspect import load_adapter

    return load_adapter(model_dir).n_layers // 2


def _collect(config: DemoConfig) -> None:
    from rollouts.collect import CollectJob, collect

    demos = config.out / "demos"
    for _, a, b in PAIRS:
        for task in (a, b):
            collect(CollectJob(task, "", config.demo_episodes, 900_000 + config.seed, demos / f"{task}.hdf5", 64),
                    only_successes=True)
    (demos / "DONE").write_text("ok\n")


def _token_space(model_dir: Path, out: Path) -> None:
    from interp.adapters.inspect import load_adapter
    from interp.token_space import find_cluster, plot_tsne, save_cluster
    from interp.value_vectors import project_value_vectors, write_value_vector_report

    adapter = load_adapter(model_dir)
    write_value_vector_report(adapter, out / "value_vectors", top_k=10, source=model_dir)
    top = project_value_vectors(adapter, top_k=5)
    for concept, words in (("fast", "fast,quickly,rapidly,swiftly"), ("slow", "slow,slowly,gently,carefully"),
                           ("up", "up,high,lift,raise")):
        search = find_cluster(adapter, words.split(","), "knn", size=20, top=top, source=model_dir)
        search.cluster.concept = concept
        save_cluster(search.cluster, out / "clusters" / f"{concept}.yaml")
        if concept == "fast":
            kmeans = find_cluster(adapter, words.split(","), "kmeans", size=None, top=top, source=model_dir)
            plot_tsne(kmeans, out / "clusters" / "tsne_fast.png")


def _activations(model_dir: Path, base_dir: Path, out: Path, layer: int) -> None:
    from interp.activations import collect_activations, collection_provenance, demo_frames, text_frames
    from interp.adapters.inspect import load_adapter
    from interp.models import build_corpus

    corpus = out / "acts" / "corpus.txt"
    corpus.parent.mkdir(parents=True, exist_ok=True)
    corpus.write_text("\n".join(build_corpus(seed=1, n_sentences=1500)) + "\n")
    base = load_adapter(base_dir)
    collect_activations(base, text_frames(corpus), layer, "all", out / "acts" / "base.h5", dtype="float32",
                        provenance=collection_provenance([corpus], model=str(base_dir), layer=layer))
    vla = load_adapter(model_dir)
    demos = out / "demos"
    collect_activations(vla, demo_frames(demos, stride=3), layer, "instruction", out / "acts" / "vla.h5",
                        dtype="float32", provenance=collection_provenance(sorted(demos.glob("*.hdf5")),
                                                                          model=str(model_dir), layer=layer))


def _saes(config: DemoConfig, out: Path) -> None:
    from sae.finetune import FinetuneConfig, finetune
    from sae.metrics import evaluate
    from sae.train import PretrainConfig, pretrain

    pretrain(out / "acts" / "base.h5", out / "saes" / "base", PretrainConfig(d_sae=512, epochs=config.sae_epochs,
                                                                             seed=config.seed))
    finetune(out / "saes" / "base", out / "acts" / "vla.h5", out / "saes" / "vla_ft",
             FinetuneConfig(epochs=config.sae_epochs, seed=config.seed), quiet=True)
    for name, sae in (("base", "base"), ("vla_ft", "vla_ft")):
        evaluate(out / "saes" / sae, out / "acts" / "vla.h5", out=out / "saes" / f"eval_{name}_on_vla.json")


def _segment(out: Path) -> None:
    from steering.contrastive import segment_files

    for concept, a, b in PAIRS:
        segment_files([out / "demos" / f"{a}.hdf5"], [out / "demos" / f"{b}.hdf5"], out / "manifests" / f"{concept}.json")


def _vectors(model_dir: Path, out: Path, layer: int) -> None:
    from interp.adapters.inspect import load_adapter
    from sae.io import load_sae
    from steering.files import provenance
    from steering.vectors import compute_vectors, save_vectors

    adapter = load_adapter(model_dir)
    saes = {"pretrained": load_sae(out / "saes" / "base"), "finetuned": load_sae(out / "saes" / "vla_ft")}
    for concept, _, _ in PAIRS:
        manifest_path = out / "manifests" / f"{concept}.json"
        manifest = json.loads(manifest_path.read_text())
        cluster = _concept_cluster(adapter, concept, out)
        vectors = compute_vectors(adapter, manifest, concept, layer, saes=saes, cluster=cluster, stride=3)
        save_vectors(vectors, out / "vectors" / f"{concept}.safetensors",
                     provenance([manifest_path], model=str(model_dir), layer=layer))


def _concept_cluster(adapter, concept: str, out: Path):
    from interp.token_space import find_cluster, save_cluster

    search = find_cluster(adapter, concept, "knn", size=20)
    save_cluster(search.cluster, out / "clusters" / f"{concept}.yaml")
    return search.cluster


def _entanglement(out: Path) -> None:
    from steering.entanglement import entanglement_table

    files = sorted((out / "vectors").glob("*.safetensors"))
    entanglement_table(files, [("open", "front"), ("open", "on"), ("on", "front")], out / "entanglement",
                       bootstrap=300, null_samples=300)


def _experiment(config: DemoConfig, model_dir: Path, layer: int) -> None:
    from rollouts.experiment import parse_spec, run_experiment

    out = config.out.resolve()
    spec = parse_spec({
        "name": "demo", "model": str(model_dir), "tasks": config.experiment_tasks,
        "episodes": config.experiment_episodes, "seed": config.seed, "max_steps": 120 if config.quick else 200,
        "gifs": 1,
        "conditions": [
            {"name": "unsteered", "type": "unsteered"},
            {"name": "fast", "type": "neurons", "clusters": str(out / "clusters" / "fast.yaml"), "alpha": [6.0]},
            {"name": "slow", "type": "neurons", "clusters": str(out / "clusters" / "slow.yaml"), "alpha": [6.0]},
            {"name": "random", "type": "random_neurons", "clusters": str(out / "clusters" / "fast.yaml"),
             "alpha": [6.0], "seed": config.seed},
            {"name": "open_vector", "type": "vector", "vectors": str(out / "vectors" / "open.safetensors"),
             "method": "residual", "alpha": [2.0], "layer": layer},
        ]}, out / "experiment.yaml")
    run_experiment(spec, out / "experiment", workers=config.workers)


def _report(out: Path) -> None:
    from rollouts.report import build_report

    build_report(out / "experiment")


def write_index(out: Path, times: dict[str, float]) -> Path:
    """One page linking every figure and table the demo wrote."""
    from steering.files import atomic_path

    groups = []
    for title, pattern in (("Experiment report", "experiment/report.html"), ("Value vectors", "value_vectors/*"),
                           ("Clusters", "clusters/*"), ("SAEs", "saes/*.json"), ("Segmentation", "manifests/*"),
                           ("Entanglement", "entanglement/*"), ("Vectors", "vectors/*")):
        items = []
        for path in sorted(out.glob(pattern)):
            rel = path.relative_to(out).as_posix()
            thumb = f"<br><img src='{html.escape(rel)}' alt='{html.escape(rel)}' width='360'>" if path.suffix == ".png" else ""
            items.append(f"<li><a href='{html.escape(rel)}'>{html.escape(rel)}</a>{thumb}</li>")
        if items:
            groups.append(f"<h2>{title}</h2><ul>{''.join(items)}</ul>")
    timing = "".join(f"<li>{html.escape(k)}: {v:.0f} s</li>" for k, v in times.items())
    page = ("<!doctype html><html lang='en'><head><meta charset='utf-8'><title>vla-steer demo</title>"
            "<style>body{font-family:system-ui,sans-serif;max-width:1100px;margin:2rem auto}li{margin:.4rem 0}</style>"
            f"</head><body><h1>vla-steer demo</h1>{''.join(groups)}"
            f"<h2>Stage times (this run)</h2><ul>{timing or '<li>all stages reused</li>'}</ul></body></html>")
    index = out / "index.html"
    with atomic_path(index) as tmp:
        tmp.write_text(page)
    return index
