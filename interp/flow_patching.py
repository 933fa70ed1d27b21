"""Activation patching of a flow-matching VLA (pi0.5, SmolVLA): both experts, measured on the chunk.

A policy of two experts plans by one prefix pass of its knowledge expert (the VLM: images, the
prompt, pi0.5's state bins), then ``denoise_steps`` passes of its action expert, each reading the
prefix's keys and values and the noisy chunk. For a contrast pair (one observation under
instruction A and B) the chunk is sampled three ways from **the same initial flow noise**: A (the
clean source), B, and B with one site set to A's activation. The noise is the one the episode's
plan at that frame draws in a rollout (``seed + episode``, the plan count; :class:`PlannedActions`),
so the only difference between the runs is the patched activation.

Sites (``resid``, ``attn``, ``mlp``: the residual after block L, its attention output, the FFN
activation at the input of ``down_proj``; ``kv``: block L's keys and values together, which in the
knowledge expert's prefix pass are exactly what every denoising step reads of layer L) in each expert:

- **knowledge expert, prefix pass**: columns are position groups (``prefix``: all, ``image``,
  ``instruction``, ``state``: pi0.5's state bins) and every single prefix position. Prompts of
  different lengths (``... , lifting it high`` vs the default) align by kind as in
  :mod:`interp.patching`: image and state positions from their start, instruction tokens from the
  end; a column patches B's positions whose counterpart exists in A.
- **action expert, denoising**: columns are ``steps`` (every denoising step, every chunk position),
  each step ``s<k>`` (k = 1 .. denoise_steps, every position) and each chunk position ``a<j>``
  (j = 0 .. chunk - 1, every step).

Metrics of the denoised chunk ``c`` ``[chunk, 7]`` (the policy's own action space), per frame:
``translation`` the mean over the chunk of |c[:3]| (commanded speed), ``height`` the mean of c[2]
(the vertical command), ``gripper`` the mean of c[6], and ``chunk`` the projection
(c^P - c^B).(c^A - c^B) / |c^A - c^B|^2 over the whole chunk. Recovered = sum_i (m^P - m^B) /
sum_i (m^A - m^B) over frames, with a percentile bootstrap over episodes (the frames of one episode
are resampled together), as :func:`interp.patching.pooled`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from interp.denoising import converted_observation, expert_groups, frame_noise, plans_chunks
from interp.hooks import Site, capture, hook_sites
from interp.patching import (
    PATCH_JSON,
    PATCH_PNG,
    PATCH_SITES,
    ContrastPair,
    PatchingError,
    _kinds,
    plot_patching,
    pooled,
    single_key,
)
from interp.protocol import VLAAdapter
from vla_steer.files import provenance, write_json_atomic

FORMAT = "vla-steer-flow-patching/1"
PATCH_ACTION_PNG = "patching_action.png"
CHUNK_METRICS: tuple[str, ...] = ("translation", "height", "gripper", "chunk")
#: The figures' metrics: the recovered shares of speed, height and gripper.
FIGURE_METRICS: tuple[str, ...] = ("translation", "height", "gripper")
PREFIX_GROUPS: tuple[str, ...] = ("prefix", "image", "instruction", "state")
#: Sites of both experts: the patching sites, and ``kv``, the keys and values of block L together
#: (in the knowledge expert's prefix pass: exactly what the action expert reads of layer L).
FLOW_SITES: dict[str, tuple[str, ...]] = {**{k: (v,) for k, v in PATCH_SITES.items()}, "kv": ("keys", "values")}


@dataclass
class FlowPatchConfig:
    sites: Sequence[str] = tuple(FLOW_SITES)
    layers: Sequence[int] | None = None  # None: every layer of each expert
    singles: bool = True  # one column per prefix position, besides the groups
    batch_size: int = 128  # rows (patched runs of one frame) per call
    resamples: int = 1000
    seed: int = 0  # the bootstrap's, and the episodes' noise: episode e draws as a rollout of seed + e

    def check(self, adapter: VLAAdapter) -> dict[str, list[int]]:
        """Layers per expert; PatchingError naming the first bad site, layer or size."""
        unknown = [s for s in self.sites if s not in FLOW_SITES]
        if unknown or not self.sites:
            raise PatchingError(f"patching sites {list(self.sites)}: expected some of {', '.join(FLOW_SITES)}")
        if self.batch_size < 1 or self.resamples < 1:
            raise PatchingError(f"batch_size {self.batch_size} and resamples {self.resamples} must be at least 1")
        out = {}
        for group in expert_groups(adapter):
            n = adapter.group(group).n_layers
            layers = list(range(n)) if self.layers is None else [int(x) for x in self.layers]
            bad = [x for x in layers if not 0 <= x < n]
            if bad or not layers:
                raise PatchingError(f"patching layers {layers}: the {group} expert has layers 0..{n - 1}")
            out[group] = layers
        return out


# --------------------------------------------------------------------------------------------
# One frame: the clean runs and the sources
# --------------------------------------------------------------------------------------------
@dataclass
class _Frame:
    """One contrast pair ready to patch: converted observations, noise, the clean chunks and A's
    activations (knowledge sites: ``[P, W]``; action sites: step -> ``[chunk, W]``)."""

    pair: ContrastPair
    obs_a: Any
    obs_b: Any
    noise: torch.Tensor
    chunk_a: np.ndarray
    chunk_b: np.ndarray
    kinds_a: list[str]
    kinds_b: list[str]
    words: dict[int, str] = field(default_factory=dict)  # B's instruction positions -> "B's token>A's"
    source: dict[Site, Any] = field(default_factory=dict)
    difference: dict[Site, torch.Tensor] = field(default_factory=dict)


@torch.no_grad()
def prepare_frame(adapter: VLAAdapter, pair: ContrastPair, noise: torch.Tensor, site_list: Sequence[Site]) -> _Frame:
    """Run A (capturing every site) and B from ``noise``."""
    obs_a, obs_b = (
        converted_observation(adapter, pair.a.observation),
        converted_observation(adapter, pair.b.observation),
    )
    with capture(adapter, site_list, positions="all", phase="every_step") as cap:
        chunk_a = adapter.chunk_rows([obs_a], [pair.a.instruction], noise)
    kinds_a, ids_a = _kinds(adapter.last_inputs), adapter.last_inputs.input_ids[0].tolist()
    denoised = [site for site in site_list if site.kind == "resid" and site.group is not None]
    with capture(adapter, denoised, positions="all", phase="every_step") as cap_b:
        chunk_b = adapter.chunk_rows([obs_b], [pair.b.instruction], noise)
    kinds_b, ids_b = _kinds(adapter.last_inputs), adapter.last_inputs.input_ids[0].tolist()
    frame = _Frame(pair, obs_a, obs_b, noise, chunk_a[0].numpy(), chunk_b[0].numpy(), kinds_a, kinds_b)
    frame.words = _instruction_words(adapter, kinds_a, ids_a, kinds_b, ids_b)
    frame.source = _by_step(cap.records)
    b_side = _by_step(cap_b.records)
    frame.difference = {  # A - B at each action-expert residual, averaged over steps and chunk positions
        site: torch.stack([frame.source[site][k] - b_side[site][k] for k in b_side[site]]).float().mean((0, 1))
        for site in denoised
    }
    return frame


def _by_step(records: Sequence[Any]) -> dict[Site, Any]:
    """Captured activations of one row: a prefix site's ``[P, W]``, a denoising site's step -> ``[chunk, W]``."""
    out: dict[Site, Any] = {}
    for record in records:
        if record.info.phase == "prefill":
            out[record.site] = record.value[0]
        else:
            out.setdefault(record.site, {})[int(record.info.step)] = record.value[0]
    return out


# --------------------------------------------------------------------------------------------
# Columns
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PrefixColumn:
    """B's prefix positions and the A positions whose activations go there."""

    label: str
    b: tuple[int, ...]
    a: tuple[int, ...]


@dataclass(frozen=True)
class DenoiseColumn:
    """Denoising steps (1-based) x chunk positions of the action expert."""

    label: str
    steps: tuple[int, ...]
    chunk: tuple[int, ...]


def _instruction_words(
    adapter: VLAAdapter, kinds_a: Sequence[str], ids_a: Sequence[int], kinds_b: Sequence[str], ids_b: Sequence[int]
) -> dict[int, str]:
    """B's instruction positions -> their token ("B>A" where A's aligned token differs): column labels."""
    where_a = {single_key(kinds_a, i): i for i in range(len(kinds_a))}
    text = lambda token: adapter.describe_token(int(token)).strip() if token >= 0 else ""  # noqa: E731
    out = {}
    for b, kind in enumerate(kinds_b):
        a = where_a.get(single_key(kinds_b, b))
        if kind == "instruction" and a is not None:
            word_b, word_a = text(ids_b[b]), text(ids_a[a])
            out[b] = word_b if word_a == word_b else f"{word_b}>{word_a}"
    return out


def prefix_columns(
    kinds_a: Sequence[str], kinds_b: Sequence[str], singles: bool, words: Mapping[int, str] | None = None
) -> list[PrefixColumn]:
    """The groups, then one column per single position of B whose kind-aligned key exists in A
    (instruction positions labelled by ``words`` too, e.g. ``w-7 slowly>quickly``)."""
    where_a = {single_key(kinds_a, i): i for i in range(len(kinds_a))}
    pairs = [(i, where_a.get(single_key(kinds_b, i))) for i in range(len(kinds_b))]
    pairs = [(b, a) for b, a in pairs if a is not None]
    columns = []
    for name in PREFIX_GROUPS:
        chosen = [(b, a) for b, a in pairs if name == "prefix" or kinds_b[b] == name]
        if chosen:
            columns.append(PrefixColumn(name, tuple(b for b, _ in chosen), tuple(a for _, a in chosen)))
    if singles:
        words = words or {}
        label = lambda b: " ".join(filter(None, (_single_label(kinds_b, b), words.get(b))))  # noqa: E731
        columns += [PrefixColumn(label(b), (b,), (a,)) for b, a in pairs]
    return columns


def _single_label(kinds: Sequence[str], position: int) -> str:
    key = single_key(kinds, position)
    prefix = {"instruction": "w", "image": "img", "state": "state"}.get(key.kind, "pos")
    return f"{prefix}{key.index}"


def denoise_columns(steps: int, chunk: int) -> list[DenoiseColumn]:
    every_step, every_position = tuple(range(1, steps + 1)), tuple(range(chunk))
    return (
        [DenoiseColumn("steps", every_step, every_position)]
        + [DenoiseColumn(f"s{k}", (k,), every_position) for k in every_step]
        + [DenoiseColumn(f"a{j}", every_step, (j,)) for j in every_position]
    )


# --------------------------------------------------------------------------------------------
# Patched runs
# --------------------------------------------------------------------------------------------
@torch.no_grad()
def patched_chunks(adapter: VLAAdapter, frame: _Frame, site_list: Sequence[Site], columns: Sequence[Any]) -> np.ndarray:
    """``[len(columns), chunk, dim]``: B's chunk once per column (one batch, row j = column j), with
    the activation at each of ``site_list`` set to A's at the column's positions (prefix) or steps x
    chunk positions (denoising)."""

    def patch(site: Site, activation: torch.Tensor, selection: Any, info: Any) -> torch.Tensor | None:
        source, new = frame.source[site], None
        for j, column in enumerate(columns):
            if isinstance(column, PrefixColumn) and info.phase == "prefill":
                new = activation.clone() if new is None else new
                new[j, list(column.b)] = source[list(column.a)].to(new.dtype)
            elif isinstance(column, DenoiseColumn) and info.phase == "decode" and info.step in column.steps:
                new = activation.clone() if new is None else new
                new[j, list(column.chunk)] = source[int(info.step)][list(column.chunk)].to(new.dtype)
        return new

    n = len(columns)
    with hook_sites(adapter, site_list, patch, positions="all", phase="every_step"):
        chunks = adapter.chunk_rows([frame.obs_b] * n, [frame.pair.b.instruction] * n, frame.noise.repeat(n, 1, 1))
    return chunks.numpy()


def chunk_metric(metric: str, chunks: np.ndarray) -> np.ndarray:
    """Per chunk ``[..., chunk, dim]`` -> ``[...]``: translation, height or gripper (see the module)."""
    if metric == "translation":
        return np.linalg.norm(chunks[..., :3], axis=-1).mean(-1)
    if metric == "height":
        return chunks[..., 2].mean(-1)
    if metric == "gripper":
        return chunks[..., 6].mean(-1)
    raise PatchingError(f"unknown chunk metric {metric!r}; expected one of {', '.join(CHUNK_METRICS)}")


def recovery_terms(metric: str, patched: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator per frame: ``patched`` ``[N, chunk, dim]``, clean ``a`` / ``b`` likewise."""
    if metric == "chunk":
        flat = lambda x: x.reshape(len(x), -1)  # noqa: E731
        gap = flat(a) - flat(b)
        return ((flat(patched) - flat(b)) * gap).sum(1), (gap**2).sum(1)
    m_b = chunk_metric(metric, b)
    return chunk_metric(metric, patched) - m_b, chunk_metric(metric, a) - m_b


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------
@dataclass
class FlowPatchResult:
    """Per expert: sites, layers, column labels and the patched chunks ``[site, layer, column, N, chunk, dim]``
    (NaN where a frame lacks the column); the clean chunks ``[N, chunk, dim]``; frames' groups."""

    experts: dict[str, dict[str, Any]]
    chunk_a: np.ndarray
    chunk_b: np.ndarray
    groups: list[str]
    instructions: dict[str, list[str]]
    seconds: float = 0.0
    #: action-expert layer -> the mean over frames, denoising steps and chunk positions of A's residual
    #: minus B's: the contrast's direction where the action expert reads it (a steering vector)
    directions: dict[int, np.ndarray] = field(default_factory=dict)


def flow_patch_contrast(
    adapter: VLAAdapter,
    pairs: Sequence[ContrastPair],
    episode_steps: Sequence[tuple[int, int]],
    config: FlowPatchConfig | None = None,
    progress: Callable[[int, int], object] | None = None,
) -> FlowPatchResult:
    """Patch every site, layer and column of both experts for ``pairs``; ``episode_steps`` gives each
    pair's (episode, step), whose rollout noise (seed ``config.seed + episode``) all its runs share."""
    config = config or FlowPatchConfig()
    if not plans_chunks(adapter):
        raise PatchingError(f"{adapter.name} does not sample chunks with an action expert; use patch_contrast")
    if not pairs or len(pairs) != len(episode_steps):
        raise PatchingError(f"{len(pairs)} contrast pairs and {len(episode_steps)} (episode, step) entries")
    started = time.perf_counter()
    layers = config.check(adapter)
    knowledge, action = expert_groups(adapter)
    site_of = {
        (group, name, layer): [Site(kind, layer, None if group == knowledge else group) for kind in FLOW_SITES[name]]
        for group in (knowledge, action)
        for name in config.sites
        for layer in layers[group]
    }
    frames = [
        prepare_frame(adapter, pair, frame_noise(adapter, config.seed + episode, step), sum(site_of.values(), []))
        for pair, (episode, step) in zip(pairs, episode_steps)
    ]
    chunk, dim = frames[0].chunk_a.shape
    steps = max(len(v) for s, v in frames[0].source.items() if s.group == action)
    labels = {
        knowledge: _prefix_labels(frames, config.singles),
        action: [c.label for c in denoise_columns(steps, chunk)],
    }
    experts = {
        group: {
            "sites": list(config.sites),
            "layers": layers[group],
            "columns": labels[group],
            "chunks": np.full(
                (len(config.sites), len(layers[group]), len(labels[group]), len(frames), chunk, dim), np.nan
            ),
        }
        for group in (knowledge, action)
    }
    total = len(frames) * sum(len(config.sites) * len(layers[g]) * len(labels[g]) for g in experts)
    done = 0
    for i, frame in enumerate(frames):
        columns = {
            knowledge: prefix_columns(frame.kinds_a, frame.kinds_b, config.singles, frame.words),
            action: denoise_columns(steps, chunk),
        }
        for (group, name, layer), site_list in site_of.items():
            entry = experts[group]
            s, l = entry["sites"].index(name), entry["layers"].index(layer)
            for start in range(0, len(columns[group]), config.batch_size):
                batch = columns[group][start : start + config.batch_size]
                out = patched_chunks(adapter, frame, site_list, batch)
                for column, value in zip(batch, out):
                    entry["chunks"][s, l, entry["columns"].index(column.label), i] = value
                done += len(batch)
                if progress is not None:
                    progress(done, total)
    groups = [pair.group or str(i) for i, pair in enumerate(pairs)]
    instructions = {"a": sorted({p.a.instruction for p in pairs}), "b": sorted({p.b.instruction for p in pairs})}
    chunk_a = np.stack([f.chunk_a for f in frames])
    chunk_b = np.stack([f.chunk_b for f in frames])
    directions = {
        site.layer: torch.stack([f.difference[site] for f in frames]).mean(0).numpy() for site in frames[0].difference
    }
    return FlowPatchResult(experts, chunk_a, chunk_b, groups, instructions, time.perf_counter() - started, directions)


def _prefix_labels(frames: Sequence[_Frame], singles: bool) -> list[str]:
    """Every frame's prefix column labels, in first-seen order (groups first)."""
    seen: dict[str, None] = {}
    for frame in frames:
        seen.update({c.label: None for c in prefix_columns(frame.kinds_a, frame.kinds_b, singles, frame.words)})
    return list(seen)


# --------------------------------------------------------------------------------------------
# Statistics and files
# --------------------------------------------------------------------------------------------
def summarize_flow(result: FlowPatchResult, config: FlowPatchConfig) -> dict[str, Any]:
    """Per expert: metric -> site -> layer rows of column cells ``{mean, ci95, n}``; and the clean gap."""
    experts = {}
    for group, entry in result.experts.items():
        cells = {}
        for metric in CHUNK_METRICS:
            cells[metric] = {
                site: [
                    [
                        pooled(
                            *recovery_terms(metric, entry["chunks"][s, l, c], result.chunk_a, result.chunk_b),
                            result.groups,
                            config.seed,
                            config.resamples,
                        )
                        for c in range(len(entry["columns"]))
                    ]
                    for l in range(len(entry["layers"]))
                ]
                for s, site in enumerate(entry["sites"])
            }
        experts[group] = {k: entry[k] for k in ("sites", "layers", "columns")} | {"cells": cells}
    ones = np.ones(len(result.groups))
    clean = {}
    for metric in FIGURE_METRICS:
        for side, chunks in (("a", result.chunk_a), ("b", result.chunk_b)):
            clean[f"{metric}_{side}"] = pooled(
                chunk_metric(metric, chunks), ones, result.groups, config.seed, config.resamples
            )
    return {"experts": experts, "clean": clean}


def write_flow_patching(
    result: FlowPatchResult, config: FlowPatchConfig, out: Path | str, extra: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """``out/patching.json``; heatmaps ``out/patching.png`` (knowledge expert x prefix positions) and
    ``out/patching_action.png`` (action expert x denoising steps and chunk positions)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize_flow(result, config)
    report = {
        "format": FORMAT,
        "instructions": result.instructions,
        "observations": len(result.groups),
        "noise": "each frame's runs share the initial flow noise its episode's rollout draws (seed + episode)",
        "bootstrap": {
            "unit": "group",
            "groups": len(set(result.groups)),
            "resamples": config.resamples,
            "seed": config.seed,
        },
        "metrics": list(CHUNK_METRICS),
        "seconds": round(result.seconds, 2),
        **summary,
        **dict(extra or {}),
        "provenance": provenance(
            config={k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in vars(config).items()}
        ),
    }
    write_json_atomic(out / PATCH_JSON, report)
    for group, path in zip(report["experts"], (PATCH_PNG, PATCH_ACTION_PNG)):
        panel = {**report["experts"][group], "instructions": report["instructions"]}
        panel["observations"] = report["observations"]
        plot_patching(panel, out / path, FIGURE_METRICS, f"{group} expert, recovered")
    return report


def top_flow_cells(report: Mapping[str, Any], group: str, metric: str, count: int = 6) -> list[dict[str, Any]]:
    """The ``count`` cells of one expert with the largest recovered ``metric``."""
    entry = report["experts"][group]
    rows = [
        {"site": site, "layer": entry["layers"][l], "column": entry["columns"][c], **cell}
        for site, grid in entry["cells"][metric].items()
        for l, row in enumerate(grid)
        for c, cell in enumerate(row)
        if cell["mean"] is not None
    ]
    return sorted(rows, key=lambda r: -r["mean"])[:count]


def format_flow_patching(report: Mapping[str, Any], count: int = 6) -> str:
    """The clean gap and, per expert and metric, the cells that recover most of it."""
    clean = report["clean"]
    lines = [
        f"{report['observations']} frames, {report['bootstrap']['groups']} episodes, {report['seconds']:.1f} s",
        "clean chunks A / B: "
        + ", ".join(f"{m} {clean[f'{m}_a']['mean']:+.4f} / {clean[f'{m}_b']['mean']:+.4f}" for m in FIGURE_METRICS),
    ]
    for group in report["experts"]:
        for metric in FIGURE_METRICS:
            lines.append(f"{group} expert, {metric} recovered, top cells:")
            for row in top_flow_cells(report, group, metric, count):
                ci = "" if row["ci95"] is None else f" [{row['ci95'][0]:+.2f}, {row['ci95'][1]:+.2f}]"
                lines.append(f"  {row['site']:<5} L{row['layer']} {row['column']:<12} {row['mean']:+.3f}{ci}")
    return "\n".join(lines)
