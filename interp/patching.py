"""Activation patching through the adapter protocol: where does a contrast live?

For a contrast pair (the same observation under instruction A and B, e.g. "... quickly" and
"... slowly"; or two observations under one instruction), B is run again with the activation at
one site replaced by A's, and the fraction of the A-vs-B gap that the replacement recovers is
measured. Every run is the model's own greedy decoding (the prefill, then one KV-cached pass per
token), with the hooks of :mod:`interp.hooks`.

Sites (``PATCH_SITES``)
    ``resid``  the residual stream after block L
    ``attn``   the attention output of block L
    ``mlp``    the FFN activation (the input of ``down_proj``): ``down_proj`` is linear, so patching
               its input replaces the MLP's output exactly

Columns (absolute sequence positions; the phase follows from them, as in :mod:`interp.hooks`)
    ``all``      every position of every pass (prefill and every decode step)
    ``prefill``  every prompt position (the prefill only)
    ``instruction`` / ``image`` / ``state``  those prompt positions (they exist in the prefill only)
    ``action``   every decode-step position: the decoded tokens fed back (decode steps only)
    single positions, one column each: every prompt position and every fed-back token. Across
    prompts of different lengths they align by kind: image and other positions from the start,
    instruction words from the end (the last word is ``w-1`` wherever it sits), tokens by step.

Metrics, per observation i (t^A, t^B: the clean runs' greedy tokens; P: the patched run of B)
    ``logit_diff``       LD = mean over decoded tokens k of l_k[t^A_k] - l_k[t^B_k], the logits over
                         the candidate ids (the action bins; the whole vocabulary for a text model)
    ``logit_recovered``  sum_i (LD^P - LD^B) / sum_i (LD^A - LD^B)
    ``action_shift``     mean_i |a^P - a^B| (the decoded 7-D action; VLAs only)
    ``action_recovered`` sum_i (a^P - a^B).(a^A - a^B) / sum_i |a^A - a^B|^2
    ``translation_recovered``  sum_i (|a^P[:3]| - |a^B[:3]|) / sum_i (|a^A[:3]| - |a^B[:3]|): the
                         share of the change in commanded speed (displacement per step)
Ratios pool over observations (a ratio of sums: frames whose own gap is tiny do not blow up);
95 % intervals from a percentile bootstrap that resamples groups: the episodes the frames came
from (frames of one episode are not independent), or each observation where none are given.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from interp.activations.frames import demo_frames
from interp.hooks import Site, capture, hook_sites
from interp.protocol import POSITION_KINDS, ModelInputs, VLAAdapter
from rollouts.metrics import cluster_bootstrap_ratio_ci
from rollouts.tasks import instruction_for
from vla_steer.errors import VlaSteerError
from vla_steer.files import provenance, save_figure, write_json_atomic

FORMAT = "vla-steer-patching/1"
PATCH_JSON, PATCH_PNG = "patching.json", "patching.png"
#: Site names of the heatmap -> :class:`interp.hooks.Site` kinds.
PATCH_SITES: dict[str, str] = {"resid": "resid", "attn": "attn", "mlp": "ffn"}
GROUP_COLUMNS: tuple[str, ...] = ("all", "prefill", *POSITION_KINDS)
METRICS: tuple[str, ...] = (
    "logit_recovered",
    "action_recovered",
    "translation_recovered",
    "action_shift",
    "logit_diff",
)
#: Metrics drawn in the heatmap (the recovered fractions), where the model decodes actions.
FIGURE_METRICS: tuple[str, ...] = ("logit_recovered", "action_recovered", "translation_recovered")


class PatchingError(VlaSteerError):
    """A contrast that cannot be patched as asked (the message names the value and what was expected)."""


# --------------------------------------------------------------------------------------------
# Contrasts and rows
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Side:
    """One run: an instruction and (for a VLA) the observation it acts on."""

    instruction: str
    observation: Mapping[str, Any] | None = None


@dataclass(frozen=True)
class ContrastPair:
    """A (clean source) and B (the run patched); ``group``: the bootstrap unit (e.g. the episode)."""

    a: Side
    b: Side
    group: str = ""


@dataclass
class PatchConfig:
    sites: Sequence[str] = tuple(PATCH_SITES)
    layers: Sequence[int] | None = None  # None: every layer
    singles: bool = True  # one column per position, besides the groups
    n_tokens: int = 1  # tokens a text-only model decodes (a VLA: its action)
    batch_size: int = 512  # rows per call: observations x columns run at once
    resamples: int = 1000
    seed: int = 0

    def check(self, adapter: VLAAdapter) -> list[int]:
        """The layers to patch; PatchingError naming the first bad site, layer or size."""
        unknown = [s for s in self.sites if s not in PATCH_SITES]
        if unknown or not self.sites:
            raise PatchingError(f"patching sites {list(self.sites)}: expected some of {', '.join(PATCH_SITES)}")
        layers = list(range(adapter.n_layers)) if self.layers is None else [int(x) for x in self.layers]
        bad = [x for x in layers if not 0 <= x < adapter.n_layers]
        if bad or not layers:
            raise PatchingError(f"patching layers {layers}: the model has layers 0..{adapter.n_layers - 1}")
        if self.batch_size < 1 or self.n_tokens < 1 or self.resamples < 1:
            raise PatchingError(
                f"batch_size {self.batch_size}, n_tokens {self.n_tokens} and resamples "
                f"{self.resamples} must all be at least 1"
            )
        return layers


def _kinds(inputs: ModelInputs) -> list[str]:
    """The kind of every prompt position of row 0 ("other" for positions in no mask, e.g. <s>)."""
    kinds = ["other"] * inputs.seq_len
    for kind, mask in inputs.masks.items():
        row = mask[0] if mask.ndim == 2 else mask
        for index in torch.nonzero(row, as_tuple=False).flatten().tolist():
            kinds[index] = kind
    return kinds


def decodes_batches(adapter: VLAAdapter) -> bool:
    """Whether ``adapter`` builds batched inputs and decodes them as given (the tiny VLA)."""
    return callable(getattr(adapter, "act_inputs", None)) and callable(getattr(adapter, "build_batch_inputs", None))


class RowBatch:
    """Rows that run as one call: a batch where the adapter decodes built inputs (``act_inputs``,
    the tiny VLA), else one row. Every row shares one instruction, so positions are alike."""

    def __init__(self, adapter: VLAAdapter, sides: Sequence[Side], n_tokens: int = 1) -> None:
        self.adapter, self.sides, self.n_tokens = adapter, list(sides), n_tokens
        self.batched = decodes_batches(adapter)
        self.acts = bool(adapter.action_token_ids())
        if len({s.instruction for s in self.sides}) != 1 or (len(self.sides) > 1 and not self.batched):
            raise PatchingError(
                f"a row batch holds one instruction (and one row unless {adapter.name} "
                f"decodes batches); got {len(self.sides)} rows"
            )
        if self.batched:
            self.inputs = adapter.build_batch_inputs(
                [s.instruction for s in self.sides], [s.observation for s in self.sides]
            )
        else:
            self.inputs = adapter.build_inputs(self.sides[0].instruction, self.sides[0].observation)
        self.kinds = _kinds(self.inputs)

    def __len__(self) -> int:
        return len(self.sides)

    def decode(self) -> np.ndarray | None:
        """Greedy decoding under whatever hooks are active: actions ``(n, 7)``, None for a text model."""
        if self.batched:
            return np.asarray(self.adapter.act_inputs(self.inputs), dtype=np.float64)
        side = self.sides[0]
        if self.acts:
            return np.asarray(self.adapter.act(side.observation, side.instruction), dtype=np.float64)[None]
        self.adapter.last_inputs = self.inputs
        self.adapter.greedy_decode(self.inputs, self.n_tokens)
        return None

    def tiled(self, copies: int) -> RowBatch:
        """The rows repeated ``copies`` times in one batch (copy j is rows ``j*n .. j*n + n - 1``)."""
        if copies == 1:
            return self
        if not self.batched:
            raise PatchingError(f"{self.adapter.name} decodes one row at a time; cannot run {copies} copies at once")
        out = copy.copy(self)
        out.sides = self.sides * copies
        i = self.inputs
        masks = {k: m.repeat(copies, 1) if m.ndim == 2 else m for k, m in i.masks.items()}
        out.inputs = ModelInputs(
            i.inputs_embeds.repeat(copies, 1, 1),
            i.attention_mask.repeat(copies, 1),
            i.input_ids.repeat(copies, 1),
            masks,
        )
        return out

    def token_text(self, position: int) -> str:
        ids = self.inputs.input_ids[0]
        token = int(ids[position]) if position < len(ids) else -1
        return self.adapter.describe_token(token).strip() if token >= 0 else ""


def row_batches(
    adapter: VLAAdapter, sides: Sequence[Side], batch_size: int, n_tokens: int = 1
) -> Iterator[tuple[list[int], RowBatch]]:
    """(indices into ``sides``, their RowBatch), grouping sides by instruction."""
    by_instruction: dict[str, list[int]] = {}
    for index, side in enumerate(sides):
        by_instruction.setdefault(side.instruction, []).append(index)
    size = batch_size if decodes_batches(adapter) else 1
    for indices in by_instruction.values():
        for start in range(0, len(indices), size):
            chunk = indices[start : start + size]
            yield chunk, RowBatch(adapter, [sides[i] for i in chunk], n_tokens)


# --------------------------------------------------------------------------------------------
# Decoding with logits
# --------------------------------------------------------------------------------------------
@dataclass
class Decoded:
    """One run of a RowBatch: the logits over the candidate ids at each decoded token ``[n, S, C]``
    and the actions ``(n, 7)`` (None for a text model)."""

    logits: torch.Tensor
    actions: np.ndarray | None

    @property
    def tokens(self) -> torch.Tensor:
        return self.logits.argmax(dim=-1)


def candidate_ids(adapter: VLAAdapter) -> torch.Tensor:
    """The ids greedy decoding chooses among: the action bins, else the whole vocabulary."""
    ids = adapter.action_token_ids()
    return torch.as_tensor(ids if ids else range(adapter.vocab_size), dtype=torch.long)


@torch.no_grad()
def decode(rows: RowBatch, candidates: torch.Tensor) -> Decoded:
    """Run ``rows`` and read each decoded token's logits off the last block's residual stream at the
    last position of every pass (final norm, then the unembedding), under any active hooks."""
    adapter = rows.adapter
    site = Site("resid", adapter.n_layers - 1)
    with capture(adapter, [site], positions="last", phase="every_step") as cap:
        actions = rows.decode()
    hidden = torch.cat([record.value for record in cap.for_site(site)], dim=1).float()  # [n, S, d]
    weights = adapter.unembedding()[candidates].float()
    logits = adapter.final_norm()(hidden.to(weights.dtype)).float() @ weights.T
    return Decoded(logits, actions)


@torch.no_grad()
def source_activations(
    rows: RowBatch, site_list: Sequence[Site], candidates: torch.Tensor
) -> tuple[Decoded, dict[Site, torch.Tensor]]:
    """A clean run and its activation at every site and position: ``[n, T + S - 1, W]`` per site."""
    with capture(rows.adapter, site_list, positions="all", phase="every_step") as cap:
        decoded = decode(rows, candidates)
    return decoded, {site: torch.cat([r.value for r in cap.for_site(site)], dim=1) for site in site_list}


@torch.no_grad()
def patched(
    rows: RowBatch, site: Site, columns: Sequence[Sequence[int]], source: torch.Tensor, candidates: torch.Tensor
) -> list[Decoded]:
    """``rows`` run once per column, with the activation at ``site`` and the column's absolute
    positions (prompt positions in the prefill, later ones in their decode step) replaced by
    ``source`` ``[n, T + S - 1, W]``. Where the adapter decodes batches, every column runs in one
    batch of ``len(columns)`` copies of the rows (one call: the per-pass overhead is paid once)."""
    n, tiled = len(rows), rows.tiled(len(columns))

    def patch(site_: Site, activation: torch.Tensor, selection: Any, info: Any) -> torch.Tensor | None:
        start, length, new = info.offset, int(activation.shape[1]), None
        for j, positions in enumerate(columns):
            inside = [p for p in positions if start <= p < start + length]
            if inside:
                new = activation.clone() if new is None else new
                new[j * n : (j + 1) * n, torch.as_tensor(inside) - start] = source[:, inside].to(new.dtype)
        return new

    with hook_sites(rows.adapter, [site], patch, positions="all", phase="every_step"):
        decoded = decode(tiled, candidates)
    return [
        Decoded(
            decoded.logits[j * n : (j + 1) * n],
            None if decoded.actions is None else decoded.actions[j * n : (j + 1) * n],
        )
        for j in range(len(columns))
    ]


def logit_difference(decoded: Decoded, tokens_a: torch.Tensor, tokens_b: torch.Tensor) -> np.ndarray:
    """Per row: the mean over decoded tokens of the logit of A's token minus that of B's."""
    la = decoded.logits.gather(-1, tokens_a[..., None])[..., 0]
    lb = decoded.logits.gather(-1, tokens_b[..., None])[..., 0]
    return (la - lb).mean(dim=-1).numpy().astype(np.float64)


# --------------------------------------------------------------------------------------------
# Columns
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ColumnKey:
    """A column: a group (``kind`` "group", ``name``) or one position (its kind and index within it)."""

    kind: str
    index: int = 0
    name: str = ""


def single_key(kinds: Sequence[str], position: int) -> ColumnKey:
    """The key of a prompt position: instruction words count from the end, other kinds from the start."""
    kind = kinds[position]
    same = [i for i, k in enumerate(kinds) if k == kind]
    if kind == "instruction":
        return ColumnKey(kind, same.index(position) - len(same))
    return ColumnKey(kind, same.index(position) if kind != "other" else position)


def column_positions(rows: RowBatch, n_steps: int, singles: bool) -> dict[ColumnKey, list[int]]:
    """Every column's absolute positions in ``rows``'s passes (``n_steps`` decoded tokens)."""
    kinds, prompt = rows.kinds, len(rows.kinds)
    fed_back = list(range(prompt, prompt + n_steps - 1))
    out = {ColumnKey("group", name=name): [] for name in GROUP_COLUMNS}
    out[ColumnKey("group", name="all")] = list(range(prompt)) + fed_back
    out[ColumnKey("group", name="prefill")] = list(range(prompt))
    out[ColumnKey("group", name="action")] = fed_back
    for kind in POSITION_KINDS[:-1]:
        out[ColumnKey("group", name=kind)] = [i for i, k in enumerate(kinds) if k == kind]
    out = {key: value for key, value in out.items() if value}
    if singles:
        out.update({single_key(kinds, i): [i] for i in range(prompt)})
        out.update({ColumnKey("action", k + 1): [p] for k, p in enumerate(fed_back)})
    return out


def _column_label(key: ColumnKey, texts: set[str], acts: bool) -> str:
    if key.kind == "group":
        return key.name
    if key.kind == "action":
        return f"{'a' if acts else 't'}{key.index}"
    if len(texts) == 1 and next(iter(texts)):
        return next(iter(texts))
    if key.kind == "state" and key.index == 0:
        return "state"
    return {"instruction": f"w{key.index}", "image": f"img{key.index}", "state": f"state{key.index}"}.get(
        key.kind, f"pos{key.index}"
    )


def order_columns(keys: Sequence[ColumnKey], first_kinds: Sequence[str]) -> list[ColumnKey]:
    """Groups first, then single positions in sequence order of the first prompt's kinds."""
    rank = {kind: r for r, kind in enumerate(dict.fromkeys(first_kinds))}
    rank["action"] = len(rank) + 1
    groups = [ColumnKey("group", name=name) for name in GROUP_COLUMNS if ColumnKey("group", name=name) in keys]
    singles = sorted((k for k in keys if k.kind != "group"), key=lambda k: (rank.get(k.kind, len(rank)), k.index))
    return groups + singles


# --------------------------------------------------------------------------------------------
# The patching run
# --------------------------------------------------------------------------------------------
@dataclass
class _Chunk:
    """Matching row batches of A and B for some pairs."""

    indices: list[int]
    a: RowBatch
    b: RowBatch


def _chunks(adapter: VLAAdapter, pairs: Sequence[ContrastPair], config: PatchConfig) -> list[_Chunk]:
    sides = [pair.b for pair in pairs]
    out = []
    by_pair: dict[tuple[str, str], list[int]] = {}
    for index, pair in enumerate(pairs):
        by_pair.setdefault((pair.a.instruction, pair.b.instruction), []).append(index)
    for members in by_pair.values():
        for local, b_rows in row_batches(adapter, [sides[i] for i in members], config.batch_size, config.n_tokens):
            indices = [members[i] for i in local]
            a_rows = RowBatch(adapter, [pairs[i].a for i in indices], config.n_tokens)
            _check_alike(a_rows, b_rows)
            out.append(_Chunk(indices, a_rows, b_rows))
    return out


def _check_alike(a: RowBatch, b: RowBatch) -> None:
    if a.kinds != b.kinds:
        counts = lambda rows: {k: rows.kinds.count(k) for k in dict.fromkeys(rows.kinds)}  # noqa: E731
        raise PatchingError(
            f"A {a.sides[0].instruction!r} and B {b.sides[0].instruction!r} have different position layouts "
            f"(A {counts(a)}, B {counts(b)}); patching needs prompts with the same positions: pick instructions "
            "with as many tokens"
        )


@dataclass
class PatchResult:
    """Per-observation outcomes: ``ld`` ``[site, layer, column, N]`` and ``actions`` ``[..., N, 7]``
    (NaN where a column does not exist for a row), with the clean runs' references."""

    sites: list[str]
    layers: list[int]
    columns: list[ColumnKey]
    labels: list[str]
    ld: np.ndarray
    actions: np.ndarray | None
    clean: dict[str, np.ndarray]
    groups: list[str]
    instructions: dict[str, list[str]] = field(default_factory=dict)
    seconds: float = 0.0


def _pair_text(chunk: _Chunk, position: int) -> str:
    """B's token at a position, or "B>A" where A's differs (the contrast's own words)."""
    b, a = chunk.b.token_text(position), chunk.a.token_text(position)
    return b if a == b else f"{b}>{a}"


def _layout(chunks: Sequence[_Chunk], n_steps: int, config: PatchConfig) -> tuple[list[ColumnKey], list[str]]:
    texts: dict[ColumnKey, set[str]] = {}
    for chunk in chunks:
        for key, positions in column_positions(chunk.b, n_steps, config.singles).items():
            texts.setdefault(key, set()).add(_pair_text(chunk, positions[0]) if key.kind != "group" else "")
    keys = order_columns(list(texts), chunks[0].b.kinds)
    acts = chunks[0].b.acts
    return keys, [_column_label(key, texts[key], acts) for key in keys]


def patch_contrast(
    adapter: VLAAdapter,
    pairs: Sequence[ContrastPair],
    config: PatchConfig | None = None,
    progress: Callable[[int, int], object] | None = None,
) -> PatchResult:
    """Patch every site, layer and column of ``pairs`` (B runs with A's activation at one place).
    ``progress(done, total)`` is called after each patched run."""
    config = config or PatchConfig()
    layers = config.check(adapter)
    if not pairs:
        raise PatchingError("no contrast pairs to patch: expected at least one observation")
    started = time.perf_counter()
    candidates = candidate_ids(adapter)
    chunks = _chunks(adapter, pairs, config)
    site_of = {(name, layer): Site(PATCH_SITES[name], layer) for name in config.sites for layer in layers}
    sources, cleans = [], []
    for chunk in chunks:
        decoded_a, source = source_activations(chunk.a, list(site_of.values()), candidates)
        sources.append(source)
        cleans.append((decoded_a, decode(chunk.b, candidates)))
    n_steps = int(cleans[0][0].logits.shape[1])
    keys, labels = _layout(chunks, n_steps, config)
    result = _empty_result(config, layers, keys, labels, pairs, cleans[0][0].actions is not None)
    total = sum(len(column_positions(c.b, n_steps, config.singles)) for c in chunks) * len(site_of)
    done = 0
    for chunk, source, (clean_a, clean_b) in zip(chunks, sources, cleans):
        _record_clean(result, chunk.indices, clean_a, clean_b)
        positions = column_positions(chunk.b, n_steps, config.singles)
        present = [(c, key) for c, key in enumerate(keys) if key in positions]
        width = max(1, config.batch_size // len(chunk.b)) if chunk.b.batched else 1
        for (s, name), (l, layer) in _site_layers(config.sites, layers):
            site = site_of[(name, layer)]
            for start in range(0, len(present), width):
                group = present[start : start + width]
                runs = patched(chunk.b, site, [positions[key] for _, key in group], source[site], candidates)
                for (c, _), run in zip(group, runs):
                    _record_run(result, (s, l, c), chunk.indices, run, clean_a, clean_b)
                done += len(group)
                if progress is not None:
                    progress(done, total)
    result.seconds = time.perf_counter() - started
    return result


def _site_layers(sites: Sequence[str], layers: Sequence[int]) -> Iterator[tuple[tuple[int, str], tuple[int, int]]]:
    for s, name in enumerate(sites):
        for l, layer in enumerate(layers):
            yield (s, name), (l, layer)


def _empty_result(
    config: PatchConfig,
    layers: list[int],
    keys: list[ColumnKey],
    labels: list[str],
    pairs: Sequence[ContrastPair],
    acts: bool,
) -> PatchResult:
    n, shape = len(pairs), (len(config.sites), len(layers), len(keys))
    clean = {"ld_a": np.full(n, np.nan), "ld_b": np.full(n, np.nan)}
    if acts:
        clean.update(action_a=np.full((n, 7), np.nan), action_b=np.full((n, 7), np.nan))
    groups = [pair.group or str(i) for i, pair in enumerate(pairs)]
    instructions = {"a": sorted({p.a.instruction for p in pairs}), "b": sorted({p.b.instruction for p in pairs})}
    return PatchResult(
        list(config.sites),
        layers,
        keys,
        labels,
        np.full((*shape, n), np.nan),
        np.full((*shape, n, 7), np.nan) if acts else None,
        clean,
        groups,
        instructions,
    )


def _record_clean(result: PatchResult, rows: list[int], clean_a: Decoded, clean_b: Decoded) -> None:
    result.clean["ld_a"][rows] = logit_difference(clean_a, clean_a.tokens, clean_b.tokens)
    result.clean["ld_b"][rows] = logit_difference(clean_b, clean_a.tokens, clean_b.tokens)
    if result.actions is not None:
        result.clean["action_a"][rows] = clean_a.actions
        result.clean["action_b"][rows] = clean_b.actions


def _record_run(
    result: PatchResult, cell: tuple[int, int, int], rows: list[int], run: Decoded, clean_a: Decoded, clean_b: Decoded
) -> None:
    result.ld[(*cell, rows)] = logit_difference(run, clean_a.tokens, clean_b.tokens)
    if result.actions is not None:
        result.actions[(*cell, rows)] = run.actions


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------
def metric_terms(
    result: PatchResult, metric: str, ld: np.ndarray, actions: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-observation numerator and denominator of ``metric`` for one cell (None: not defined)."""
    clean = result.clean
    ones = np.ones_like(ld)
    if metric == "logit_diff":
        return ld, ones
    if metric == "logit_recovered":
        return ld - clean["ld_b"], clean["ld_a"] - clean["ld_b"]
    if actions is None:
        return None
    a, b = clean["action_a"], clean["action_b"]
    if metric == "action_shift":
        return np.linalg.norm(actions - b, axis=1), ones
    if metric == "action_recovered":
        return ((actions - b) * (a - b)).sum(axis=1), ((a - b) ** 2).sum(axis=1)
    speed = lambda x: np.linalg.norm(x[:, :3], axis=1)  # noqa: E731
    return speed(actions) - speed(b), speed(a) - speed(b)


def pooled(num: np.ndarray, den: np.ndarray, groups: Sequence[str], seed: int, resamples: int) -> dict[str, Any]:
    """``sum(num) / sum(den)`` over the rows where both are finite, with a cluster-bootstrap 95 % interval."""
    keep = np.isfinite(num) & np.isfinite(den)
    total = float(den[keep].sum())
    if not keep.any() or abs(total) < 1e-12:
        return {"mean": None, "ci95": None, "n": int(keep.sum())}
    low, high = cluster_bootstrap_ratio_ci(num[keep], den[keep], np.asarray(groups)[keep], seed, resamples)
    ci = None if math.isnan(low) else [low, high]
    return {"mean": float(num[keep].sum()) / total, "ci95": ci, "n": int(keep.sum())}


def summarize(result: PatchResult, config: PatchConfig) -> dict[str, Any]:
    """metric -> site -> layer rows of column cells ``{mean, ci95, n}``, and the clean references."""
    cells: dict[str, Any] = {}
    for metric in METRICS:
        if result.actions is None and not metric.startswith("logit"):
            continue
        cells[metric] = {
            site: [
                [_cell(result, metric, (s, l, c), config) for c in range(len(result.columns))]
                for l in range(len(result.layers))
            ]
            for s, site in enumerate(result.sites)
        }
    return {"cells": cells, "clean": _clean_summary(result, config)}


def _cell(result: PatchResult, metric: str, cell: tuple[int, int, int], config: PatchConfig) -> dict[str, Any]:
    actions = None if result.actions is None else result.actions[cell]
    num, den = metric_terms(result, metric, result.ld[cell], actions)
    return pooled(num, den, result.groups, config.seed, config.resamples)


def _clean_summary(result: PatchResult, config: PatchConfig) -> dict[str, Any]:
    ones = np.ones(len(result.groups))
    stat = lambda values: pooled(values, ones, result.groups, config.seed, config.resamples)  # noqa: E731
    out = {"logit_diff_a": stat(result.clean["ld_a"]), "logit_diff_b": stat(result.clean["ld_b"])}
    if result.actions is not None:
        a, b = result.clean["action_a"], result.clean["action_b"]
        out["action_gap"] = stat(np.linalg.norm(a - b, axis=1))
        out["translation_a"] = stat(np.linalg.norm(a[:, :3], axis=1))
        out["translation_b"] = stat(np.linalg.norm(b[:, :3], axis=1))
        out["tokens_differ"] = float(np.mean(np.any(a != b, axis=1)))
    return out


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------
def write_patching(
    result: PatchResult, config: PatchConfig, out: Path | str, extra: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """``out/patching.json`` (cells with intervals) and ``out/patching.png`` (the heatmaps)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(result, config)
    report = {
        "format": FORMAT,
        "instructions": result.instructions,
        "observations": len(result.groups),
        "bootstrap": {
            "unit": "group",
            "groups": len(set(result.groups)),
            "resamples": config.resamples,
            "seed": config.seed,
        },
        "sites": result.sites,
        "layers": result.layers,
        "columns": result.labels,
        "column_keys": [vars(key) for key in result.columns],
        "seconds": round(result.seconds, 2),
        **summary,
        **dict(extra or {}),
        "provenance": provenance(
            config={k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in vars(config).items()}
        ),
    }
    write_json_atomic(out / PATCH_JSON, report)
    plot_patching(report, out / PATCH_PNG)
    return report


def plot_patching(
    report: Mapping[str, Any], path: Path | str, metrics: Sequence[str] = FIGURE_METRICS, title: str = ""
) -> Path:
    """One heatmap (layer x column) per recovered metric and site; a dot marks a 95 % interval
    that excludes 0. ``title`` heads each panel (e.g. the expert it shows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(m, s) for m in metrics if m in report["cells"] for s in report["sites"]]
    columns, layers = report["columns"], report["layers"]
    fig, axes = plt.subplots(
        len(panels),
        1,
        figsize=(max(6.0, 0.26 * len(columns) + 2), 1.0 + 0.45 * len(layers) * len(panels) + 0.5 * len(panels)),
        squeeze=False,
    )
    for ax, (metric, site) in zip(axes[:, 0], panels):
        grid = report["cells"][metric][site]
        values = np.array([[np.nan if c["mean"] is None else c["mean"] for c in row] for row in grid])
        image = ax.imshow(values, cmap="RdBu_r", vmin=-1, vmax=1, aspect="auto", interpolation="nearest")
        for (l, c), cell in np.ndenumerate(np.array(grid, dtype=object)):
            if cell["ci95"] is not None and (cell["ci95"][0] > 0 or cell["ci95"][1] < 0):
                ax.plot(c, l, marker=".", color="black", markersize=3)
        ax.set_yticks(range(len(layers)), [f"L{x}" for x in layers], fontsize=7)
        ax.set_xticks(range(len(columns)), columns, rotation=90, fontsize=6)
        ax.set_title(f"{title + ': ' if title else ''}{metric} - {site}", fontsize=8)
        fig.colorbar(image, ax=ax, fraction=0.02, pad=0.01)
    a, b = report["instructions"]["a"], report["instructions"]["b"]
    fig.suptitle(
        f"patching B {b[0]!r} with A {a[0]!r}{' (+ more)' if len(a) > 1 else ''}; "
        f"{report['observations']} observations",
        fontsize=8,
    )
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.3 / fig.get_figheight()))  # room for the suptitle
    return save_figure(fig, path, dpi=130)


def top_cells(report: Mapping[str, Any], metric: str, count: int = 8) -> list[dict[str, Any]]:
    """The ``count`` cells with the largest ``metric`` (site, layer, column, mean, ci95)."""
    rows = []
    for site, grid in report["cells"].get(metric, {}).items():
        for l, row in enumerate(grid):
            for c, cell in enumerate(row):
                if cell["mean"] is not None:
                    rows.append(
                        {
                            "site": site,
                            "layer": report["layers"][l],
                            "column": report["columns"][c],
                            "mean": cell["mean"],
                            "ci95": cell["ci95"],
                        }
                    )
    return sorted(rows, key=lambda r: -r["mean"])[:count]


def format_patching(report: Mapping[str, Any], count: int = 8) -> str:
    """A few lines for the terminal: the clean gap and the cells that recover most of it."""
    clean = report["clean"]
    lines = [
        f"{report['observations']} observations, {report['bootstrap']['groups']} bootstrap groups, "
        f"{report['seconds']:.1f} s"
    ]
    lines.append(f"clean logit diff A {clean['logit_diff_a']['mean']:+.3f}, B {clean['logit_diff_b']['mean']:+.3f}")
    if "action_gap" in clean:
        lines.append(
            f"clean |a_A - a_B| {clean['action_gap']['mean']:.4f}; |a[:3]| A {clean['translation_a']['mean']:.4f}"
            f", B {clean['translation_b']['mean']:.4f}"
        )
    metric = "translation_recovered" if "translation_recovered" in report["cells"] else "logit_recovered"
    lines.append(f"top cells by {metric}:")
    for row in top_cells(report, metric, count):
        ci = "" if row["ci95"] is None else f" [{row['ci95'][0]:+.2f}, {row['ci95'][1]:+.2f}]"
        lines.append(f"  {row['site']:<5} L{row['layer']} {row['column']:<12} {row['mean']:+.3f}{ci}")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Contrasts from demos
# --------------------------------------------------------------------------------------------
def _instruction(task: str, text: str | None, style: str | None) -> str:
    if text is not None:
        return text
    return instruction_for(task, style or "")


def demo_pairs(
    path: Path | str,
    a: str | None = None,
    b: str | None = None,
    a_style: str | None = None,
    b_style: str | None = None,
    stride: int = 10,
    max_demos: int | None = None,
    with_steps: bool = False,
) -> Any:
    """One pair per ``stride``-th frame of the demos at ``path`` (a file or a directory): the same
    observation under A and B, each a literal instruction (``a`` / ``b``) or the frame's task with a
    style (``a_style`` / ``b_style``, e.g. quickly / slowly). The bootstrap group is the episode.
    ``with_steps``: (pairs, each pair's (episode, step))."""
    if (a is None) == (a_style is None) or (b is None) == (b_style is None):
        raise PatchingError(
            f"give each side an instruction or a style, not both or neither: a {a!r}, a_style "
            f"{a_style!r}, b {b!r}, b_style {b_style!r}"
        )
    if stride < 1:
        raise PatchingError(f"stride must be at least 1; got {stride}")
    pairs, where = [], []
    for frame in demo_frames(path, stride):
        if max_demos is not None and frame.episode >= max_demos:
            break
        where.append((frame.episode, frame.step))
        pairs.append(
            ContrastPair(
                Side(_instruction(frame.task, a, a_style), frame.observation),
                Side(_instruction(frame.task, b, b_style), frame.observation),
                f"episode {frame.episode}",
            )
        )
    return (pairs, where) if with_steps else pairs
