"""Token-space concept clusters: FFN neurons whose value vectors speak of a concept.

Semantic embedding of a neuron (the paper, after Häon et al.): the softmax(top-k logits)-weighted
mean of the input embeddings of its value vector's top-k tokens (k = 5 by default). A concept's
embedding is the input embedding of its word, or the mean over several synonyms. Selection:

``knn``     Häon et al.: the ``size`` neurons most cosine-similar to the concept.
``kmeans``  k-means (scikit-learn) over the L2-normalised semantic embeddings, ``n_clusters``
            clusters (10 by default; the paper used 40 for pi0.5); the cluster whose centroid is
            most cosine-similar to the concept; optionally only its ``size`` most similar members.
``random``  ``size`` uniformly drawn neurons of the chosen layers, or, given ``like=`` another
            cluster, as many per layer as it has (never its own neurons): the control every
            steering claim is judged against. Seeded.

Layer ranges: ``full`` (or ``all``), ``early`` (the first half, ``layer < n_layers // 2``),
``late`` (the rest), or explicit (``"3"``, ``"0-3,7"``, or a list of ints).

Clusters are saved as YAML (concept, method, parameters, seed, model, and per neuron
``flat_index``, ``layer``, ``neuron``, ``cosine``, ``tokens``); :func:`load_cluster` also reads
Häon et al.'s ``dictionaries.yaml`` style (named maps from flat index to a comment).
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from interp.protocol import VLAAdapter
from interp.value_vectors import (
    TopTokens,
    model_summary,
    project_value_vectors,
    token_strings,
)
from vla_steer.errors import ModelError, VlaSteerError
from vla_steer.files import parse_yaml, provenance, read_text_file, save_figure, write_text_atomic

METHODS: tuple[str, ...] = ("kmeans", "knn", "random")
DEFAULT_EMBED_TOP_K = 5
DEFAULT_N_CLUSTERS = 10
#: Above this many neurons k-means runs as MiniBatchKMeans (full k-means on 350k x 4096 is hours).
MINIBATCH_ABOVE = 20000
CLUSTER_FORMAT = "vla-steer-clusters/1"
WORD_PREFIXES = ("", "▁", "Ġ")  # plain, SentencePiece, byte-level BPE word starts


class ConceptError(VlaSteerError):
    """A concept word the vocabulary does not hold as one token."""


class ClusterFileError(VlaSteerError):
    """A clusters file that is missing, malformed or made for another model."""


# ---- layers -------------------------------------------------------------------------------
def layer_range(spec: str | Sequence[int], n_layers: int) -> list[int]:
    """``full`` / ``all``, ``early``, ``late``, ``"0-3,7"`` or a list of layers -> sorted layers."""
    if not isinstance(spec, str):
        layers = sorted({int(layer) for layer in spec})
    elif spec in ("full", "all"):
        layers = list(range(n_layers))
    elif spec == "early":
        layers = list(range(max(1, n_layers // 2)))
    elif spec == "late":
        layers = list(range(n_layers // 2, n_layers))
    else:
        layers = _parse_layer_list(spec)
    bad = [layer for layer in layers if not 0 <= layer < n_layers]
    if bad or not layers:
        raise ModelError(
            f"layers {spec!r}: layer {bad[0] if bad else '(none)'} out of range; "
            f"the model has layers 0..{n_layers - 1} (or use full, early, late)"
        )
    return layers


def _parse_layer_list(spec: str) -> list[int]:
    layers: set[int] = set()
    for part in filter(None, (p.strip() for p in spec.split(","))):
        match = re.fullmatch(r"(-?\d+)(?:\s*-\s*(-?\d+))?", part)
        if match is None:
            raise ModelError(f"layers {spec!r}: cannot read {part!r}; expected full, early, late or e.g. '0-3,7'")
        low, high = int(match[1]), int(match[2] if match[2] is not None else match[1])
        layers.update(range(low, high + 1))
    return sorted(layers)


# ---- embeddings ---------------------------------------------------------------------------
@torch.no_grad()
def semantic_embeddings(
    top: TopTokens, input_embedding: torch.Tensor, k: int | None = None, batch_rows: int = 8192
) -> torch.Tensor:
    """``[N, d_model]`` float32: per neuron, softmax(top-k logits) weights over its top-k tokens' embeddings."""
    k = min(k or top.top_k, top.top_k)
    embedding = input_embedding.detach().float().cpu()
    out = torch.empty((len(top), embedding.shape[1]), dtype=torch.float32)
    for start in range(0, len(top), batch_rows):
        ids = torch.from_numpy(top.token_ids[start : start + batch_rows, :k])
        weights = torch.softmax(torch.from_numpy(top.logits[start : start + batch_rows, :k]).float(), dim=1)
        out[start : start + batch_rows] = torch.einsum("nk,nkd->nd", weights, embedding[ids])
    return out


def _vocab_words(tokenizer: Any) -> dict[str, int]:
    return dict(tokenizer.get_vocab())


def concept_token_id(adapter: VLAAdapter, word: str) -> int:
    """The id of ``word`` as one token (as is, lower-cased, or with a word-start prefix)."""
    vocab = _vocab_words(adapter._require_tokenizer())
    for candidate in dict.fromkeys((word, word.lower())):
        for prefix in WORD_PREFIXES:
            if prefix + candidate in vocab:
                return int(vocab[prefix + candidate])
    plain = {token.lstrip("".join(WORD_PREFIXES)) for token in vocab}
    near = difflib.get_close_matches(word, sorted(plain), n=6, cutoff=0.6)
    hint = f"nearest tokens: {', '.join(near)}" if near else "no token is close to it"
    raise ConceptError(f"concept word {word!r} is not a single token of the model's vocabulary; {hint}")


def concept_words(concept: str | Sequence[str]) -> list[str]:
    """``"fast"`` / ``"fast,quick"`` / ``["fast", "quick"]`` -> the words."""
    words = concept.split(",") if isinstance(concept, str) else list(concept)
    words = [w.strip() for w in words if w.strip()]
    if not words:
        raise ConceptError(f"concept {concept!r} names no word; give a word or comma-separated synonyms")
    return words


def concept_embedding(adapter: VLAAdapter, concept: str | Sequence[str]) -> torch.Tensor:
    """``[d_model]``: the mean input embedding of the concept's words."""
    ids = [concept_token_id(adapter, word) for word in concept_words(concept)]
    return adapter.input_embedding().detach().float().cpu()[ids].mean(dim=0)


def cosine_to(embeddings: torch.Tensor, vector: torch.Tensor) -> np.ndarray:
    """Cosine similarity of each row with ``vector`` (0 for zero rows)."""
    sims = torch.nn.functional.cosine_similarity(embeddings, vector[None].to(embeddings.dtype), dim=1, eps=1e-12)
    return sims.numpy().astype(np.float64)


# ---- selection ----------------------------------------------------------------------------
def top_rows(cosines: np.ndarray, size: int, among: np.ndarray | None = None) -> np.ndarray:
    """Rows of the ``size`` highest cosines (among ``among``), best first; stable on ties."""
    among = np.arange(len(cosines)) if among is None else among
    order = np.argsort(-cosines[among], kind="stable")
    return among[order[:size]]


def kmeans_labels(embeddings: torch.Tensor, n_clusters: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """k-means over L2-normalised embeddings: ``(labels [N], unit centroids [n_clusters, d])``."""
    from sklearn.cluster import KMeans, MiniBatchKMeans

    n = embeddings.shape[0]
    if not 1 <= n_clusters <= n:
        raise VlaSteerError(f"n_clusters must lie in 1..{n} (the neurons in range); got {n_clusters}")
    unit = torch.nn.functional.normalize(embeddings, dim=1, eps=1e-12).numpy().astype(np.float64)
    if n > MINIBATCH_ABOVE:
        model = MiniBatchKMeans(n_clusters, random_state=seed, n_init=3, batch_size=4096)
    else:
        model = KMeans(n_clusters, random_state=seed, n_init=4)
    labels = model.fit_predict(unit)
    centroids = model.cluster_centers_ / np.maximum(
        np.linalg.norm(model.cluster_centers_, axis=1, keepdims=True), 1e-12
    )
    return labels.astype(np.int64), centroids


def random_neurons(
    layers: Sequence[int],
    d_ffn: int,
    size: int,
    seed: int,
    like: Mapping[int, int] | None = None,
    exclude: set[int] = frozenset(),
) -> list[int]:
    """Flat indices of random neurons: ``like`` (layer -> count) per layer, else ``size`` over ``layers``."""
    rng = np.random.default_rng(seed)
    if like is not None:
        picked = []
        for layer, count in sorted(like.items()):
            pool = np.array([f for f in range(layer * d_ffn, (layer + 1) * d_ffn) if f not in exclude])
            if count > len(pool):
                raise VlaSteerError(f"layer {layer}: cannot draw {count} random neurons from {len(pool)}")
            picked += rng.choice(pool, size=count, replace=False).tolist()
        return sorted(int(f) for f in picked)
    pool = np.array([f for layer in layers for f in range(layer * d_ffn, (layer + 1) * d_ffn) if f not in exclude])
    if not 1 <= size <= len(pool):
        raise VlaSteerError(f"random cluster size must lie in 1..{len(pool)} (neurons in range); got {size}")
    return sorted(int(f) for f in rng.choice(pool, size=size, replace=False))


# ---- clusters -----------------------------------------------------------------------------
@dataclass
class ClusterNeuron:
    flat_index: int
    layer: int
    neuron: int
    cosine: float | None = None
    tokens: list[str] = field(default_factory=list)


@dataclass
class NeuronCluster:
    """A set of FFN neurons chosen for a concept, with how and from which model."""

    concept: str | None
    method: str
    neurons: list[ClusterNeuron]
    model: dict[str, Any]
    parameters: dict[str, Any] = field(default_factory=dict)
    seed: int | None = None
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def size(self) -> int:
        return len(self.neurons)

    @property
    def flat_indices(self) -> list[int]:
        return [n.flat_index for n in self.neurons]

    def by_layer(self) -> dict[int, list[int]]:
        """layer -> neuron ids (what :func:`interp.hooks.override_neurons` takes)."""
        out: dict[int, list[int]] = {}
        for n in self.neurons:
            out.setdefault(n.layer, []).append(n.neuron)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": CLUSTER_FORMAT,
            "concept": self.concept,
            "method": self.method,
            "parameters": self.parameters,
            "seed": self.seed,
            "model": self.model,
            "size": self.size,
            "neurons": [asdict(n) for n in self.neurons],
            "provenance": self.provenance,
        }


@dataclass
class ConceptSearch:
    """A cluster and what it was chosen from (for figures): rows index ``top`` / ``embeddings``."""

    cluster: NeuronCluster
    top: TopTokens
    embeddings: torch.Tensor
    cosines: np.ndarray
    selected_rows: np.ndarray
    labels: np.ndarray | None = None
    concept_label: int | None = None


def _neurons(rows: np.ndarray, top: TopTokens, cosines: np.ndarray, strings: Mapping[int, str]) -> list[ClusterNeuron]:
    return [
        ClusterNeuron(
            int(top.flat_index[r]),
            int(top.layer[r]),
            int(top.neuron[r]),
            round(float(cosines[r]), 6),
            [strings[int(i)] for i in top.token_ids[r]],
        )
        for r in rows
    ]


def _unit(vector: np.ndarray) -> np.ndarray:
    return vector / max(float(np.linalg.norm(vector)), 1e-12)


def _layer_counts(cluster: NeuronCluster) -> dict[int, int]:
    return {layer: len(ids) for layer, ids in cluster.by_layer().items()}


def find_cluster(
    adapter: VLAAdapter,
    concept: str | Sequence[str] | None,
    method: str = "knn",
    size: int | None = 10,
    layers: str | Sequence[int] = "full",
    seed: int = 0,
    top_k: int = DEFAULT_EMBED_TOP_K,
    n_clusters: int = DEFAULT_N_CLUSTERS,
    final_norm: bool = False,
    like: NeuronCluster | None = None,
    top: TopTokens | None = None,
    source: str | Path | None = None,
    group: str | None = None,
    progress: Callable[[str], object] | None = None,
) -> ConceptSearch:
    """Choose a concept's neurons by ``method`` (see the module docstring). ``top``: a projection
    to reuse (e.g. :func:`interp.value_vectors.read_top_tokens`); otherwise one is computed.
    ``progress(stage)`` is called as each stage starts (the CLI shows it)."""
    stage = progress or (lambda _stage: None)
    if method not in METHODS:
        raise VlaSteerError(f"unknown method {method!r}; expected one of: {', '.join(METHODS)}")
    if method != "random" and concept is None:
        raise ConceptError(f"method {method!r} needs a concept word")
    concept_vec = concept_embedding(adapter, concept) if concept is not None else None  # fail before projecting
    spec = adapter.group(group)
    like = like if method == "random" else None
    if like is not None:
        check_cluster_model(like, adapter, "the --like cluster", group)
    chosen_layers = sorted(like.by_layer()) if like is not None else layer_range(layers, spec.n_layers)
    if top is not None and top.d_ffn != spec.d_ffn:
        raise VlaSteerError(f"the given top tokens were projected for d_ffn {top.d_ffn}; this model has {spec.d_ffn}")
    if top is None:
        stage(f"projecting the value vectors of {len(chosen_layers)} layers onto the vocabulary")
        top = project_value_vectors(adapter, top_k, final_norm, chosen_layers, group)
    top = top.subset(np.isin(top.layer, chosen_layers))
    stage(f"semantic embeddings of {len(top)} neurons")
    embeddings = semantic_embeddings(top, adapter.input_embedding(), top_k)
    cosines = cosine_to(embeddings, concept_vec) if concept_vec is not None else np.full(len(top), np.nan)
    stage(f"{method} selection" + (f" ({n_clusters} clusters)" if method == "kmeans" else ""))
    rows, labels, label = _select_rows(method, embeddings, cosines, concept_vec, top, size, seed, n_clusters, like)
    parameters = {
        "size": size,
        "layers": layers if isinstance(layers, str) else list(layers),
        "layer_list": chosen_layers,
        "top_k": top_k,
        "final_norm": final_norm,
        "concept_words": concept_words(concept) if concept is not None else [],
        **({"n_clusters": n_clusters, "concept_cluster": label} if method == "kmeans" else {}),
        **({"like": like.concept or like.method} if like is not None else {}),
    }
    cluster = NeuronCluster(
        concept=",".join(concept_words(concept)) if concept is not None else None,
        method=method,
        neurons=_neurons(rows, top, cosines, token_strings(adapter, top.token_ids[rows])),
        model=model_summary(adapter, source, group),
        parameters=parameters,
        seed=seed,
        provenance=provenance(config={"method": method, **parameters}, seed=seed),
    )
    return ConceptSearch(cluster, top, embeddings, cosines, rows, labels, label)


def _select_rows(
    method: str,
    embeddings: torch.Tensor,
    cosines: np.ndarray,
    concept_vec: torch.Tensor | None,
    top: TopTokens,
    size: int | None,
    seed: int,
    n_clusters: int,
    like: NeuronCluster | None,
) -> tuple[np.ndarray, np.ndarray | None, int | None]:
    """Rows chosen by ``method``, plus k-means labels and the concept's cluster where it ran."""
    if method == "knn":
        if size is None or not 1 <= size <= len(top):
            raise VlaSteerError(f"knn needs a size in 1..{len(top)} (neurons in range); got {size}")
        return top_rows(cosines, size), None, None
    if method == "kmeans":
        labels, centroids = kmeans_labels(embeddings, n_clusters, seed)
        chosen = int(np.argmax(centroids @ _unit(concept_vec.numpy().astype(np.float64))))
        members = np.flatnonzero(labels == chosen)
        return top_rows(cosines, min(size or len(members), len(members)), members), labels, chosen
    counts = _layer_counts(like) if like is not None else None
    exclude = set(like.flat_indices) if like is not None else set()
    flats = random_neurons(sorted(set(top.layer.tolist())), top.d_ffn, size or 0, seed, counts, exclude)
    row_of = {int(f): r for r, f in enumerate(top.flat_index)}
    return np.array([row_of[f] for f in flats], dtype=np.int64), None, None


def random_like(cluster: NeuronCluster, seed: int, d_ffn: int | None = None) -> NeuronCluster:
    """A random control for ``cluster``: as many neurons per layer, none of its own, seeded (no projection)."""
    d_ffn = int(d_ffn or cluster.model["d_ffn"])
    flats = random_neurons([], d_ffn, cluster.size, seed, _layer_counts(cluster), set(cluster.flat_indices))
    neurons = [ClusterNeuron(f, *divmod(f, d_ffn)) for f in flats]
    return NeuronCluster(
        None,
        "random",
        neurons,
        dict(cluster.model),
        {"size": cluster.size, "like": cluster.concept or cluster.method},
        seed,
        provenance(config={"method": "random", "like": cluster.concept}, seed=seed),
    )


# ---- files --------------------------------------------------------------------------------
def save_cluster(cluster: NeuronCluster, path: Path | str) -> Path:
    """Write the cluster as YAML, atomically."""
    import yaml

    path = Path(path)
    return write_text_atomic(
        path, yaml.safe_dump(_plain(cluster.to_dict()), sort_keys=False, allow_unicode=True, width=120)
    )


def _plain(value: Any) -> Any:
    """numpy scalars and tuples -> YAML-safe Python values."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def _read_yaml(path: Path) -> Any:
    text = read_text_file(
        path, ClusterFileError, "expected a clusters YAML file", missing=f"clusters file not found: {path}"
    )
    return parse_yaml(text, path, ClusterFileError)


def check_cluster_file(path: Path | str) -> None:
    """Refuse (ClusterFileError naming the file) what :func:`load_cluster` would refuse without the
    model, before one loads: our format whole, or every dictionary of a Häon-style file (which one
    is used is the caller's choice; placing its neurons needs the model's d_ffn, checking them not)."""
    path = Path(path)
    data = _read_yaml(path)
    if isinstance(data, Mapping) and "neurons" in data:
        _from_ours(data, path)
    elif isinstance(data, Mapping) and data and not all(isinstance(key, int) for key in data):
        for name, entries in data.items():
            if entries:
                _haon_flat_indices(data, path, str(name))
    else:
        _haon_flat_indices(data, path, None)


def load_cluster(
    path: Path | str, adapter: VLAAdapter | None = None, name: str | None = None, group: str | None = None
) -> NeuronCluster:
    """A cluster from our YAML or from a Häon-style ``dictionaries.yaml`` (``name`` picks one of its
    dictionaries; the model's ``d_ffn`` comes from ``adapter``). With ``adapter``, the file must
    match its n_layers and d_ffn."""
    path = Path(path)
    data = _read_yaml(path)
    if isinstance(data, Mapping) and "neurons" in data:
        cluster = _from_ours(data, path)
    else:
        if adapter is None:
            raise ClusterFileError(f"{path} is a Häon-style dictionary file: loading it needs the model (for d_ffn)")
        cluster = _from_haon(data, path, name, adapter, group)
    if adapter is not None:
        check_cluster_model(cluster, adapter, path, group)
    return cluster


def _from_ours(data: Mapping[str, Any], path: Path) -> NeuronCluster:
    missing = [key for key in ("method", "model", "neurons") if key not in data]
    if missing:
        raise ClusterFileError(f"{path}: missing key(s) {', '.join(missing)}")
    model = data["model"]
    if not isinstance(model, Mapping) or not {"n_layers", "d_ffn"} <= set(model):
        raise ClusterFileError(f"{path}: key 'model' must give n_layers and d_ffn; got {model!r:.80}")
    neurons = []
    for i, entry in enumerate(data["neurons"] or []):
        try:
            neuron = ClusterNeuron(
                int(entry["flat_index"]),
                int(entry["layer"]),
                int(entry["neuron"]),
                None if entry.get("cosine") is None else float(entry["cosine"]),
                [str(t) for t in entry.get("tokens") or []],
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ClusterFileError(f"{path}: neurons[{i}] needs integer flat_index, layer, neuron; {err!r}") from err
        if neuron.flat_index != neuron.layer * int(model["d_ffn"]) + neuron.neuron:
            raise ClusterFileError(
                f"{path}: neurons[{i}] flat_index {neuron.flat_index} != layer {neuron.layer} "
                f"* d_ffn {model['d_ffn']} + neuron {neuron.neuron}"
            )
        neurons.append(neuron)
    return NeuronCluster(
        data.get("concept"),
        str(data["method"]),
        neurons,
        dict(model),
        dict(data.get("parameters") or {}),
        data.get("seed"),
        dict(data.get("provenance") or {}),
    )


def _haon_entries(data: Any, path: Path, name: str | None) -> tuple[str | None, Mapping[Any, Any]]:
    """The chosen ``{flat_index: comment}`` map: the file itself, or one named dictionary in it."""
    if not isinstance(data, Mapping) or not data:
        raise ClusterFileError(f"{path}: expected a mapping (our clusters format or Häon-style dictionaries)")
    if all(isinstance(k, int) for k in data):
        return name, data
    named = {str(k): v or {} for k, v in data.items()}
    if name is None:
        non_empty = [k for k, v in named.items() if v]
        if len(non_empty) != 1:
            raise ClusterFileError(f"{path} holds dictionaries {', '.join(named)}: pass the name of one")
        name = non_empty[0]
    if name not in named:
        raise ClusterFileError(f"{path}: no dictionary {name!r}; it has {', '.join(named)}")
    if not isinstance(named[name], Mapping):
        raise ClusterFileError(f"{path}: dictionary {name!r} must map flat indices to comments")
    return name, named[name]


def _haon_flat_indices(data: Any, path: Path, name: str | None) -> tuple[str | None, dict[int, Any]]:
    """The chosen dictionary's name and ``{flat_index: comment}``, every key checked an integer."""
    name, entries = _haon_entries(data, path, name)
    flat = {}
    for key, comment in entries.items():
        try:
            flat[int(key)] = comment
        except (TypeError, ValueError) as err:
            raise ClusterFileError(f"{path}: dictionary {name!r} key {key!r} is not a flat neuron index") from err
    return name, flat


def _from_haon(data: Any, path: Path, name: str | None, adapter: VLAAdapter, group: str | None) -> NeuronCluster:
    name, entries = _haon_flat_indices(data, path, name)
    spec = adapter.group(group)
    neurons = []
    for flat, comment in entries.items():
        tokens = [str(t) for t in comment] if isinstance(comment, (list, tuple)) else [str(comment)]
        neurons.append(ClusterNeuron(flat, *divmod(flat, spec.d_ffn), None, tokens))
    model = {"source": f"Häon-style dictionary {path}", "n_layers": spec.n_layers, "d_ffn": spec.d_ffn}
    return NeuronCluster(name, "dictionary", neurons, model, {"dictionary": name, "file": str(path)})


def check_cluster_model(
    cluster: NeuronCluster, adapter: VLAAdapter, path: Path | str | None = None, group: str | None = None
) -> None:
    """ClusterFileError when the cluster was made for a model of another shape."""
    spec, where = adapter.group(group), f"{path}" if path is not None else "cluster"
    made = (int(cluster.model["n_layers"]), int(cluster.model["d_ffn"]))
    if made != (spec.n_layers, spec.d_ffn):
        raise ClusterFileError(
            f"{where} was made for a model with n_layers {made[0]}, d_ffn {made[1]}; this model "
            f"has n_layers {spec.n_layers}, d_ffn {spec.d_ffn}"
        )
    limit = spec.n_layers * spec.d_ffn
    bad = [n.flat_index for n in cluster.neurons if not 0 <= n.flat_index < limit]
    if bad:
        raise ClusterFileError(
            f"{where}: flat index {bad[0]} is out of range for a model with {spec.n_layers} "
            f"layers x {spec.d_ffn} neurons (0..{limit - 1}): was it made for another model?"
        )


def cluster_summary(cluster: NeuronCluster, tokens: int = 5) -> str:
    """One line per neuron: layer, neuron, cosine, first tokens."""
    head = f"{cluster.concept or '-'} ({cluster.method}, {cluster.size} neurons)"
    lines = [head]
    for n in cluster.neurons:
        cos = f"{n.cosine:+.3f}" if n.cosine is not None and not math.isnan(n.cosine) else "  -   "
        lines.append(f"  L{n.layer:<3d} N{n.neuron:<6d} cos {cos}  {' | '.join(n.tokens[:tokens])}")
    return "\n".join(lines)


# ---- figure -------------------------------------------------------------------------------
def plot_tsne(
    search: ConceptSearch,
    path: Path | str,
    seed: int = 0,
    n_clusters: int = DEFAULT_N_CLUSTERS,
    max_points: int = 2000,
    max_iter: int = 1000,
    progress: Callable[[str], object] | None = None,
) -> Path:
    """t-SNE of the semantic embeddings coloured by k-means cluster, chosen neurons marked (the
    paper's Figure 2). At most ``max_points`` neurons are drawn (the chosen ones always).
    ``progress(stage)`` is called as each stage starts."""

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits

    stage = progress or (lambda _stage: None)
    labels = search.labels
    if labels is None:
        stage(f"k-means colours ({min(n_clusters, len(search.top))} clusters of {len(search.top)} neurons)")
        labels, _ = kmeans_labels(search.embeddings, min(n_clusters, len(search.top)), seed)
    rows = _figure_rows(len(search.top), search.selected_rows, max_points, seed)
    stage(f"t-SNE of {len(rows)} neurons ({max_iter} iterations)")
    unit = torch.nn.functional.normalize(search.embeddings[rows], dim=1, eps=1e-12).numpy()
    perplexity = float(min(30.0, max(2.0, (len(rows) - 1) / 3)))
    # One OpenMP thread: at <= a few thousand points Barnes-Hut's per-iteration work is smaller than
    # OpenMP's synchronisation, so on a busy machine extra threads make it slower, not faster.
    with threadpool_limits(limits=1, user_api="openmp"):
        xy = TSNE(2, perplexity=perplexity, init="pca", random_state=seed, max_iter=max_iter).fit_transform(unit)
    chosen = np.isin(rows, search.selected_rows)
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.scatter(xy[:, 0], xy[:, 1], c=labels[rows], cmap="tab20", s=8, alpha=0.7, linewidths=0)
    ax.scatter(
        xy[chosen, 0],
        xy[chosen, 1],
        facecolors="none",
        edgecolors="black",
        s=40,
        linewidths=1.0,
        label=f"{search.cluster.concept or 'random'} ({search.cluster.method}, {int(chosen.sum())} neurons)",
    )
    # Two lines: as one line the title is wider than the figure and was cut off at both ends.
    ax.set_title(f"semantic embeddings of FFN value vectors\n({len(rows)} neurons, k-means colours)", fontsize=10)
    ax.set(xticks=[], yticks=[])
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def _figure_rows(n: int, selected: np.ndarray, max_points: int, seed: int) -> np.ndarray:
    if n <= max_points:
        return np.arange(n)
    rest = np.setdiff1d(np.arange(n), selected)
    drawn = np.random.default_rng(seed).choice(rest, size=max(0, max_points - len(selected)), replace=False)
    return np.sort(np.concatenate([selected, drawn]))
