"""index.html of `vla-steer demo`: what the run found, read back from the files its stages wrote.

The headline numbers with intervals come from the run's JSON files, one sentence per stage, the key
figures, and links to everything else (:mod:`steering.demo.stages` writes the files)."""

from __future__ import annotations

from pathlib import Path

from rollouts.multiple_tests import family_sentence
from steering.entanglement import score_marks
from steering.experiment.report import MARKDOWN_COLUMNS, markdown_rows
from steering.vectors import load_vectors
from vla_steer.errors import VlaSteerError
from vla_steer.files import parse_yaml, read_json, read_optional_json, write_text_atomic
from vla_steer.html import esc, html_page

#: The demo's contrast pairs: (concept, task it names, the opposite task).
PAIRS = (
    ("open", "open_drawer", "close_drawer"),
    ("on", "stove_on", "stove_off"),
    ("front", "bowl_front_of_plate", "bowl_behind_plate"),
)


# ----- index.html: what the run found ---------------------------------------------------------------
#: The index page's own rules on top of the shared stylesheet.
INDEX_CSS = """
td.short{white-space:nowrap} figure{max-width:540px} figure img{border:1px solid #eee}
ol.stages li{margin:.45rem 0} .stage{font-weight:600} .files{font-size:.85rem} .files p{margin:.3rem 0}
img.gif{image-rendering:pixelated;width:256px}
"""
#: What index.html shows inline, with a caption each (path under the run directory).
KEY_FIGURES = (
    (
        "clusters/tsne_fast.png",
        "Token space: the value vectors' semantic embeddings (t-SNE), coloured by k-means "
        "cluster; circled: the cluster nearest the 'fast' synonyms (the fast condition "
        "uses the 20 knn neurons of clusters/fast.yaml)",
    ),
    ("value_vectors/action_token_fraction.png", "Value vectors dominated by action tokens, per layer"),
    ("manifests/open.png", "Segmentation: the separating state dimension over each demonstration, open vs close"),
    (
        "entanglement/entanglement_residual.png",
        "Entanglement |cos| between concept directions (residual space), 95 % intervals and nulls",
    ),
    ("entanglement/entanglement_latent.png", "Entanglement in SAE latent space"),
)


def write_index(out: Path, times: dict[str, float] | None = None) -> Path:
    """``out/index.html``: what the demo found. The headline numbers with their intervals (read from
    the run's ``experiment/summary.json``, ``entanglement/scores.json`` and SAE evaluation files),
    one sentence per stage, the key figures inline, and links to every other file."""
    out = Path(out)
    body = [
        _index_header(out),
        _headline_section(out),
        _stage_section(out, times or {}),
        _key_figures(out),
        _file_links(out),
    ]
    return write_text_atomic(out / "index.html", html_page("vla-steer demo: what it found", "".join(body), INDEX_CSS))


def _missing(what: str) -> str:
    return f"<span class='missing'>not available ({esc(what)} is missing: rerun the demo)</span>"


def _index_header(out: Path) -> str:
    spec = read_optional_json(out / "experiment" / "spec.json") or {}
    model = spec.get("model", "?")
    return (
        "<h1>vla-steer demo: what it found</h1>"
        f"<p class='meta'>Model <code>{esc(model)}</code>; every file this page reads is in "
        f"<code>{esc(out)}</code>. The closed-loop report is <a href='experiment/report.html'>"
        "experiment/report.html</a>.</p>"
    )


# headline ------------------------------------------------------------------------------------------
def _headline_section(out: Path) -> str:
    return "<h2>Headline numbers</h2>" + _experiment_table(out) + _entanglement_table(out)


def _experiment_table(out: Path) -> str:
    summary = read_optional_json(out / "experiment" / "summary.json")
    if not summary or not summary.get("conditions"):
        return f"<p>Closed-loop experiment: {_missing('experiment/summary.json')}</p>"
    spec = read_optional_json(out / "experiment" / "spec.json") or {}
    per_point = max(s["episodes"] for s in summary["conditions"].values())
    head = "".join(f"<th>{esc(c)}</th>" for c in MARKDOWN_COLUMNS)
    rows = []
    for row in markdown_rows(summary):
        cells = "".join(
            f"<td class='{'short' if c == 'condition' else 'num short' if i < 3 else 'num'}'>{esc(row[c])}</td>"
            for i, c in enumerate(MARKDOWN_COLUMNS)
        )
        rows.append(f"<tr data-condition='{esc(row['condition'])}'>{cells}</tr>")
    tasks = ", ".join(spec.get("tasks", [])) or "?"
    per_task = max(
        (t["episodes"] for s in summary["conditions"].values() for t in s.get("per_task", {}).values()),
        default=per_point,
    )
    each = f" ({per_task} per task)" if per_task != per_point else ""
    return (
        f"<h3>Closed loop: {esc(tasks)}, {per_point} paired episode{'' if per_point == 1 else 's'} per "
        f"condition{each}, at most {esc(spec.get('max_steps', '?'))} steps</h3>"
        f"<p>{_experiment_sentence(summary)}</p>"
        f"<table id='experiment'><tr>{head}</tr>{''.join(rows)}</table>"
        "<p class='note'>Success: Wilson 95 % interval. Displacement: mean end-effector path per step, "
        "bootstrap 95 % interval. Paired columns (episode i of every condition starts from the same "
        "seed): relative change [bootstrap 95 % interval of the paired difference, relative to the "
        "control mean], paired t-test p, Cohen's d<sub>z</sub>; McNemar: pairs lost and gained against "
        "unsteered, exact p. From <a href='experiment/summary.json'>experiment/summary.json</a>.</p>"
    )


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
        text = (
            f"{comp['condition']} ({rel * 100:+.1f} %)"
            if isinstance(rel, (int, float)) and rel == rel
            else comp["condition"]
        )
        (moved if _significant(d) else unmoved).append(text)
    if moved:
        parts.append(
            "Against unsteered, displacement per step changes significantly (the paired test after "
            f"the family's correction, and the interval, agree) under {', '.join(moved)}."
        )
    if unmoved:
        parts.append(f"No significant change under {', '.join(unmoved)}.")
    for comp in summary.get("comparisons", []):
        if comp.get("baseline_kind") == "matched_random" and "displacement_per_step" in comp:
            d = comp["displacement_per_step"]
            rel = d.get("relative_difference")
            change = f"{rel * 100:+.1f} %" if isinstance(rel, (int, float)) and rel == rel else "n/a"
            parts.append(
                f"{comp['condition']} vs its matched random neurons ({comp['baseline']}): {change}, "
                f"{'significant' if _significant(d) else 'not significant'}."
            )
    crashed = sum(s["errors"] for s in conditions.values())
    if crashed:
        parts.append(f"{crashed} episodes crashed and are counted apart.")
    parts.append(family_sentence(summary.get("family")))
    return esc(" ".join(parts))


def _significant(comparison: dict) -> bool:
    """Significant after the summary's family correction (before it, for summaries without one)."""
    return bool(comparison.get("significant_adjusted", comparison.get("significant")))


#: The entanglement methods the index page shows (all of them are in entanglement/scores.md).
ENTANGLEMENT_TABLE_METHODS = ("residual", "pca", "sae:finetuned", "sae:sparse", "sae:sparse:dec")


def _entanglement_table(out: Path) -> str:
    table = read_optional_json(out / "entanglement" / "scores.json")
    if not table:
        return f"<p>Entanglement: {_missing('entanglement/scores.json')}</p>"
    rows = []
    for s in table["scores"]:
        if s["method"] not in ENTANGLEMENT_TABLE_METHODS:
            continue
        ci = s.get("ci95")
        shuffled = s.get("null_shuffled_labels")
        rows.append(
            "<tr>"
            + "".join(
                f"<td{cls}>{esc(v)}</td>"
                for cls, v in (
                    ("", f"{s['pair'][0]} / {s['pair'][1]}"),
                    ("", s["method"]),
                    (" class=num", f"{s['E']:.3f}"),
                    (
                        " class=num",
                        (f"[{ci[0]:.3f}, {ci[1]:.3f}]" if ci else "n/a")
                        + "".join(f" ({mark})" for mark in score_marks(s) if "null" not in mark),
                    ),
                    (" class=num", f"{s['null_random']['p95']:.3f}"),
                    (
                        " class=num",
                        "n/a"
                        if not shuffled
                        else "uninformative"
                        if shuffled.get("uninformative")
                        else f"{shuffled['p95']:.3f} (p = {shuffled['p_value']:.3f})",
                    ),
                )
            )
            + "</tr>"
        )
    return (
        "<h3>Entanglement: |cos| between concept directions</h3>"
        f"<p>{esc(_entanglement_sentence(table))}</p>"
        "<table id='entanglement'><tr><th>pair</th><th>method</th><th>E</th><th>95 % CI</th>"
        "<th>random-direction null p95</th><th>shuffled-label null p95</th></tr>" + "".join(rows) + "</table>"
        "<p class='note'>Residual mean difference, its first principal component, the fine-tuned SAE's "
        "latent difference (the paper's: dense) and the shipped sparse SAE's (TopK, L0 32) latent difference "
        "and its decoded top feature; every method is in <a href='entanglement/scores.md'>entanglement/scores.md</a> "
        "(from <a href='entanglement/scores.json'>scores.json</a>).</p>"
    )


def _entanglement_sentence(table: dict) -> str:
    scores = table["scores"]
    tested = [s for s in scores if s.get("null_shuffled_labels") and not s["null_shuffled_labels"].get("uninformative")]
    above = [s for s in tested if s["E"] > s["null_shuffled_labels"]["p95"]]
    above_random = [s for s in scores if s["E"] > s["null_random"]["p95"]]
    text = (
        f"{len(above_random)} of {len(scores)} scores exceed the 95th percentile of random directions; "
        f"{len(above)} of the {len(tested)} with an informative shuffled-label null exceed that null"
    )
    if tested and not above:
        text += (
            ", so what these |cos| values measure is the shape of the residual distribution, "
            "not a concept-specific overlap"
        )
    return text + "."


# one sentence per stage ---------------------------------------------------------------------------
def _stage_section(out: Path, times: dict[str, float]) -> str:
    items = []
    for name, links, fn in _STAGE_SENTENCES:
        try:
            sentence = fn(out)
        except (VlaSteerError, OSError, KeyError, ValueError, TypeError, IndexError) as err:
            sentence = _missing(f"{links[0]} ({type(err).__name__})")
        seconds = times.get(name)
        took = f" <span class='meta'>({seconds:.0f} s)</span>" if isinstance(seconds, (int, float)) else ""
        link = " ".join(f"<a href='{esc(target)}'>{esc(target)}</a>" for target in links)
        items.append(f"<li><span class='stage'>{esc(name)}</span>{took}: {sentence} {link}</li>")
    return "<h2>What each stage did</h2><ol class='stages'>" + "".join(items) + "</ol>"


def _demonstrations_sentence(out: Path) -> str:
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
    return esc(
        f"{sum(counts.values())} successful scripted-expert demos ({'-'.join(map(str, per))} per task) of "
        f"the three contrast pairs (open/close the drawer, stove on/off, bowl in front of/behind the "
        f"plate), {size}x{size} images, in LIBERO's HDF5 schema."
    )


def _value_vectors_sentence(out: Path) -> str:
    stats = read_json(out / "value_vectors" / "action_token_fraction.json")
    layers = ", ".join(f"L{r['layer']} {r['fraction']:.2f}" for r in stats["per_layer"])
    return esc(
        f"Every FFN value vector projected onto the vocabulary: {stats['overall_fraction']:.1%} are "
        f"dominated by action tokens (more than {stats['threshold']:.0%} of their top-{stats['top_k']} "
        f"tokens are action bins; per layer {layers})."
    )


def _clusters_sentence(out: Path) -> str:
    parts = []
    for concept in ("fast", "slow", "up"):
        path = out / "clusters" / f"{concept}.yaml"
        data = parse_yaml(path.read_text(), path)
        counts: dict[int, int] = {}
        for n in data["neurons"]:
            counts[n["layer"]] = counts.get(n["layer"], 0) + 1
        per_layer = ", ".join(f"L{layer} {count}" for layer, count in sorted(counts.items()))
        top = data["neurons"][0]
        parts.append(
            f"{concept} {len(data['neurons'])} ({per_layer}; most similar L{top['layer']}N{top['neuron']}: "
            f"{', '.join(top['tokens'][:4])})"
        )
    method = data.get("method", "knn")
    return esc(
        f"Neurons chosen by {method} in token space (cosine of their semantic embeddings to the concept's "
        f"synonyms): {'; '.join(parts)}."
    )


def _activations_sentence(out: Path) -> str:
    import h5py

    rows = {}
    for name in ("base", "vla"):
        with h5py.File(out / "acts" / f"{name}.h5", "r") as f:
            rows[name] = (int(f.attrs["n_rows"]), int(f.attrs["d_model"]), f.attrs.get("layer"))
    return esc(
        f"Residual stream after block {rows['vla'][2]}: {rows['base'][0]:,} rows from the base LM on "
        f"generated text (all positions) and {rows['vla'][0]:,} from the VLA at the instruction tokens of "
        f"the demos' frames, {rows['vla'][1]} wide."
    )


def _saes_sentence(out: Path) -> str:
    base = read_json(out / "saes" / "eval_base_on_vla.json")["metrics"]
    ft = read_json(out / "saes" / "eval_vla_ft_on_vla.json")["metrics"]
    own = read_optional_json(out / "saes" / "base" / "training_metrics.json")
    text = (
        f"On the VLA's instruction residuals the stage-1 SAE (trained on the base LM's text) explains "
        f"{base['explained_variance']:.3f} of the variance at L0 {base['l0']:.1f}; its encoder-only fine-tune "
        f"explains {ft['explained_variance']:.3f} at L0 {ft['l0']:.1f}"
    )
    if own:
        text += f" (the stage-1 SAE on its own training text: {own['metrics']['explained_variance']:.3f})"
    return esc(text + ". In-sample numbers: the fine-tune is scored on the store it was trained on.")


def _segmentation_sentence(out: Path) -> str:
    parts = []
    for concept, _, _ in PAIRS:
        manifest = read_json(out / "manifests" / f"{concept}.json")
        parts.append(f"{concept}: {manifest['dim_name']} ({len(manifest['segments'])} segments)")
    return esc("The state dimension that separates each pair, found without being told: " + "; ".join(parts) + ".")


def _vectors_sentence(out: Path) -> str:
    loaded = [load_vectors(out / "vectors" / f"{concept}.safetensors") for concept, _, _ in PAIRS]
    return esc(
        f"Directions for {', '.join(v.concept for v in loaded)} at layer {loaded[0].layer} by "
        f"{len(loaded[0].methods)} methods: {', '.join(loaded[0].methods)}."
    )


def _entanglement_stage_sentence(out: Path) -> str:
    table = read_json(out / "entanglement" / "scores.json")
    residual = [s for s in table["scores"] if s["method"] == "residual"]
    pairs = "; ".join(f"{s['pair'][0]}/{s['pair'][1]} {s['E']:.3f}" for s in residual)
    methods = sorted({s["method"] for s in table["scores"]})
    return esc(
        f"|cos| between the concepts' directions by {len(methods)} methods, with bootstrap intervals over "
        f"episodes, a random-direction null and a shuffled-label null (residual method: {pairs}); "
        f"{len(table.get('warnings', []))} interval or null warnings, listed in scores.md."
    )


def _experiment_stage_sentence(out: Path) -> str:
    summary = read_json(out / "experiment" / "summary.json")
    points = list(summary["conditions"])
    episodes = sum(s["episodes"] for s in summary["conditions"].values())
    return esc(
        f"{episodes} closed-loop episodes over {len(points)} condition points ({', '.join(points)}), "
        "paired by seed; the table above."
    )


def _report_sentence(out: Path) -> str:
    path = out / "experiment" / "report.html"
    if not path.is_file():
        raise FileNotFoundError(path)
    return esc(
        f"One self-contained HTML file ({path.stat().st_size / 1e6:.1f} MB: tables, figures, "
        "side-by-side GIFs of the same seed)."
    )


_STAGE_SENTENCES = (
    ("collect contrast demos", ("demos/",), _demonstrations_sentence),
    (
        "value vectors + clusters",
        ("value_vectors/top_tokens.txt", "clusters/"),
        lambda out: _value_vectors_sentence(out) + " " + _clusters_sentence(out),
    ),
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
    figures = [
        f"<figure><a href='{esc(rel)}'><img src='{esc(rel)}' alt='{esc(caption)}'></a>"
        f"<figcaption>{esc(caption)}</figcaption></figure>"
        for rel, caption in KEY_FIGURES
        if (out / rel).is_file()
    ]
    gifs = _gif_pair(out)
    if not figures and not gifs:
        return ""
    pair = (
        "<h3>The same episode, unsteered and steered</h3><div class='grid'>" + "".join(gifs) + "</div>" if gifs else ""
    )
    return "<h2>Key figures</h2><div class='grid'>" + "".join(figures) + "</div>" + pair


def _gif_pair(out: Path) -> list[str]:
    """The first unsteered GIF and the same episode under the first neurons condition."""
    gifs = out / "experiment" / "gifs"
    first = sorted(gifs.glob("unsteered/*.gif"))[:1]
    if not first:
        return []
    summary = read_optional_json(out / "experiment" / "summary.json") or {"conditions": {}}
    steered = [p for p, s in summary["conditions"].items() if s.get("type") == "neurons"][:1]
    safe = [p.replace("/", "_").replace("@", "_").replace(",", "_").replace("=", "") for p in steered]
    out_list = []
    for folder, label in (("unsteered", "unsteered"), *((f, p) for f, p in zip(safe, steered))):
        path = gifs / folder / first[0].name
        if path.is_file():
            rel = path.relative_to(out).as_posix()
            out_list.append(
                f"<figure><img class='gif' src='{esc(rel)}' alt='{esc(label)}'>"
                f"<figcaption>{esc(label)}, {esc(first[0].stem)} (same seed)</figcaption></figure>"
            )
    return out_list


def _file_links(out: Path) -> str:
    groups = []
    for title, pattern in (
        ("Experiment", "experiment/*.*"),
        ("Value vectors", "value_vectors/*"),
        ("Clusters", "clusters/*"),
        ("Activations", "acts/*.h5"),
        ("SAEs", "saes/*"),
        ("Segmentation", "manifests/*"),
        ("Vectors", "vectors/*"),
        ("Entanglement", "entanglement/*"),
        ("Demos", "demos/*.hdf5"),
    ):
        items = [
            f"<a href='{esc(p.relative_to(out).as_posix())}'>{esc(p.relative_to(out).as_posix())}</a>"
            for p in sorted(out.glob(pattern))
            if not p.name.startswith(".")
        ]
        if items:
            groups.append(f"<p><b>{title}</b>: {', '.join(items)}</p>")
    return "<h2>Every file</h2><div class='files'>" + "".join(groups) + "</div>"
