"""FFN value vectors and their projection onto the vocabulary.

A value vector is what one FFN neuron adds to the residual stream per unit of activation: row i
of ``down_proj.weight.T`` (``adapter.value_vector_matrix(L)``). Neurons are numbered across layers
by the flat index ``layer * d_ffn + neuron`` (Häon et al.'s convention).

The projection is ``v @ unembedding.T`` (raw logits, no softmax; Häon et al.), optionally after
the model's final norm (``final_norm=True``, another reimplementation's choice). It streams
``batch_rows`` value vectors at a time, so memory is ``batch_rows x vocab`` logits, never
``N x vocab``: one layer of a 7B model is 11008 x 32064 logits (1.4 GB fp32) while a 2048-row
batch is 0.26 GB.

"Dominated by action tokens": more than ``threshold`` (default 0.5, i.e. more than half) of a
value vector's top-k tokens are action-bin tokens (``adapter.action_token_ids()``).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from interp.protocol import VLAAdapter
from vla_steer.errors import ModelError, VlaSteerError
from vla_steer.files import atomic_path, provenance, save_figure, write_json_atomic

DEFAULT_TOP_K = 10
#: Bytes of fp32 logits one projection batch may hold (batch_rows x vocab x 4).
LOGIT_BUDGET_BYTES = 256 * 2**20
DOMINATED_THRESHOLD = 0.5
TOP_TOKENS_FILE, TOP_TOKENS_TEXT, META_FILE = "top_tokens.jsonl", "top_tokens.txt", "meta.json"
ACTION_FRACTION_FILE, ACTION_FRACTION_FIGURE = "action_token_fraction.json", "action_token_fraction.png"


# ---- indexing -----------------------------------------------------------------------------
def flat_index(layer: int, neuron: int, d_ffn: int) -> int:
    return int(layer) * int(d_ffn) + int(neuron)


def split_flat_index(flat: int, d_ffn: int) -> tuple[int, int]:
    """``(layer, neuron)`` of a flat index."""
    return divmod(int(flat), int(d_ffn))


def check_layers(adapter: VLAAdapter, layers: Iterable[int] | None, group: str | None = None) -> list[int]:
    """The layers asked for (all when None), each checked against the group's depth."""
    spec = adapter.group(group)
    chosen = list(range(spec.n_layers)) if layers is None else [int(layer) for layer in layers]
    bad = [layer for layer in chosen if not 0 <= layer < spec.n_layers]
    if not chosen:
        raise ModelError(f"no layers chosen; group {spec.name!r} has layers 0..{spec.n_layers - 1}")
    if bad:
        raise ModelError(f"layer {bad[0]} out of range: group {spec.name!r} has layers 0..{spec.n_layers - 1}")
    return chosen


def value_vectors(
    adapter: VLAAdapter, layers: Iterable[int] | None = None, group: str | None = None
) -> Iterator[tuple[int, torch.Tensor]]:
    """``(layer, [d_ffn, d_model])`` per layer: detached views of the weights (do not modify)."""
    for layer in check_layers(adapter, layers, group):
        yield layer, adapter.value_vector_matrix(layer, group)


def all_value_vectors(
    adapter: VLAAdapter, layers: Iterable[int] | None = None, group: str | None = None
) -> torch.Tensor:
    """``[n_layers * d_ffn, d_model]``, row = flat index (a copy: only for models that fit)."""
    return torch.cat([vectors for _, vectors in value_vectors(adapter, layers, group)])


# ---- streaming projection -----------------------------------------------------------------
def default_batch_rows(vocab_size: int, budget_bytes: int = LOGIT_BUDGET_BYTES) -> int:
    return max(1, budget_bytes // (4 * int(vocab_size)))


@torch.no_grad()
def stream_topk(
    vectors: torch.Tensor,
    unembedding: torch.Tensor,
    k: int,
    batch_rows: int | None = None,
    transform: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-``k`` of ``transform(vectors) @ unembedding.T`` per row, ``batch_rows`` rows at a time.

    Returns ``(logits [N, k], token_ids [N, k])``, sorted by decreasing logit, on the inputs' device.
    """
    n, vocab = vectors.shape[0], unembedding.shape[0]
    if not 1 <= k <= vocab:
        raise VlaSteerError(f"top-k must lie in 1..{vocab} (the vocabulary size); got {k}")
    rows = batch_rows or default_batch_rows(vocab)
    values = torch.empty((n, k), dtype=unembedding.dtype, device=unembedding.device)
    indices = torch.empty((n, k), dtype=torch.long, device=unembedding.device)
    weight_t = unembedding.T
    # one logits buffer reused by every batch: no fresh batch x vocab allocation (and page faults) per batch
    buffer = torch.empty((min(rows, n), vocab), dtype=unembedding.dtype, device=unembedding.device)
    for start in range(0, n, rows):
        chunk = vectors[start : start + rows]
        chunk = transform(chunk) if transform is not None else chunk
        logits = torch.matmul(chunk.to(unembedding.dtype), weight_t, out=buffer[: len(chunk)])
        torch.topk(logits, k, dim=1, out=(values[start : start + rows], indices[start : start + rows]))
    return values, indices


@dataclass
class TopTokens:
    """Top-k vocabulary projection of value vectors; row r is neuron ``neuron[r]`` of layer ``layer[r]``."""

    layer: np.ndarray  # [N] int64
    neuron: np.ndarray  # [N] int64
    token_ids: np.ndarray  # [N, k] int64, by decreasing logit
    logits: np.ndarray  # [N, k] float32
    d_ffn: int
    final_norm: bool = False

    @property
    def flat_index(self) -> np.ndarray:
        return self.layer * self.d_ffn + self.neuron

    @property
    def top_k(self) -> int:
        return int(self.token_ids.shape[1])

    def __len__(self) -> int:
        return int(self.layer.shape[0])

    def subset(self, rows: np.ndarray) -> TopTokens:
        return TopTokens(
            self.layer[rows], self.neuron[rows], self.token_ids[rows], self.logits[rows], self.d_ffn, self.final_norm
        )


def project_value_vectors(
    adapter: VLAAdapter,
    top_k: int = DEFAULT_TOP_K,
    final_norm: bool = False,
    layers: Iterable[int] | None = None,
    group: str | None = None,
    batch_rows: int | None = None,
    progress: Callable[[int], object] | None = None,
) -> TopTokens:
    """Top-k tokens of every value vector of ``layers`` (all by default); ``progress(layer)`` after each."""
    unembedding = adapter.unembedding()
    transform = adapter.final_norm(group) if final_norm else None
    d_ffn = adapter.group(group).d_ffn
    parts: list[tuple[int, torch.Tensor, torch.Tensor]] = []
    for layer, vectors in value_vectors(adapter, layers, group):
        logits, ids = stream_topk(vectors.to(unembedding.device), unembedding, top_k, batch_rows, transform)
        parts.append((layer, logits.float().cpu(), ids.cpu()))
        if progress is not None:
            progress(layer)
    layer_col = np.concatenate([np.full(d_ffn, layer, dtype=np.int64) for layer, _, _ in parts])
    neuron_col = np.tile(np.arange(d_ffn, dtype=np.int64), len(parts))
    return TopTokens(
        layer_col,
        neuron_col,
        torch.cat([p[2] for p in parts]).numpy(),
        torch.cat([p[1] for p in parts]).numpy().astype(np.float32),
        d_ffn,
        final_norm,
    )


# ---- the action-token statistic -----------------------------------------------------------
def action_token_fraction(
    top: TopTokens, action_ids: Iterable[int], threshold: float = DOMINATED_THRESHOLD
) -> dict[str, Any]:
    """Per layer, the fraction of value vectors whose top-k holds more than ``threshold`` action tokens."""
    is_action = np.isin(top.token_ids, np.fromiter(action_ids, dtype=np.int64))
    dominated = is_action.mean(axis=1) > threshold
    per_layer = []
    for layer in np.unique(top.layer):
        rows = top.layer == layer
        per_layer.append(
            {
                "layer": int(layer),
                "neurons": int(rows.sum()),
                "dominated": int(dominated[rows].sum()),
                "fraction": float(dominated[rows].mean()),
            }
        )
    return {
        "definition": f"a value vector is dominated by action tokens when more than {threshold:g} of its "
        f"top-{top.top_k} tokens (raw logits{', after the final norm' if top.final_norm else ''}) "
        "are action-bin tokens",
        "top_k": top.top_k,
        "threshold": threshold,
        "final_norm": top.final_norm,
        "overall_fraction": float(dominated.mean()) if len(top) else float("nan"),
        "mean_action_share": float(is_action.mean()) if len(top) else float("nan"),
        "per_layer": per_layer,
    }


def plot_action_fraction(stats: dict[str, Any], path: Path | str, title: str = "") -> Path:
    """A bar chart of the per-layer fraction, written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    layers = [row["layer"] for row in stats["per_layer"]]
    fractions = [row["fraction"] for row in stats["per_layer"]]
    fig, ax = plt.subplots(figsize=(max(4.5, 0.25 * len(layers) + 2), 3.4))
    ax.bar(layers, fractions, color="#4C72B0")
    ax.axhline(
        stats["overall_fraction"], color="#C44E52", ls="--", lw=1, label=f"overall {stats['overall_fraction']:.2f}"
    )
    ax.set(xlabel="layer", ylabel="fraction of value vectors", ylim=(0, 1), xticks=layers)
    # Two lines: on one, the default title is wider than a 4-layer figure and was cut off.
    ax.set_title(
        title
        or f"value vectors dominated by action tokens\n(more than {stats['threshold']:.0%} of "
        f"the top-{stats['top_k']} tokens are action bins)",
        fontsize=10,
    )
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


# ---- files --------------------------------------------------------------------------------
def token_strings(adapter: VLAAdapter, token_ids: np.ndarray) -> dict[int, str]:
    """``describe_token`` of each distinct id (action bins as values), computed once per id."""
    return {int(i): adapter.describe_token(int(i)) for i in np.unique(token_ids)}


def _text_line(layer: int, neuron: int, flat: int, tokens: Sequence[str], logits: Sequence[float]) -> str:
    shown = " | ".join(f"{tok!r} {logit:+.2f}" for tok, logit in zip(tokens, logits))
    return f"L{layer:<3d} N{neuron:<6d} #{flat:<8d} {shown}"


def write_top_tokens(top: TopTokens, adapter: VLAAdapter, out_dir: Path | str) -> tuple[Path, Path]:
    """``top_tokens.jsonl`` (one object per value vector) and a readable ``top_tokens.txt``."""
    out_dir = Path(out_dir)
    strings = token_strings(adapter, top.token_ids)
    flats = top.flat_index
    jsonl, text = out_dir / TOP_TOKENS_FILE, out_dir / TOP_TOKENS_TEXT
    with (
        atomic_path(jsonl) as tmp_json,
        atomic_path(text) as tmp_text,
        open(tmp_json, "w") as fj,
        open(tmp_text, "w") as ft,
    ):
        ft.write(
            f"# top-{top.top_k} tokens of each FFN value vector (raw logits"
            f"{', after the final norm' if top.final_norm else ''}); L layer, N neuron, # flat index\n"
        )
        for row in range(len(top)):
            ids = top.token_ids[row].tolist()
            tokens = [strings[i] for i in ids]
            logits = [round(float(x), 5) for x in top.logits[row]]
            layer, neuron, flat = int(top.layer[row]), int(top.neuron[row]), int(flats[row])
            fj.write(
                json.dumps(
                    {
                        "flat_index": flat,
                        "layer": layer,
                        "neuron": neuron,
                        "token_ids": ids,
                        "tokens": tokens,
                        "logits": logits,
                    },
                    ensure_ascii=False,
                )
                + "\n"
            )
            ft.write(_text_line(layer, neuron, flat, tokens, logits) + "\n")
    return jsonl, text


def model_summary(adapter: VLAAdapter, source: str | Path | None = None, group: str | None = None) -> dict[str, Any]:
    """What identifies a model for the files made from it."""
    spec = adapter.group(group)
    return {
        "source": str(source) if source is not None else type(adapter.module).__name__,
        "adapter": adapter.name,
        "group": spec.name,
        "n_layers": spec.n_layers,
        "d_model": spec.d_model,
        "d_ffn": spec.d_ffn,
        "vocab_size": adapter.vocab_size,
    }


def read_top_tokens(directory: Path | str) -> TopTokens:
    """A :class:`TopTokens` back from ``write_value_vector_report``'s directory."""
    directory = Path(directory)
    meta_path, jsonl = directory / META_FILE, directory / TOP_TOKENS_FILE
    for path in (meta_path, jsonl):
        if not path.is_file():
            raise VlaSteerError(f"{path} is missing: expected the output directory of `vla-steer value-vectors`")
    try:
        meta = json.loads(meta_path.read_text())
        rows = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
        return TopTokens(
            np.array([r["layer"] for r in rows], dtype=np.int64),
            np.array([r["neuron"] for r in rows], dtype=np.int64),
            np.array([r["token_ids"] for r in rows], dtype=np.int64),
            np.array([r["logits"] for r in rows], dtype=np.float32),
            int(meta["model"]["d_ffn"]),
            bool(meta["final_norm"]),
        )
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise VlaSteerError(f"{directory}: malformed {META_FILE} or {TOP_TOKENS_FILE}: {err!r}") from err


def write_value_vector_report(
    adapter: VLAAdapter,
    out_dir: Path | str,
    top_k: int = DEFAULT_TOP_K,
    final_norm: bool = False,
    layers: Iterable[int] | None = None,
    group: str | None = None,
    source: str | Path | None = None,
    threshold: float = DOMINATED_THRESHOLD,
    figure: bool = True,
    progress: Callable[[int], object] | None = None,
) -> dict[str, Any]:
    """Project, then write top_tokens.jsonl / .txt, action_token_fraction.json (+ .png) and meta.json.

    Returns the action-token statistic."""
    out_dir = Path(out_dir)
    top = project_value_vectors(adapter, top_k, final_norm, layers, group, progress=progress)
    write_top_tokens(top, adapter, out_dir)
    config = {
        "top_k": top_k,
        "final_norm": final_norm,
        "layers": sorted(set(top.layer.tolist())),
        "group": adapter.group(group).name,
        "threshold": threshold,
    }
    meta = {
        "model": model_summary(adapter, source, group),
        "final_norm": final_norm,
        "top_k": top_k,
        "provenance": provenance(config=config),
    }
    write_json_atomic(out_dir / META_FILE, meta)
    stats = {**action_token_fraction(top, adapter.action_token_ids(), threshold), "model": meta["model"]}
    write_json_atomic(out_dir / ACTION_FRACTION_FILE, stats)
    if figure:
        plot_action_fraction(stats, out_dir / ACTION_FRACTION_FIGURE)
    return stats
