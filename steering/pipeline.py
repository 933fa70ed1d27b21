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
    """Where and how big. ``quick`` shrinks every stage (about half the time); ``micro`` is the
    smallest run that still goes through every stage and file (the pipeline's test uses it with a
    micro model: seconds per stage, numbers that mean nothing)."""

    out: Path = Path("runs/demo")
    quick: bool = False
    seed: int = 0
    workers: int = 2
    model: Path | None = None          # default: the shipped tiny VLA (a directory or a shipped name); a tiny pi0.5 too
    base_lm: Path | None = None        # default: the model's own base_lm folder, else the shipped base LM
    micro: bool = False
    batch: int = 16                    # closed-loop episodes per worker in lockstep (rollouts.batched)

    @property
    def demo_episodes(self) -> int:
        return 2 if self.micro else 4 if self.quick else 10

    @property
    def demo_image_size(self) -> int:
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


class Stages:
    """Runs named stages once each, printing what it does and how long it took. Times are kept in
    ``out/stage_times.json`` (a stage skipped on a rerun keeps the time it took when it ran)."""

    def __init__(self, out: Path, echo: Callable[[str], None]):
        self.out, self.echo, self.times = out, echo, {}
        try:
            self.recorded = json.loads((out / TIMES_FILE).read_text())
        except (OSError, ValueError):
            self.recorded = {}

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
        from vla_steer.files import write_json_atomic

        self.recorded.update({name: round(seconds, 2) for name, seconds in self.times.items()})
        write_json_atomic(self.out / TIMES_FILE, self.recorded)


def run_demo(config: DemoConfig = DemoConfig(), echo: Callable[[str], None] = print) -> Path:
    from interp.models import checkpoint_path, resolve_model

    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    # Absolute: the experiment's spec resolves relative paths against its own folder, not the cwd.
    model_dir = (resolve_model(config.model) if config.model else checkpoint_path("tiny-vla-default")).resolve()
    base_dir = (resolve_model(config.base_lm) if config.base_lm else _base_lm_of(model_dir)).resolve()
    stages = Stages(out, echo)
    for saved in (model_dir, base_dir):     # seconds, not after minutes of demos: a model that no longer
        if (saved / "vla_steer_tiny_vla.json").is_file():     # computes its golden outputs stops here
            from interp.models.golden import verify_model_dir

            echo(f"[ok  ] {verify_model_dir(saved)}")
    stages.run("collect contrast demos", out / "demos" / "DONE", lambda: _collect(config))
    if not (model_dir / "vla_steer_tiny_vla.json").is_file():
        # No shipped checkpoint in this checkout: train the micro preset on the demos just collected.
        model_dir, base_dir = out / "model", out / "model" / "base_lm"
        stages.run("train a micro tiny VLA (no shipped checkpoint)", model_dir / "model.safetensors",
                   lambda: _train_micro(out))
    stages.run("value vectors + clusters", out / "clusters" / "up.yaml", lambda: _token_space(model_dir, out, config))
    layer = _middle_layer(model_dir)
    stages.run("activations (base LM, VLA)", out / "acts" / "vla.h5",
               lambda: _activations(model_dir, base_dir, out, layer, config.corpus_sentences))
    stages.run("stage-1 SAE + encoder fine-tune", out / "saes" / "vla_ft" / "cfg.json", lambda: _saes(config, out))
    stages.run("segmentation", out / "manifests" / "front.json", lambda: _segment(out))
    stages.run("steering vectors", out / "vectors" / "front.safetensors", lambda: _vectors(model_dir, out, layer))
    stages.run("entanglement", out / "entanglement" / "scores.json", lambda: _entanglement(out, config.bootstrap))
    stages.run("closed-loop experiment", out / "experiment" / "summary.json", lambda: _experiment(config, model_dir, layer))
    stages.run("report", out / "experiment" / "report.html", lambda: _report(out))
    index = write_index(out, stages.recorded)
    echo(f"open {index}")
    return index


def _base_lm_of(model_dir: Path) -> Path:
    """The base LM a model was trained from: its own ``base_lm`` folder (``vla-steer train-pi05``
    writes one beside the tiny pi0.5), else the shipped base LM (the shipped tiny VLA's)."""
    from interp.models import checkpoint_path
    from interp.models.io import MARKER_FILE

    own = model_dir / "base_lm"
    return own if (own / MARKER_FILE).is_file() else checkpoint_path("base-lm")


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
            collect(CollectJob(task, "", config.demo_episodes, 900_000 + config.seed, demos / f"{task}.hdf5",
                               config.demo_image_size), only_successes=True)
    (demos / "DONE").write_text("ok\n")


def _token_space(model_dir: Path, out: Path, config: DemoConfig) -> None:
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
            plot_tsne(kmeans, out / "clusters" / "tsne_fast.png", max_iter=250 if config.micro else 1000)


def _activations(model_dir: Path, base_dir: Path, out: Path, layer: int, sentences: int = 1500) -> None:
    from interp.activations import collect_activations, collection_provenance, demo_frames, text_frames
    from interp.adapters.inspect import load_adapter
    from interp.models import build_corpus

    corpus = out / "acts" / "corpus.txt"
    corpus.parent.mkdir(parents=True, exist_ok=True)
    corpus.write_text("\n".join(build_corpus(seed=1, n_sentences=sentences)) + "\n")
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

    pretrain(out / "acts" / "base.h5", out / "saes" / "base", PretrainConfig(d_sae=config.d_sae, epochs=config.sae_epochs,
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
    from sae.io import load_sae, sae_beside_model
    from vla_steer.files import provenance
    from steering.vectors import compute_vectors, save_vectors

    adapter = load_adapter(model_dir)
    saes = {"pretrained": load_sae(out / "saes" / "base"), "finetuned": load_sae(out / "saes" / "vla_ft")}
    sparse = sae_beside_model(model_dir, layer)
    if sparse is not None:                 # the shipped sparse SAE of this checkpoint (issue 15): no training
        saes["sparse"] = load_sae(sparse)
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


def _entanglement(out: Path, samples: int = 300) -> None:
    from steering.entanglement import entanglement_table

    files = sorted((out / "vectors").glob("*.safetensors"))
    entanglement_table(files, [("open", "front"), ("open", "on"), ("on", "front")], out / "entanglement",
                       bootstrap=samples, null_samples=samples)


def _experiment(config: DemoConfig, model_dir: Path, layer: int) -> None:
    from rollouts.experiment import run_experiment

    run_experiment(experiment_spec(config, model_dir, layer), config.out.resolve() / "experiment",
                   workers=config.workers, batch=config.batch)


def experiment_spec(config: DemoConfig, model_dir: Path, layer: int):
    """The demo's closed-loop experiment: each neuron condition has its own matched random-neuron
    control (``matched_to``: that condition's per-layer counts and alpha, the demo's seed)."""
    from rollouts.experiment import parse_spec

    out = config.out.resolve()
    return parse_spec({
        "name": "demo", "model": str(model_dir), "tasks": config.experiment_tasks,
        "episodes": config.experiment_episodes, "seed": config.seed, "max_steps": config.max_steps,
        "gifs": 1,
        "conditions": [
            {"name": "unsteered", "type": "unsteered"},
            {"name": "fast", "type": "neurons", "clusters": str(out / "clusters" / "fast.yaml"), "alpha": [6.0]},
            {"name": "slow", "type": "neurons", "clusters": str(out / "clusters" / "slow.yaml"), "alpha": [6.0]},
            {"name": "random_fast", "type": "random_neurons", "matched_to": "fast", "seed": config.seed},
            {"name": "random_slow", "type": "random_neurons", "matched_to": "slow", "seed": config.seed},
            {"name": "open_vector", "type": "vector", "vectors": str(out / "vectors" / "open.safetensors"),
             "method": "residual", "alpha": [2.0], "layer": layer},
            *_sae_feature_conditions(out / "vectors" / "open.safetensors", model_dir, layer),
        ]}, out / "experiment.yaml")


#: How far the SAE-feature condition clamps its feature: this many times the feature's mean
#: activation on the concept's side of the contrast (the paper's clamping to a multiple of it).
SAE_CLAMP_FACTOR = 4.0


def _sae_feature_conditions(vectors_file: Path, model_dir: Path, layer: int) -> list[dict]:
    """The open concept steered through the shipped sparse SAE, where the vectors file has it: the
    feature the contrastive segmentation ranks first (largest latent mean difference), clamped to
    SAE_CLAMP_FACTOR x its mean activation on the open side, at the SAE's own site."""
    import numpy as np

    from sae.io import sae_beside_model
    from steering.vectors import load_vectors

    sae = sae_beside_model(model_dir, layer)
    vectors = load_vectors(vectors_file) if sae is not None and vectors_file.is_file() else None
    if vectors is None or "sae:sparse" not in vectors.methods:
        return []
    feature = int(vectors.metadata["sae:sparse:top_feature"])
    active = float(np.mean(vectors.methods["sae:sparse"].samples_a[:, feature]))
    return [{"name": "open_sae", "type": "sae_feature", "sae": str(sae), "feature": feature,
             "alpha": [round(SAE_CLAMP_FACTOR * active, 3)], "layer": layer, "positions": "instruction",
             "phase": "prefill"}]


def _report(out: Path) -> None:
    from rollouts.report import build_report

    build_report(out / "experiment")


# ----- index.html: what the run found ---------------------------------------------------------------
INDEX_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2rem auto;max-width:1150px;color:#222;
line-height:1.45;padding:0 1rem} h1{font-size:1.7rem;margin-bottom:.2rem} h2{margin-top:2rem;border-bottom:1px solid #ddd}
.meta{color:#555} table{border-collapse:collapse;font-size:.85rem;margin:.6rem 0}
th,td{border-bottom:1px solid #eee;padding:.3rem .55rem;text-align:left;vertical-align:top} th{background:#f6f6f6}
td.num{text-align:right} td.short{white-space:nowrap} .grid{display:flex;flex-wrap:wrap;gap:1.2rem;align-items:flex-start}
figure{margin:0;max-width:540px} figure img{max-width:100%;border:1px solid #eee}
figcaption{font-size:.8rem;color:#555} ol.stages li{margin:.45rem 0} .stage{font-weight:600}
.files{font-size:.85rem} .files p{margin:.3rem 0} .note{font-size:.85rem;color:#555;max-width:62rem}
img.gif{image-rendering:pixelated;width:256px}
.missing{color:#b3261e}
"""
#: What index.html shows inline, with a caption each (path under the run directory).
KEY_FIGURES = (
    ("clusters/tsne_fast.png", "Token space: the value vectors' semantic embeddings (t-SNE), coloured by k-means "
                               "cluster; circled: the cluster nearest the 'fast' synonyms (the fast condition "
                               "uses the 20 knn neurons of clusters/fast.yaml)"),
    ("value_vectors/action_token_fraction.png", "Value vectors dominated by action tokens, per layer"),
    ("manifests/open.png", "Segmentation: the separating state dimension over each demo, open vs close"),
    ("entanglement/entanglement_residual.png", "Entanglement |cos| between concept directions (residual space), "
                                               "95 % intervals and nulls"),
    ("entanglement/entanglement_latent.png", "Entanglement in SAE latent space"),
)


def write_index(out: Path, times: dict[str, float] | None = None) -> Path:
    """``out/index.html``: what the demo found. The headline numbers with their intervals (read from
    the run's ``experiment/summary.json``, ``entanglement/scores.json`` and SAE evaluation files),
    one sentence per stage, the key figures inline, and links to every other file."""
    from vla_steer.files import atomic_path

    out = Path(out)
    body = [_index_header(out), _headline_section(out), _stage_section(out, times or {}),
            _key_figures(out), _file_links(out)]
    page = ("<!doctype html><html lang='en'><head><meta charset='utf-8'><title>vla-steer demo: what it found</title>"
            f"<style>{INDEX_CSS}</style></head><body>{''.join(body)}</body></html>")
    index = out / "index.html"
    with atomic_path(index) as tmp:
        tmp.write_text(page)
    return index


def _json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _esc(value: object) -> str:
    return html.escape(str(value))


def _missing(what: str) -> str:
    return f"<span class='missing'>not available ({_esc(what)} is missing: rerun the demo)</span>"


def _index_header(out: Path) -> str:
    spec = _json(out / "experiment" / "spec.json") or {}
    model = spec.get("model", "?")
    return ("<h1>vla-steer demo: what it found</h1>"
            f"<p class='meta'>Model <code>{_esc(model)}</code>; every file this page reads is in "
            f"<code>{_esc(out)}</code>. The closed-loop report is <a href='experiment/report.html'>"
            "experiment/report.html</a>.</p>")


# headline ------------------------------------------------------------------------------------------
def _headline_section(out: Path) -> str:
    return "<h2>Headline numbers</h2>" + _experiment_table(out) + _entanglement_table(out)


def _experiment_table(out: Path) -> str:
    from rollouts.report import MARKDOWN_COLUMNS, markdown_rows

    summary = _json(out / "experiment" / "summary.json")
    if not summary or not summary.get("conditions"):
        return f"<p>Closed-loop experiment: {_missing('experiment/summary.json')}</p>"
    spec = _json(out / "experiment" / "spec.json") or {}
    per_point = max(s["episodes"] for s in summary["conditions"].values())
    head = "".join(f"<th>{_esc(c)}</th>" for c in MARKDOWN_COLUMNS)
    rows = []
    for row in markdown_rows(summary):
        cells = "".join(f"<td class='{'short' if c == 'condition' else 'num short' if i < 3 else 'num'}'>"
                        f"{_esc(row[c])}</td>" for i, c in enumerate(MARKDOWN_COLUMNS))
        rows.append(f"<tr data-condition='{_esc(row['condition'])}'>{cells}</tr>")
    tasks = ", ".join(spec.get("tasks", [])) or "?"
    per_task = max((t["episodes"] for s in summary["conditions"].values() for t in s.get("per_task", {}).values()),
                   default=per_point)
    each = f" ({per_task} per task)" if per_task != per_point else ""
    return (f"<h3>Closed loop: {_esc(tasks)}, {per_point} paired episode{'' if per_point == 1 else 's'} per "
            f"condition{each}, at most {_esc(spec.get('max_steps', '?'))} steps</h3>"
            f"<p>{_experiment_sentence(summary)}</p>"
            f"<table id='experiment'><tr>{head}</tr>{''.join(rows)}</table>"
            "<p class='note'>Success: Wilson 95 % interval. Displacement: mean end-effector path per step, "
            "bootstrap 95 % interval. Paired columns (episode i of every condition starts from the same "
            "seed): relative change [bootstrap 95 % interval of the paired difference, relative to the "
            "control mean], paired t-test p, Cohen's d<sub>z</sub>; McNemar: pairs lost and gained against "
            "unsteered, exact p. From <a href='experiment/summary.json'>experiment/summary.json</a>.</p>")


def _experiment_sentence(summary: dict) -> str:
    """What the closed loop showed, in words: which conditions moved displacement per step or
    success against unsteered by what their tests support."""
    conditions = summary["conditions"]
    base = conditions.get("unsteered")
    parts = []
    if base:
        n = base["episodes"] - base["errors"]
        parts.append(f"Unsteered, the policy succeeds in {base['successes']}/{n} episodes.")
    moved, unmoved = [], []
    for comp in summary.get("comparisons", []):
        if comp.get("baseline") != "unsteered" or "displacement_per_step" not in comp:
            continue
        d = comp["displacement_per_step"]
        rel = d.get("relative_difference")
        text = f"{comp['condition']} ({rel * 100:+.1f} %)" if isinstance(rel, (int, float)) and rel == rel else comp["condition"]
        (moved if d.get("significant") else unmoved).append(text)
    if moved:
        parts.append("Against unsteered, displacement per step changes significantly (paired test and "
                     f"interval agree) under {', '.join(moved)}.")
    if unmoved:
        parts.append(f"No significant change under {', '.join(unmoved)}.")
    for comp in summary.get("comparisons", []):
        if comp.get("baseline_kind") == "matched_random" and "displacement_per_step" in comp:
            d = comp["displacement_per_step"]
            rel = d.get("relative_difference")
            change = f"{rel * 100:+.1f} %" if isinstance(rel, (int, float)) and rel == rel else "n/a"
            parts.append(f"{comp['condition']} vs its matched random neurons ({comp['baseline']}): {change}, "
                         f"{'significant' if d.get('significant') else 'not significant'}.")
    crashed = sum(s["errors"] for s in conditions.values())
    if crashed:
        parts.append(f"{crashed} episodes crashed and are counted apart.")
    return _esc(" ".join(parts))


#: The entanglement methods the index page shows (all of them are in entanglement/scores.md).
ENTANGLEMENT_TABLE_METHODS = ("residual", "pca", "sae:finetuned", "sae:sparse", "sae:sparse:dec")


def _entanglement_table(out: Path) -> str:
    from steering.entanglement import score_marks

    table = _json(out / "entanglement" / "scores.json")
    if not table:
        return f"<p>Entanglement: {_missing('entanglement/scores.json')}</p>"
    rows = []
    for s in table["scores"]:
        if s["method"] not in ENTANGLEMENT_TABLE_METHODS:
            continue
        ci = s.get("ci95")
        shuffled = s.get("null_shuffled_labels")
        rows.append("<tr>" + "".join(f"<td{cls}>{_esc(v)}</td>" for cls, v in (
            ("", f"{s['pair'][0]} / {s['pair'][1]}"), ("", s["method"]), (" class=num", f"{s['E']:.3f}"),
            (" class=num", (f"[{ci[0]:.3f}, {ci[1]:.3f}]" if ci else "n/a")
             + "".join(f" ({mark})" for mark in score_marks(s) if "null" not in mark)),
            (" class=num", f"{s['null_random']['p95']:.3f}"),
            (" class=num", "n/a" if not shuffled else "uninformative" if shuffled.get("uninformative")
             else f"{shuffled['p95']:.3f} (p = {shuffled['p_value']:.3f})"))) + "</tr>")
    return ("<h3>Entanglement: |cos| between concept directions</h3>"
            f"<p>{_esc(_entanglement_sentence(table))}</p>"
            "<table id='entanglement'><tr><th>pair</th><th>method</th><th>E</th><th>95 % CI</th>"
            "<th>random-direction null p95</th><th>shuffled-label null p95</th></tr>" + "".join(rows) + "</table>"
            "<p class='note'>Residual mean difference, its first principal component, the fine-tuned SAE's "
            "latent difference (the paper's: dense) and the shipped sparse SAE's (TopK, L0 32) latent difference "
            "and its decoded top feature; every method is in <a href='entanglement/scores.md'>entanglement/scores.md</a> "
            "(from <a href='entanglement/scores.json'>scores.json</a>).</p>")


def _entanglement_sentence(table: dict) -> str:
    scores = table["scores"]
    tested = [s for s in scores if s.get("null_shuffled_labels") and not s["null_shuffled_labels"].get("uninformative")]
    above = [s for s in tested if s["E"] > s["null_shuffled_labels"]["p95"]]
    above_random = [s for s in scores if s["E"] > s["null_random"]["p95"]]
    text = (f"{len(above_random)} of {len(scores)} scores exceed the 95th percentile of random directions; "
            f"{len(above)} of the {len(tested)} with an informative shuffled-label null exceed that null")
    if tested and not above:
        text += (", so what these |cos| values measure is the shape of the residual distribution, "
                 "not a concept-specific overlap")
    return text + "."


# one sentence per stage ---------------------------------------------------------------------------
def _stage_section(out: Path, times: dict[str, float]) -> str:
    items = []
    for name, links, fn in _STAGE_SENTENCES:
        try:
            sentence = fn(out)
        except (OSError, KeyError, ValueError, TypeError, IndexError) as err:
            sentence = _missing(f"{links[0]} ({type(err).__name__})")
        seconds = times.get(name)
        took = f" <span class='meta'>({seconds:.0f} s)</span>" if isinstance(seconds, (int, float)) else ""
        link = " ".join(f"<a href='{_esc(target)}'>{_esc(target)}</a>" for target in links)
        items.append(f"<li><span class='stage'>{_esc(name)}</span>{took}: {sentence} {link}</li>")
    return "<h2>What each stage did</h2><ol class='stages'>" + "".join(items) + "</ol>"


def _demos_sentence(out: Path) -> str:
    import h5py

    counts, size = {}, None
    for path in sorted((out / "demos").glob("*.hdf5")):
        with h5py.File(path, "r") as f:
            counts[path.stem] = int(f["data"].attrs["num_demos"])
            first = next(iter(f["data"].values()))
            size = first["obs"]["agentview_rgb"].shape[1]
    if not counts:
        raise FileNotFoundError("demos/*.hdf5")
    per = sorted(set(counts.values()))
    return _esc(f"{sum(counts.values())} successful scripted-expert demos ({'-'.join(map(str, per))} per task) of "
                f"the three contrast pairs (open/close the drawer, stove on/off, bowl in front of/behind the "
                f"plate), {size}x{size} images, in LIBERO's HDF5 schema.")


def _value_vectors_sentence(out: Path) -> str:
    stats = json.loads((out / "value_vectors" / "action_token_fraction.json").read_text())
    layers = ", ".join(f"L{r['layer']} {r['fraction']:.2f}" for r in stats["per_layer"])
    return _esc(f"Every FFN value vector projected onto the vocabulary: {stats['overall_fraction']:.1%} are "
                f"dominated by action tokens (more than {stats['threshold']:.0%} of their top-{stats['top_k']} "
                f"tokens are action bins; per layer {layers}).")


def _clusters_sentence(out: Path) -> str:
    import yaml

    parts = []
    for concept in ("fast", "slow", "up"):
        data = yaml.safe_load((out / "clusters" / f"{concept}.yaml").read_text())
        counts: dict[int, int] = {}
        for n in data["neurons"]:
            counts[n["layer"]] = counts.get(n["layer"], 0) + 1
        per_layer = ", ".join(f"L{layer} {count}" for layer, count in sorted(counts.items()))
        top = data["neurons"][0]
        parts.append(f"{concept} {len(data['neurons'])} ({per_layer}; most similar L{top['layer']}N{top['neuron']}: "
                     f"{', '.join(top['tokens'][:4])})")
    method = data.get("method", "knn")
    return _esc(f"Neurons chosen by {method} in token space (cosine of their semantic embeddings to the concept's "
                f"synonyms): {'; '.join(parts)}.")


def _activations_sentence(out: Path) -> str:
    import h5py

    rows = {}
    for name in ("base", "vla"):
        with h5py.File(out / "acts" / f"{name}.h5", "r") as f:
            rows[name] = (int(f.attrs["n_rows"]), int(f.attrs["d_model"]), f.attrs.get("layer"))
    return _esc(f"Residual stream after block {rows['vla'][2]}: {rows['base'][0]:,} rows from the base LM on "
                f"generated text (all positions) and {rows['vla'][0]:,} from the VLA at the instruction tokens of "
                f"the demos' frames, {rows['vla'][1]} wide.")


def _saes_sentence(out: Path) -> str:
    base = json.loads((out / "saes" / "eval_base_on_vla.json").read_text())["metrics"]
    ft = json.loads((out / "saes" / "eval_vla_ft_on_vla.json").read_text())["metrics"]
    own = _json(out / "saes" / "base" / "training_metrics.json")
    text = (f"On the VLA's instruction residuals the stage-1 SAE (trained on the base LM's text) explains "
            f"{base['explained_variance']:.3f} of the variance at L0 {base['l0']:.1f}; its encoder-only fine-tune "
            f"explains {ft['explained_variance']:.3f} at L0 {ft['l0']:.1f}")
    if own:
        text += f" (the stage-1 SAE on its own training text: {own['metrics']['explained_variance']:.3f})"
    return _esc(text + ". In-sample numbers: the fine-tune is scored on the store it was trained on.")


def _segmentation_sentence(out: Path) -> str:
    parts = []
    for concept, _, _ in PAIRS:
        manifest = json.loads((out / "manifests" / f"{concept}.json").read_text())
        parts.append(f"{concept}: {manifest['dim_name']} ({len(manifest['segments'])} segments)")
    return _esc("The state dimension that separates each pair, found without being told: " + "; ".join(parts) + ".")


def _vectors_sentence(out: Path) -> str:
    from steering.vectors import load_vectors

    loaded = [load_vectors(out / "vectors" / f"{concept}.safetensors") for concept, _, _ in PAIRS]
    return _esc(f"Directions for {', '.join(v.concept for v in loaded)} at layer {loaded[0].layer} by "
                f"{len(loaded[0].methods)} methods: {', '.join(loaded[0].methods)}.")


def _entanglement_stage_sentence(out: Path) -> str:
    table = json.loads((out / "entanglement" / "scores.json").read_text())
    residual = [s for s in table["scores"] if s["method"] == "residual"]
    pairs = "; ".join(f"{s['pair'][0]}/{s['pair'][1]} {s['E']:.3f}" for s in residual)
    methods = sorted({s["method"] for s in table["scores"]})
    return _esc(f"|cos| between the concepts' directions by {len(methods)} methods, with bootstrap intervals over "
                f"episodes, a random-direction null and a shuffled-label null (residual method: {pairs}); "
                f"{len(table.get('warnings', []))} interval or null warnings, listed in scores.md.")


def _experiment_stage_sentence(out: Path) -> str:
    summary = json.loads((out / "experiment" / "summary.json").read_text())
    points = list(summary["conditions"])
    episodes = sum(s["episodes"] for s in summary["conditions"].values())
    return _esc(f"{episodes} closed-loop episodes over {len(points)} condition points ({', '.join(points)}), "
                "paired by seed; the table above.")


def _report_sentence(out: Path) -> str:
    path = out / "experiment" / "report.html"
    if not path.is_file():
        raise FileNotFoundError(path)
    return _esc(f"One self-contained HTML file ({path.stat().st_size / 1e6:.1f} MB: tables, figures, "
                "side-by-side GIFs of the same seed).")


_STAGE_SENTENCES = (
    ("collect contrast demos", ("demos/",), _demos_sentence),
    ("value vectors + clusters", ("value_vectors/top_tokens.txt", "clusters/"),
     lambda out: _value_vectors_sentence(out) + " " + _clusters_sentence(out)),
    ("activations (base LM, VLA)", ("acts/",), _activations_sentence),
    ("stage-1 SAE + encoder fine-tune", ("saes/eval_vla_ft_on_vla.json",), _saes_sentence),
    ("segmentation", ("manifests/",), _segmentation_sentence),
    ("steering vectors", ("vectors/",), _vectors_sentence),
    ("entanglement", ("entanglement/scores.md",), _entanglement_stage_sentence),
    ("closed-loop experiment", ("experiment/summary.json",), _experiment_stage_sentence),
    ("report", ("experiment/report.html",), _report_sentence),
)


# figures and files --------------------------------------------------------------------------------
def _key_figures(out: Path) -> str:
    figures = [f"<figure><a href='{_esc(rel)}'><img src='{_esc(rel)}' alt='{_esc(caption)}'></a>"
               f"<figcaption>{_esc(caption)}</figcaption></figure>"
               for rel, caption in KEY_FIGURES if (out / rel).is_file()]
    gifs = _gif_pair(out)
    if not figures and not gifs:
        return ""
    pair = ("<h3>The same episode, unsteered and steered</h3><div class='grid'>" + "".join(gifs) + "</div>"
            if gifs else "")
    return "<h2>Key figures</h2><div class='grid'>" + "".join(figures) + "</div>" + pair


def _gif_pair(out: Path) -> list[str]:
    """The first unsteered GIF and the same episode under the first neurons condition."""
    gifs = out / "experiment" / "gifs"
    first = sorted(gifs.glob("unsteered/*.gif"))[:1]
    if not first:
        return []
    summary = _json(out / "experiment" / "summary.json") or {"conditions": {}}
    steered = [p for p, s in summary["conditions"].items() if s.get("type") == "neurons"][:1]
    safe = [p.replace("/", "_").replace("@", "_").replace(",", "_").replace("=", "") for p in steered]
    out_list = []
    for folder, label in (("unsteered", "unsteered"), *((f, p) for f, p in zip(safe, steered))):
        path = gifs / folder / first[0].name
        if path.is_file():
            rel = path.relative_to(out).as_posix()
            out_list.append(f"<figure><img class='gif' src='{_esc(rel)}' alt='{_esc(label)}'>"
                            f"<figcaption>{_esc(label)}, {_esc(first[0].stem)} (same seed)</figcaption></figure>")
    return out_list


def _file_links(out: Path) -> str:
    groups = []
    for title, pattern in (("Experiment", "experiment/*.*"), ("Value vectors", "value_vectors/*"),
                           ("Clusters", "clusters/*"), ("Activations", "acts/*.h5"), ("SAEs", "saes/*"),
                           ("Segmentation", "manifests/*"), ("Vectors", "vectors/*"), ("Entanglement", "entanglement/*"),
                           ("Demos", "demos/*.hdf5")):
        items = [f"<a href='{_esc(p.relative_to(out).as_posix())}'>{_esc(p.relative_to(out).as_posix())}</a>"
                 for p in sorted(out.glob(pattern)) if not p.name.startswith(".")]
        if items:
            groups.append(f"<p><b>{title}</b>: {', '.join(items)}</p>")
    return "<h2>Every file</h2><div class='files'>" + "".join(groups) + "</div>"
