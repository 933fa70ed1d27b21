"""Steering vectors from contrastive segments, by several methods, kept with their samples.

The frames inside each segment of a manifest (`steering.contrastive`) are run through the model;
the residual stream after block L is captured at the chosen positions (instruction tokens by
default) and averaged per frame, then per episode. With A the concept's task and B its opposite:

  residual        mu_A - mu_B of the episode means (contrastive activation addition)
  pca             the top principal component of the pooled episode means, signed toward A
  sae:<name>      per SAE: the latent difference mu_A(z) - mu_B(z) (latent space, d_sae wide) and
  sae:<name>:dec  the decoder row of the feature with the largest |delta z| (residual space)
  sae:<name>:dec_top<k>  the signed decoder rows of its k largest-|delta z| features, summed
                  (:func:`add_top_k_decoded`, `site-vectors --sae-top-k K`)
  cluster         the sum of a token-space cluster's value vectors: what its override injects

Per-episode samples are saved with every sampled method, so `steering.entanglement` can bootstrap
episodes and shuffle labels. Files are safetensors with JSON metadata.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from interp.activations.frames import demo_frames
from interp.denoising import denoise_frame, is_action_expert
from interp.hooks import Site, capture
from rollouts.datasets import open_demos
from rollouts.tasks import instruction_for
from steering.directions import (
    Contrast,
    decoded_top_feature,
    first_principal_component,
    mean_difference,
)
from vla_steer.errors import VlaSteerError
from vla_steer.files import atomic_path, read_json_object

FORMAT = "vla-steer-vectors/1"


class VectorsError(VlaSteerError):
    """A manifest, vectors file or method that cannot be used as asked."""


@dataclass
class MethodVectors:
    """One method's direction and, where it has them, the per-episode samples it came from."""

    direction: np.ndarray
    space: str  # "residual" or "latent"
    samples_a: np.ndarray | None = None  # [n_a, width]
    samples_b: np.ndarray | None = None
    w_dec: np.ndarray | None = None  # decoded SAE feature: the decoder, to recompute it
    top_k: int = 1  # decoded SAE features: how many top-|delta z| decoder rows are added

    def contrast(self, concept: str, method: str) -> Contrast:
        if self.samples_a is None:
            return Contrast(
                concept, np.zeros((1, len(self.direction))), np.zeros((1, len(self.direction))), fixed=self.direction
            )
        fn = {"pca": first_principal_component}.get(method, mean_difference)
        if self.w_dec is not None:
            fn = decoded_top_feature(self.w_dec, self.top_k)
        return Contrast(concept, self.samples_a, self.samples_b, direction_fn=fn)


@dataclass
class ConceptVectors:
    concept: str
    layer: int
    methods: dict[str, MethodVectors] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)


# ----- frames of the segments --------------------------------------------------------------------
def segment_frames(manifest: Mapping[str, Any], stride: int = 1) -> dict[str, list[list[tuple[str, dict]]]]:
    """{task label: [episode: [(instruction, observation) per frame]]} for the manifest's segments."""
    out: dict[str, list[list[tuple[str, dict]]]] = {}
    by_file: dict[str, list[dict]] = {}
    for seg in manifest["segments"]:
        by_file.setdefault(seg["file"], []).append(seg)
    for file, segments in by_file.items():
        if not Path(file).exists():
            raise VectorsError(f"manifest segment file not found: {file}")
        with open_demos(file) as demos:
            for seg in segments:
                steps = demos.demo(seg["demo"]).observations(slice(seg["start"], seg["end"] + 1, stride))
                out.setdefault(seg["label"], []).append([(seg["instruction"], obs) for obs in steps])
    return out


def episode_residuals(
    adapter,
    episodes: list[list[tuple[str, dict]]],
    layer: int,
    positions: str = "instruction",
    sae_list: Sequence = (),
    progress: Callable[[], object] | None = None,
    phase: str = "prefill",
    expert: str | None = None,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Per-episode mean residual [n_episodes, d] and, per SAE, per-episode mean latents [n, d_sae].
    ``phase="prefill"``: one forward of each frame's prompt; ``"every_step"``: the frame's whole
    decode (``adapter.act``), so ``action`` positions (the fed-back action tokens) are seen too.
    ``expert``: a flow policy's action expert (see :func:`denoising_expert`): the residual of each
    frame's chunk, every denoising step and chunk position, from the same flow noise on both sides
    of a contrast (frame k of episode e draws the noise of plan k of a rollout seeded e).
    ``progress()`` is called after each frame."""
    import torch

    denoising = denoising_expert(adapter, expert)
    site = Site("resid", layer, expert)
    if denoising:
        positions, phase = "all", "every_step"
    means, latents = [], [[] for _ in sae_list]
    with torch.no_grad(), capture(adapter, [site], positions=positions, phase=phase) as cap:
        for e, frames in enumerate(episodes):
            per_frame, per_frame_z = [], [[] for _ in sae_list]
            for k, (instruction, observation) in enumerate(frames):
                cap.clear()
                if denoising:
                    # frame k draws the noise of plan k of a rollout seeded e
                    denoise_frame(adapter, instruction, observation, e, k * max(int(adapter.n_action_steps), 1))
                elif phase == "prefill":
                    adapter.forward(adapter.build_inputs(instruction, observation))
                else:
                    adapter.act(observation, instruction)
                if not cap.records:
                    raise VectorsError(
                        f"positions {positions!r} select nothing in phase {phase!r} (action "
                        "positions exist only in decode steps: use phase every_step)"
                    )
                resid = cap.stack(site).float()  # [positions, d]
                per_frame.append(resid.mean(0))
                for i, sae in enumerate(sae_list):
                    per_frame_z[i].append(sae.encode(resid).float().mean(0))
                if progress is not None:
                    progress()
            means.append(torch.stack(per_frame).mean(0).numpy())
            for i in range(len(sae_list)):
                latents[i].append(torch.stack(per_frame_z[i]).mean(0).numpy())
    return np.array(means), [np.array(z) for z in latents]


def denoising_expert(adapter, expert: str | None) -> bool:
    """Whether ``expert`` names ``adapter``'s action expert (its residual exists only while a chunk
    is denoised); VectorsError naming the expert when the adapter has no such layer group."""
    if expert is not None:
        expert_stack(adapter, expert)
    return is_action_expert(adapter, expert)


def expert_stack(adapter, expert: str) -> Any:
    """The layer group ``expert`` of ``adapter`` (its ``n_layers``, ``d_model``); VectorsError listing
    the adapter's groups when it has no such group."""
    groups = list(getattr(adapter, "layer_groups", {}) or {})
    if expert not in groups:
        raise VectorsError(f"expert {expert!r}: {adapter.name} has layer groups {', '.join(groups) or 'none'}")
    return adapter.group(expert)


def cluster_direction(adapter, cluster) -> np.ndarray:
    """Sum of the cluster's value vectors (rows of down_proj.weight.T): the residual-space
    direction its neurons write when they fire."""
    total = None
    d_ffn = adapter.d_ffn
    for flat in cluster.flat_indices:
        layer, neuron = divmod(int(flat), d_ffn)
        row = adapter.value_vector_matrix(layer)[neuron].detach().float().numpy()
        total = row if total is None else total + row
    return total


def compute_vectors(
    adapter,
    manifest: Mapping[str, Any],
    concept: str,
    layer: int,
    *,
    positive: str = "a",
    saes: Mapping[str, Any] | None = None,
    cluster=None,
    positions: str = "instruction",
    stride: int = 1,
    progress: Callable[[int, int], object] | None = None,
    phase: str = "prefill",
    expert: str | None = None,
) -> ConceptVectors:
    """Every method's direction for `concept` (the manifest's side `positive`, 'a' or 'b'), from
    the residual after block ``layer`` at ``positions`` in passes of ``phase`` (see
    :func:`episode_residuals`). ``progress(done, total)`` counts the segment frames run."""
    if positive not in ("a", "b"):
        raise VectorsError(f"positive side must be 'a' or 'b', got {positive!r}")
    check_sae_widths(adapter, saes or {}, expert)
    labels = (manifest["a"], manifest["b"]) if positive == "a" else (manifest["b"], manifest["a"])
    frames = segment_frames(manifest, stride)
    missing = [label for label in labels if label not in frames]
    if missing:
        raise VectorsError(f"manifest has no segments for {missing}; it contrasts {sorted(frames)}")
    metadata = {"positive_task": labels[0], "negative_task": labels[1]}
    return vectors_from_frames(
        adapter,
        frames[labels[0]],
        frames[labels[1]],
        concept,
        layer,
        metadata,
        saes=saes,
        cluster=cluster,
        positions=positions,
        stride=stride,
        progress=progress,
        phase=phase,
        expert=expert,
    )


def prompt_contrast_vectors(
    adapter, demos: Sequence[Path | str], a_style: str, b_style: str, concept: str, layer: int, **options: Any
) -> ConceptVectors:
    """Directions from the same observations under two instructions: every ``stride``-th frame of
    ``demos`` with its task's instruction in style A and in style B (e.g. high vs ""). What differs
    is the instruction alone; a styled-vs-default demonstration contrast also carries the styled demos' other
    states (a high carry puts the arm higher, which the state token encodes). ``options``: as
    :func:`vectors_from_frames` (positions, stride, phase, saes, progress)."""
    episodes: dict[tuple[str, int], list] = {}
    for path in demos:
        for frame in demo_frames(path, options.get("stride", 1)):
            episodes.setdefault((str(path), frame.episode), []).append(frame)
    sides = [
        [[(instruction_for(f.task, style), f.observation) for f in frames] for frames in episodes.values()]
        for style in (a_style, b_style)
    ]
    metadata = {
        "positive_task": f"style {a_style or 'default'}",
        "negative_task": f"style {b_style or 'default'}",
        "contrast": "prompt",
    }
    return vectors_from_frames(adapter, sides[0], sides[1], concept, layer, metadata, **options)


def vectors_from_frames(
    adapter,
    episodes_a: list,
    episodes_b: list,
    concept: str,
    layer: int,
    metadata: Mapping[str, Any],
    *,
    saes: Mapping[str, Any] | None = None,
    cluster=None,
    positions: str = "instruction",
    stride: int = 1,
    progress: Callable[[int, int], object] | None = None,
    phase: str = "prefill",
    expert: str | None = None,
) -> ConceptVectors:
    """Every method's direction from two sides' episodes of (instruction, observation) frames, at
    the residual of ``expert`` (a layer group; None: the model's main stack)."""
    check_sae_widths(adapter, saes or {}, expert)
    saes = dict(saes or {})
    total, done = sum(len(episode) for side in (episodes_a, episodes_b) for episode in side), [0]

    def tick() -> None:
        done[0] += 1
        if progress is not None:
            progress(done[0], total)

    (res_a, z_a), (res_b, z_b) = (
        episode_residuals(adapter, side, layer, positions, list(saes.values()), tick, phase, expert)
        for side in (episodes_a, episodes_b)
    )
    site = {"positions": positions, "phase": phase}
    if denoising_expert(adapter, expert):  # the spec keys that put the direction back where it was read
        site = {"positions": "all", "phase": "every_step", "expert": expert, "steps": "all"}
    elif expert is not None:
        site["expert"] = expert
    out = ConceptVectors(concept, layer, metadata={**metadata, **site, "stride": stride})
    out.methods["residual"] = MethodVectors(mean_difference(res_a, res_b), "residual", res_a, res_b)
    out.methods["pca"] = MethodVectors(first_principal_component(res_a, res_b), "residual", res_a, res_b)
    for i, (name, sae) in enumerate(saes.items()):
        w_dec = sae.sae.W_dec.detach().float().numpy()
        delta = mean_difference(z_a[i], z_b[i])
        out.methods[f"sae:{name}"] = MethodVectors(delta, "latent", z_a[i], z_b[i])
        out.methods[f"sae:{name}:dec"] = MethodVectors(
            decoded_top_feature(w_dec)(z_a[i], z_b[i]), "residual", z_a[i], z_b[i], w_dec
        )
        out.metadata[f"sae:{name}:top_feature"] = int(np.argmax(np.abs(delta)))
    if cluster is not None:
        out.methods["cluster"] = MethodVectors(cluster_direction(adapter, cluster), "residual")
        out.metadata["cluster"] = {"concept": cluster.concept, "size": len(cluster.flat_indices)}
    return out


def top_features(latent: MethodVectors, k: int = 5) -> list[tuple[int, float]]:
    """The ``k`` SAE features whose mean activation differs most between the two sides
    (feature, A - B), largest |difference| first: the contrastive choice of features to steer."""
    order = np.argsort(-np.abs(latent.direction))[:k]
    return [(int(i), float(latent.direction[i])) for i in order]


def top_features_line(latent: MethodVectors, k: int = 5) -> str:
    return "top features by mean difference " + ", ".join(f"{i} ({d:+.3f})" for i, d in top_features(latent, k))


def add_top_k_decoded(vectors: ConceptVectors, k: int) -> list[str]:
    """Add, per SAE of ``vectors``, ``sae:<name>:dec_top<k>``: the signed decoder rows of its ``k``
    features with the largest |latent difference|, summed (the top-k features added together), from
    the samples and decoder the ``sae:<name>:dec`` method keeps. Returns the names added."""
    if k < 2:
        raise VectorsError(f"top-k decoded features: k is {k}; expected 2 or more (k 1 is sae:<name>:dec)")
    added = []
    for name, top1 in list(vectors.methods.items()):
        if not name.endswith(":dec") or top1.w_dec is None or top1.samples_a is None:
            continue
        direction = decoded_top_feature(top1.w_dec, k)(top1.samples_a, top1.samples_b)
        vectors.methods[f"{name}_top{k}"] = MethodVectors(
            direction, "residual", top1.samples_a, top1.samples_b, top1.w_dec, top_k=k
        )
        added.append(f"{name}_top{k}")
    return added


def check_sae_widths(adapter, saes: Mapping[str, Any], expert: str | None = None) -> None:
    """VectorsError naming the first SAE whose d_in is not the residual width of the model (of its
    layer group ``expert``, when given)."""
    width = int(adapter.d_model if expert is None else expert_stack(adapter, expert).d_model)
    for name, sae in saes.items():
        if int(sae.d_in) != width:
            where = getattr(sae, "path", None) or name
            raise VectorsError(
                f"--sae {where}: the SAE has d_in {sae.d_in}; expected {width}, the residual "
                f"width of the model{'' if expert is None else ' ' + expert + ' expert'} "
                "(was it trained on another model's activations?)"
            )


# ----- files -----------------------------------------------------------------------------------------
MANIFEST_KEYS = ("a", "b", "segments")
SEGMENT_KEYS = ("file", "demo", "start", "end", "label", "instruction")


def load_manifest(path: Path | str) -> dict[str, Any]:
    """A segmentation manifest (`vla-steer segment`), checked: a JSON object with the contrasted
    labels ``a`` and ``b`` and a list of ``segments``; VectorsError naming the file otherwise."""
    path = Path(path)
    expected = "expected the JSON manifest written by `vla-steer segment`"
    data = read_json_object(path, VectorsError, expected, missing=f"manifest not found: {path}; {expected}")
    missing = [key for key in MANIFEST_KEYS if key not in data]
    if missing:
        raise VectorsError(f"{path}: missing key(s) {', '.join(map(repr, missing))}; {expected}")
    if not isinstance(data["segments"], list):
        raise VectorsError(f"{path}: key 'segments' is a {type(data['segments']).__name__}; expected a list")
    for i, segment in enumerate(data["segments"]):
        lacking = [k for k in SEGMENT_KEYS if not isinstance(segment, dict) or k not in segment]
        if lacking:
            raise VectorsError(f"{path}: segments[{i}] lacks {', '.join(map(repr, lacking))}; {expected}")
    return data


def save_vectors(vectors: ConceptVectors, path: Path | str, provenance: Mapping[str, Any] | None = None) -> Path:
    from safetensors.numpy import save_file

    tensors, methods = {}, {}
    for name, mv in vectors.methods.items():
        tensors[f"{name}/direction"] = np.ascontiguousarray(mv.direction, dtype=np.float32)
        for key in ("samples_a", "samples_b", "w_dec"):
            value = getattr(mv, key)
            if value is not None:
                tensors[f"{name}/{key}"] = np.ascontiguousarray(value, dtype=np.float32)
        methods[name] = {"space": mv.space, "width": int(len(mv.direction))}
        if mv.top_k != 1:
            methods[name]["top_k"] = int(mv.top_k)
    meta = {
        "format": FORMAT,
        "concept": vectors.concept,
        "layer": str(vectors.layer),
        "methods": json.dumps(methods),
        "metadata": json.dumps(vectors.metadata, default=str),
        "provenance": json.dumps(dict(provenance or {}), default=str),
    }
    path = Path(path)
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=meta)
    return path


def load_vectors(path: Path | str) -> ConceptVectors:
    from safetensors import safe_open

    path = Path(path)
    if path.is_dir():
        raise VectorsError(f"{path} is a directory; expected a vectors file (.safetensors, `vla-steer vectors --out`)")
    if not path.is_file():
        raise VectorsError(f"vectors file not found: {path}")
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            tensors = {key: f.get_tensor(key) for key in f.keys()}
    except Exception as err:  # safetensors raises its own error types for a bad header
        raise VectorsError(f"{path}: not a safetensors vectors file ({err})") from None
    for key, tensor in tensors.items():
        if np.issubdtype(tensor.dtype, np.floating) and not np.isfinite(tensor).all():
            raise VectorsError(
                f"{path}: tensor {key!r} holds {int((~np.isfinite(tensor)).sum())} non-finite value(s) "
                "(nan or inf); expected finite numbers"
            )
    if meta.get("format") != FORMAT:
        raise VectorsError(f"{path}: metadata 'format' is {meta.get('format')!r}; expected {FORMAT!r}")
    try:  # metadata another tool wrote, or a damaged file: name what is wrong
        out = ConceptVectors(meta["concept"], int(meta["layer"]), metadata=json.loads(meta.get("metadata", "{}")))
        for name, info in json.loads(meta["methods"]).items():
            out.methods[name] = MethodVectors(
                tensors[f"{name}/direction"].astype(np.float64),
                info["space"],
                _maybe(tensors, f"{name}/samples_a"),
                _maybe(tensors, f"{name}/samples_b"),
                _maybe(tensors, f"{name}/w_dec"),
                int(info.get("top_k", 1)),
            )
    except (KeyError, ValueError, TypeError, AttributeError) as err:
        what = f"no {err}" if isinstance(err, KeyError) else f"{type(err).__name__}: {err}"
        raise VectorsError(
            f"{path}: metadata that is not a vla-steer vectors file's ({what}); expected the keys concept, "
            "layer, methods (JSON) and metadata (JSON) that save_vectors writes"
        ) from None
    return out


def _maybe(tensors: Mapping[str, np.ndarray], key: str) -> np.ndarray | None:
    value = tensors.get(key)
    return None if value is None else value.astype(np.float64)


def demo_manifest(
    a: Sequence[Path | str], b: Sequence[Path | str], a_label: str = "a", b_label: str = "b"
) -> dict[str, Any]:
    """A manifest (:func:`load_manifest`'s keys) whose segments are whole demonstrations: every one of the
    files ``a`` labelled ``a_label``, of ``b`` ``b_label``. For contrasts of style rather than task
    (quickly vs default demos of the same tasks), where no state dim separates the two sides."""
    if a_label == b_label:
        raise VectorsError(f"the two sides need different labels; both are {a_label!r}")
    segments = []
    for label, files in ((a_label, a), (b_label, b)):
        if not files:
            raise VectorsError(f"no demonstration files for side {label!r}")
        for file in files:
            with open_demos(file) as demos:
                segments += [
                    {
                        "file": str(file),
                        "demo": demo.name,
                        "start": 0,
                        "end": len(demo) - 1,
                        "label": label,
                        "instruction": demo.instruction,
                    }
                    for demo in demos
                ]
    return {"a": a_label, "b": b_label, "segments": segments, "source": "whole demos"}


def probe_direction_writer(out: Path | str) -> Callable[[str, int, Mapping[str, np.ndarray], Mapping[str, Any]], Path]:
    """A sink for :func:`interp.probes.probe_demos`: each best probe as ``out/<label>.safetensors``."""

    def save(name: str, layer: int, directions: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> Path:
        methods = {method: MethodVectors(direction, "residual") for method, direction in directions.items()}
        return save_vectors(ConceptVectors(name, layer, methods, dict(meta)), Path(out) / f"{name}.safetensors")

    return save
