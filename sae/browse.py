"""The SAE feature browser: what each latent of an SAE reads in a VLA, as a static site.

:func:`browse` captures the residuals the SAE was trained on (its ``cfg.json`` metadata names
``hook_layer`` and ``positions``) over logged demonstration frames with ``vla-steer activations``' capture
code, encodes them, and gathers per feature: how often it fires, its top-activating frames (with
the instruction token where it peaks), its activation histogram, the vocabulary tokens its
decoder direction promotes (logit lens through the final norm, ``interp.value_vectors``) and
the concept word nearest to them (``interp.token_space``), and its causal effect on the action:
the feature set to +alpha and -alpha (:class:`interp.interventions.SAEFeature`) open-loop on
held-out frames, the mean change per action dimension with a 95 % percentile bootstrap interval
over frames. :mod:`sae.browse_site` writes the pages.

Episodes are split once: every ``heldout_every``-th episode (ids ``k * n - 1``) is held out for
the steering test, the rest are browsed (density, examples, histograms), so the frames a feature
is judged on causally are not the ones its examples were picked from.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from interp import activations as A
from interp.activations import demo_frames
from interp.adapters.inspect import load_adapter
from interp.hooks import NAMED_POSITIONS, RowScope, restrict_rows
from interp.interventions import LoggedStep, SAEFeature, predict_actions
from interp.protocol import ModelInputs
from interp.token_space import concept_embedding, cosine_to, semantic_embeddings
from interp.value_vectors import TopTokens, stream_topk, token_strings
from rollouts.datasets import demo_files, frame_ref, open_demos
from rollouts.metrics import cluster_bootstrap_mean_ci
from sae.browse_site import BrowseData, Feature, write_site
from sae.io import CFG_FILE, load_sae
from vla_steer.errors import VlaSteerError
from vla_steer.files import atomic_dir

if TYPE_CHECKING:
    from interp.protocol import VLAAdapter
    from sae.io import LoadedSAE

#: Concept words a feature is tagged with (the nearest one in token space): the styles and the
#: objects and verbs of the embedded tasks.
DEFAULT_CONCEPTS = (
    "slowly",
    "quickly",
    "low",
    "high",
    "open",
    "close",
    "drawer",
    "bowl",
    "plate",
    "stove",
    "on",
    "off",
    "front",
    "behind",
)
HISTOGRAM_BINS = 24
#: Rows of one steering forward (conditions x frames): big batches amortise the per-pass overhead.
STEER_ROWS = 256
Progress = Callable[[str, int, int], object]


@dataclass(frozen=True)
class BrowseConfig:
    pages: int | None = None  # features with a page (the densest live ones); None: every live one
    examples: int = 8  # top-activating frames per feature
    top_tokens: int = 8  # decoder-direction vocabulary tokens per feature
    stride: int = 1  # every N-th demonstration step is captured
    heldout_every: int = 4  # every N-th episode is held out for steering
    steer_frames: int = 16  # held-out frames the steering test runs on
    alpha_scale: float = 1.0  # steer to +/- this times the feature's max activation
    concepts: tuple[str, ...] = DEFAULT_CONCEPTS
    batch_size: int = 64  # rows per batched forward (capture and steering)
    seed: int = 0


@dataclass
class Captured:
    """The SAE's latents on its input rows over the demonstration frames, and where each row comes from."""

    z: np.ndarray  # [R, d_sae] float32
    episode: np.ndarray  # [R] per row
    step: np.ndarray
    position: np.ndarray
    token: np.ndarray
    instructions: dict[int, str]  # episode -> instruction
    tasks: dict[int, str]
    origins: dict[int, dict[str, Any]] = field(default_factory=dict)  # episode -> its source and episode there

    def frame_ref(self, episode: int, step: int) -> dict[str, Any] | None:
        """Where frame ``(episode, step)`` lives in its source: v3 ``episode_index`` and
        ``frame_index``, or the HDF5 demo key and ``step`` (:meth:`ActivationStore.frame_ref`)."""
        origin = self.origins.get(episode)
        return None if origin is None else frame_ref(origin["source"], origin["format"], origin["episode"], step)

    def frames(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(keys [F, 2] (episode, step), inverse [len(rows)])`` of the frames of ``rows``."""
        pairs = np.stack([self.episode[rows], self.step[rows]], axis=1)
        return np.unique(pairs, axis=0, return_inverse=True)


# ---- the SAE against the model -------------------------------------------------------------
def sae_site(loaded: LoadedSAE, adapter: VLAAdapter) -> tuple[int, str]:
    """``(hook_layer, positions)`` from the SAE's ``cfg.json`` metadata, checked against the model."""
    where = f"{loaded.path / CFG_FILE if loaded.path else 'the SAE config'}"
    meta = loaded.sae.cfg.metadata
    layer, positions = getattr(meta, "hook_layer", None), getattr(meta, "positions", None) or "instruction"
    if loaded.d_in != adapter.d_model:
        raise VlaSteerError(f"{where}: d_in is {loaded.d_in}; expected {adapter.d_model}, the model's d_model")
    if not isinstance(layer, int) or not 0 <= layer < adapter.n_layers:
        raise VlaSteerError(
            f"{where}: metadata.hook_layer is {layer!r}; expected a layer of the model, 0..{adapter.n_layers - 1}"
        )
    if positions not in NAMED_POSITIONS:  # steering (SAEFeature) takes one named position set
        raise VlaSteerError(
            f"{where}: metadata.positions is {positions!r}; the browser needs one of {', '.join(NAMED_POSITIONS)}"
        )
    hook = getattr(meta, "hook_name", None)
    expected = adapter.group().residual_hook(layer)
    if hook is not None and hook != expected:
        raise VlaSteerError(f"{where}: metadata.hook_name is {hook!r}; expected {expected!r} for hook_layer {layer}")
    return layer, str(positions)


# ---- capture and encode ---------------------------------------------------------------------
def capture(
    adapter: VLAAdapter,
    loaded: LoadedSAE,
    demos: Path,
    layer: int,
    positions: str,
    config: BrowseConfig,
    progress: Progress | None = None,
) -> Captured:
    """The residuals at the SAE's site over every ``stride``-th demonstration step (the activations
    command's capture, into a throw-away store), and the SAE's latents on them."""
    total, texts = frame_count(demos, config.stride), {}

    def frames():  # streamed (the demonstrations' images need not fit in memory); notes each episode's texts
        for frame in A.demo_frames(demos, config.stride):
            texts[frame.episode] = (frame.instruction, frame.task)
            yield frame

    with tempfile.TemporaryDirectory(prefix="vla-steer-browse-") as tmp:
        store_path = Path(tmp) / "acts.h5"
        A.collect_activations(
            adapter,
            frames(),
            layer,
            positions,
            store_path,
            batch_size=config.batch_size,
            dtype="float32",
            progress=lambda n: progress and progress("capture", n, total),
            sources=demo_files(demos),
        )
        with A.ActivationStore(store_path) as store:
            acts = store.read(0, store.n_rows)
            index = {name: store.index(name) for name in ("episode", "step", "position", "token")}
            origins = episode_origins(store, index["episode"])
    return Captured(
        encode(loaded, acts),
        **index,
        instructions={e: t[0] for e, t in texts.items()},
        tasks={e: t[1] for e, t in texts.items()},
        origins=origins,
    )


def episode_origins(store: A.ActivationStore, episodes: np.ndarray) -> dict[int, dict[str, Any]]:
    """Each episode id's source and episode there, from the store's source columns."""
    source, source_episode = store.index("source"), store.index("source_episode")
    ids, first = np.unique(episodes, return_index=True)
    return {
        int(e): {
            "source": store.sources[source[i]]["path"],
            "format": store.sources[source[i]]["format"],
            "episode": int(source_episode[i]),
        }
        for e, i in zip(ids, first)
        if source[i] >= 0
    }


def frame_count(demos: Path, stride: int) -> int:
    """How many frames :func:`interp.activations.demo_frames` yields (lengths only, no images read)."""
    total = 0
    for file in demo_files(demos):
        with open_demos(file) as opened:
            total += sum(-(-len(demo) // stride) for demo in opened)
    return total


def encode(loaded: LoadedSAE, acts: np.ndarray, rows: int = 4096) -> np.ndarray:
    import torch

    with torch.no_grad():
        parts = [loaded.encode(torch.from_numpy(acts[i : i + rows])).float().numpy() for i in range(0, len(acts), rows)]
    return np.concatenate(parts) if parts else np.zeros((0, loaded.d_sae), np.float32)


def split_episodes(episodes: np.ndarray, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Row masks ``(browsed, held_out)``: every ``every``-th episode is held out."""
    held = episodes % every == every - 1
    ids = np.unique(episodes)
    if held.all() or not held.any():
        raise VlaSteerError(
            f"{len(ids)} episodes in --demos: the browser needs at least {every} (every "
            f"{every}-th is held out for the steering test, --heldout-every)"
        )
    return ~held, held


# ---- per-feature statistics -----------------------------------------------------------------
def frame_max(z: np.ndarray, inverse: np.ndarray, n_frames: int) -> np.ndarray:
    """``[F, d_sae]``: each frame's largest activation of each feature over its tokens."""
    out = np.zeros((n_frames, z.shape[1]), np.float32)
    np.maximum.at(out, inverse, z)
    return out


def histogram(values: np.ndarray, bins: int = HISTOGRAM_BINS) -> dict[str, Any]:
    """Counts of a feature's nonzero activations (zeros are the density's business)."""
    fired = values[values > 0]
    counts, edges = np.histogram(fired, bins=bins) if len(fired) else (np.zeros(bins, int), np.linspace(0, 1, bins + 1))
    return {"counts": counts.tolist(), "edges": edges.tolist(), "fired": int(len(fired)), "total": int(len(values))}


def decoder_tokens(loaded: LoadedSAE, adapter: VLAAdapter, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``(token_ids, logits)`` ``[d_sae, k]``: each decoder row through the final norm and the
    unembedding (the logit lens ``vla-steer value-vectors --final-norm`` applies to FFN rows)."""
    w_dec = loaded.sae.W_dec.detach().float()
    logits, ids = stream_topk(w_dec, adapter.unembedding().float(), k, transform=adapter.final_norm())
    return ids.numpy(), logits.float().numpy()


def concept_tags(
    adapter: VLAAdapter, ids: np.ndarray, logits: np.ndarray, layer: int, concepts: Sequence[str]
) -> list[tuple[str, float]]:
    """Per feature the concept word most cosine-similar to its semantic embedding (softmax-weighted
    input embeddings of its top decoder tokens, as token-space clusters embed FFN neurons)."""

    n = len(ids)
    top = TopTokens(np.full(n, layer), np.arange(n), ids, logits.astype(np.float32), d_ffn=n, final_norm=True)
    embedded = semantic_embeddings(top, adapter.input_embedding())
    cosines = np.stack([cosine_to(embedded, concept_embedding(adapter, word)) for word in concepts], axis=1)
    best = cosines.argmax(axis=1)
    return [(concepts[b], float(cosines[i, b])) for i, b in enumerate(best)]


def base_features(
    captured: Captured, browsed: np.ndarray, adapter: VLAAdapter, loaded: LoadedSAE, layer: int, config: BrowseConfig
) -> list[Feature]:
    """Density, max activation, decoder tokens and concept of every feature (pages come later)."""
    z = captured.z[browsed]
    keys, inverse = captured.frames(np.flatnonzero(browsed))
    per_frame = frame_max(z, inverse, len(keys))
    ids, logits = decoder_tokens(loaded, adapter, config.top_tokens)
    names = token_strings(adapter, ids)
    concepts = concept_tags(adapter, ids, logits, layer, config.concepts)
    fires = fires_on(z, captured.token[browsed], adapter)
    return [
        Feature(
            f,
            float((z[:, f] > 0).mean()),
            float((per_frame[:, f] > 0).mean()),
            float(z[:, f].max()),
            [(names[int(t)], float(v)) for t, v in zip(ids[f], logits[f])],
            concepts[f],
            fires[f],
        )
        for f in range(z.shape[1])
    ]


def fires_on(z: np.ndarray, tokens: np.ndarray, adapter: VLAAdapter, rows: int = 32, keep: int = 3) -> list[list[str]]:
    """Per feature, the first ``keep`` distinct tokens among its ``rows`` highest-activating rows."""
    top = np.argsort(-z, axis=0, kind="stable")[:rows]  # [rows, d_sae]
    names = {int(t): adapter.describe_token(int(t)) if t >= 0 else "·" for t in np.unique(tokens)}
    return [
        list(dict.fromkeys(names[int(tokens[r])] for r in top[:, f] if z[r, f] > 0))[:keep] for f in range(z.shape[1])
    ]


def page_features(features: Sequence[Feature], cap: int | None) -> list[int]:
    """The live features that get a page: the ``cap`` densest (all live ones without a cap)."""
    live = sorted((f for f in features if f.live), key=lambda f: (-f.token_density, f.index))
    return sorted(f.index for f in live[:cap])


def add_examples(
    feature: Feature,
    captured: Captured,
    rows: np.ndarray,
    per_frame: np.ndarray,
    keys: np.ndarray,
    adapter: VLAAdapter,
    n: int,
) -> None:
    """The ``n`` frames where ``feature`` peaks highest, each with its instruction's tokens and
    their activations (the peak token marked), and its histogram over browsed tokens."""
    f = feature.index
    order = np.argsort(-per_frame[:, f], kind="stable")
    top = [i for i in order[:n] if per_frame[i, f] > 0]
    feature.examples = [frame_example(captured, rows, keys[i], f, adapter) for i in top]
    feature.histogram = histogram(captured.z[rows, f])


def frame_example(captured: Captured, rows: np.ndarray, key: np.ndarray, f: int, adapter: VLAAdapter) -> dict[str, Any]:
    episode, step = int(key[0]), int(key[1])
    mine = rows[(captured.episode[rows] == episode) & (captured.step[rows] == step)]
    mine = mine[np.argsort(captured.position[mine])]
    values = captured.z[mine, f]
    tokens = [
        (adapter.describe_token(int(t)) if t >= 0 else "·", float(v)) for t, v in zip(captured.token[mine], values)
    ]
    return {
        "episode": episode,
        "step": step,
        "task": captured.tasks[episode],
        "instruction": captured.instructions[episode],
        "frame": captured.frame_ref(episode, step),
        "value": float(values.max()),
        "peak": int(values.argmax()),
        "position": int(captured.position[mine[values.argmax()]]),
        "tokens": tokens,
    }


# ---- causal effect --------------------------------------------------------------------------
def steer_keys(captured: Captured, held: np.ndarray, n: int) -> list[tuple[int, int]]:
    """Up to ``n`` held-out frames ``(episode, step)``, evenly spread over them."""
    keys, _ = captured.frames(np.flatnonzero(held))
    pick = np.unique(np.linspace(0, len(keys) - 1, min(n, len(keys))).round().astype(int))
    return [(int(e), int(s)) for e, s in keys[pick]]


def logged_steps(frames: dict[tuple[int, int], Any], keys: Sequence[tuple[int, int]]) -> list[Any]:
    return [LoggedStep(str(k[0]), k[1], frames[k].instruction, dict(frames[k].observation)) for k in keys]


def batch_runner(adapter: VLAAdapter, steps: Sequence[Any]) -> Callable[[int], np.ndarray]:
    """``run(copies)``: actions ``[copies * N, 7]`` on ``steps`` repeated ``copies`` times in one
    batch. Where the adapter builds batch inputs itself (the tiny VLA), the images are encoded
    once and reused by every copy (encoding is most of a row's cost); else ``act_batch``."""
    observations, instructions = [s.observation for s in steps], [s.instruction for s in steps]
    if hasattr(adapter, "build_batch_inputs") and hasattr(adapter, "act_inputs"):
        inputs = adapter.build_batch_inputs(instructions, observations)
        return lambda copies: adapter.act_inputs(repeat_rows(inputs, copies))
    return lambda copies: adapter.act_batch(observations * copies, instructions * copies)


def repeat_rows(inputs: Any, copies: int) -> Any:
    masks = {k: m.repeat(copies, 1) if m.ndim == 2 else m for k, m in inputs.masks.items()}
    return ModelInputs(
        inputs.inputs_embeds.repeat(copies, 1, 1),
        inputs.attention_mask.repeat(copies, 1),
        inputs.input_ids.repeat(copies, 1),
        masks,
    )


def condition_actions(
    adapter: VLAAdapter, steps: Sequence[Any], conditions: Sequence[Any], run: Callable[[int], np.ndarray] | None = None
) -> np.ndarray:
    """``[C, N, 7]``: actions on ``steps`` under each intervention (None: unsteered). Batched
    (``run`` from :func:`batch_runner`), all conditions are one batch, each on its own rows (a row
    scope per intervention, as the lockstep runner steers a mixed batch); without ``act_batch``,
    one condition at a time."""
    if not hasattr(adapter, "act_batch"):
        return np.stack([predict_actions(adapter, steps, c) for c in conditions])
    import torch

    n, run = len(steps), run or batch_runner(adapter, steps)
    with ExitStack() as stack, torch.no_grad():
        for c, condition in enumerate(conditions):
            if condition is not None:
                stack.enter_context(restrict_rows(adapter, RowScope(range(c * n, (c + 1) * n))))
                stack.enter_context(condition.apply(adapter))
        actions = run(len(conditions))
    return np.asarray(actions, dtype=np.float64).reshape(len(conditions), n, -1)


def change_interval(change: np.ndarray, seed: int) -> dict[str, list[float]]:
    """Mean change per action dim with a 95 % percentile bootstrap over frames (each its own cluster)."""
    frames = list(range(len(change)))
    ci = [cluster_bootstrap_mean_ci(change[:, d], frames, seed) for d in range(change.shape[1])]
    return {"mean": change.mean(axis=0).tolist(), "low": [lo for lo, _ in ci], "high": [hi for _, hi in ci]}


def add_steering(
    features: Sequence[Feature],
    adapter: VLAAdapter,
    loaded: LoadedSAE,
    layer: int,
    positions: str,
    steps: Sequence[Any],
    config: BrowseConfig,
    progress: Progress | None = None,
) -> None:
    """Each feature set to +alpha and -alpha at the SAE's positions (alpha = ``alpha_scale`` x its
    max activation), batched with a few features' conditions per forward."""
    run = batch_runner(adapter, steps) if hasattr(adapter, "act_batch") else None
    base = condition_actions(adapter, steps, [None], run)[0]
    per_batch = max(1, STEER_ROWS // (2 * len(steps)))
    for start in range(0, len(features), per_batch):
        chunk = features[start : start + per_batch]
        alphas = [config.alpha_scale * f.max_act for f in chunk]
        conditions = [
            SAEFeature(layer, loaded, f.index, sign * a, positions)
            for f, a in zip(chunk, alphas)
            for sign in (1.0, -1.0)
        ]
        actions = condition_actions(adapter, steps, conditions, run)
        for i, (feature, alpha) in enumerate(zip(chunk, alphas)):
            feature.steering = {
                "alpha": alpha,
                "plus": change_interval(actions[2 * i] - base, config.seed),
                "minus": change_interval(actions[2 * i + 1] - base, config.seed),
            }
        if progress:
            progress("steer", start + len(chunk), len(features))


# ---- frames ---------------------------------------------------------------------------------
def pick_frames(demos: Path, keys: set[tuple[int, int]], stride: int) -> dict[tuple[int, int], Any]:
    """The demonstration frames (instruction, observation with the upright agentview image) at ``keys``."""
    return {(f.episode, f.step): f for f in demo_frames(demos, stride) if (f.episode, f.step) in keys}


# ---- the whole thing ------------------------------------------------------------------------
def browse_data(
    loaded: LoadedSAE,
    adapter: VLAAdapter,
    demos: Path | str,
    config: BrowseConfig = BrowseConfig(),
    progress: Progress | None = None,
) -> BrowseData:
    """Everything the site shows, computed (no files written)."""
    demos = Path(demos)
    layer, positions = sae_site(loaded, adapter)
    captured = capture(adapter, loaded, demos, layer, positions, config, progress)
    browsed, held = split_episodes(captured.episode, config.heldout_every)
    features = base_features(captured, browsed, adapter, loaded, layer, config)
    pages = page_features(features, config.pages)
    rows = np.flatnonzero(browsed)
    keys, inverse = captured.frames(rows)
    per_frame = frame_max(captured.z[rows], inverse, len(keys))
    for f in pages:
        add_examples(features[f], captured, rows, per_frame, keys, adapter, config.examples)
    held_keys = steer_keys(captured, held, config.steer_frames)
    shown = {(ex["episode"], ex["step"]) for f in pages for ex in features[f].examples}
    frames = pick_frames(demos, shown | set(held_keys), config.stride)
    steps = logged_steps(frames, held_keys)
    add_steering([features[f] for f in pages], adapter, loaded, layer, positions, steps, config, progress)
    images = {k: frames[k].observation["agentview_image"] for k in shown}
    return BrowseData(
        features, pages, layer, positions, len(keys), len(steps), len({e for e, _ in held_keys}), config, images
    )


def browse(
    sae: Path | str,
    model: Path | str,
    demos: Path | str,
    out: Path | str,
    config: BrowseConfig = BrowseConfig(),
    overwrite: bool = False,
    progress: Progress | None = None,
    trust_remote_code: bool = False,
) -> Path:
    """Write the site for ``sae`` on ``model`` over ``demos`` into ``out``; returns its index page.
    ``out`` must be empty or absent unless ``overwrite`` (then it is replaced whole, atomically)."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not overwrite:
        raise VlaSteerError(
            f"{out} exists and is not empty; pass --overwrite to replace it (old pages would mix with new ones)"
        )
    if progress:
        progress("load", 0, 1)
    loaded, adapter = load_sae(sae), load_adapter(model, trust_remote_code)
    data = browse_data(loaded, adapter, demos, config, progress)
    if progress:
        progress("write", 0, 1)
    with atomic_dir(out) as tmp:
        write_site(data, tmp, {"sae": str(sae), "model": str(model), "demos": str(demos)})
    return out / "index.html"
