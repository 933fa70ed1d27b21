"""The adapter protocol every analysis talks to, and the shared machinery behind it.

An adapter wraps an already-built ``nn.Module`` (plus its tokenizer) and answers, in one
vocabulary, the questions the toolkit asks of any model:

structure
    ``layer_groups`` (name -> :class:`LayerGroup`; the first is the default), ``n_layers``,
    ``d_model``, ``d_ffn`` (of the default group), ``block(layer, group)`` (a decoder layer: its
    output is the residual stream after block ``layer``), ``down_proj(layer, group)`` (the FFN
    output projection: its INPUT is the FFN activation), ``value_vector_matrix(layer, group)``
    (``[d_ffn, d_model]``, one value vector per row, Linear or GPT-2 Conv1D alike),
    ``final_norm(group)``, ``unembedding()`` / ``input_embedding()`` (``[vocab, d_model]``),
    ``tokenizer``, ``vocab_size``, ``action_token_ids()``, ``describe_token(id)``,
    ``module_paths()`` (resolved dotted paths, for printing).
positions
    ``build_inputs(instruction, observation)`` -> :class:`ModelInputs` (the decoder's input
    embeddings for one forward pass plus boolean masks over its token positions) and
    ``forward(inputs)`` -> logits. ``last_inputs`` is the ModelInputs built most recently and
    ``decoder`` the module one forward pass runs through: :mod:`interp.hooks` reads both to tell
    a prefill from a KV-cache decode step and to resolve named positions inside ``act()``. An
    adapter whose ``act()`` does not go through ``build_inputs`` sets ``last_inputs`` itself
    before its prefill.
acting
    ``act(observation, instruction)`` -> ``np.ndarray`` of shape ``(7,)``, or a
    :class:`ModelError` saying what is needed where the model cannot act.

A concrete adapter is mostly declarative: it names candidate dotted paths (class attributes
``LAYOUTS``, ``DECODER``, ``INPUT_EMBEDDING``, ``UNEMBEDDING``), says how a prompt is split into
position segments (``_segments``), and implements ``act``. Paths are resolved once, at
construction, so a module with the wrong layout fails immediately with a message that lists the
paths looked for and what was found instead.

Batch size is 1 throughout: the analyses capture one episode step at a time.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from interp.hf_compat import (
    call_forward,
    decoder_input_embeds,
    first_layer_embeds,
    output_cache,
)
from vla_steer.errors import ModelError, check_prompt_length

#: The position kinds a mask may name. Adapters emit only those that apply to them.
POSITION_KINDS: tuple[str, ...] = ("instruction", "image", "state", "action")


# --------------------------------------------------------------------------------------------
# Module-path resolution
# --------------------------------------------------------------------------------------------
def get_path(root: nn.Module, path: str) -> Any | None:
    """Follow a dotted path (integer parts index a ModuleList); None where any step is missing.

    A step whose value is None counts as missing: lerobot sets unused parts (the action expert's
    token embedding, for instance) to None rather than deleting them.
    """
    obj: Any = root
    for part in path.split(".") if path else []:
        if part.isdigit() and isinstance(obj, (nn.ModuleList, nn.Sequential, list, tuple)):
            index = int(part)
            obj = obj[index] if index < len(obj) else None
        else:
            obj = getattr(obj, part, None)
        if obj is None:
            return None
    return obj


def _nearest_parent(root: nn.Module, path: str) -> tuple[str, Any]:
    """The longest existing prefix of ``path`` and the object found there."""
    parts = path.split(".")
    for cut in range(len(parts) - 1, -1, -1):
        prefix = ".".join(parts[:cut])
        obj = get_path(root, prefix)
        if obj is not None:
            return prefix, obj
    return "", root


def _children_summary(obj: Any) -> str:
    if isinstance(obj, nn.Module):
        names = [name for name, _ in obj.named_children()]
        return f"{type(obj).__name__} with children [{', '.join(names) or 'none'}]"
    return type(obj).__name__


def layout_error(root: nn.Module, candidates: Sequence[str], what: str) -> ModelError:
    """A ModelError listing the paths looked for and what exists at the nearest parent."""
    if not candidates:
        return ModelError(f"{type(root).__name__}: no candidate paths declared for the {what}")
    prefix, obj = max((_nearest_parent(root, c) for c in candidates), key=lambda p: len(p[0]))
    where = f"'{prefix}'" if prefix else "the root"
    return ModelError(
        f"{type(root).__name__} has no {what}: looked for {', '.join(repr(c) for c in candidates)}; "
        f"found at {where}: {_children_summary(obj)}"
    )


def resolve_path(root: nn.Module, candidates: Sequence[str], what: str = "module") -> tuple[str, Any]:
    """Return ``(path, object)`` for the first candidate dotted path that exists on ``root``.

    Raises ModelError naming every candidate and the children of the nearest existing parent.
    """
    for path in candidates:
        obj = get_path(root, path)
        if obj is not None:
            return path, obj
    raise layout_error(root, candidates, what)


# --------------------------------------------------------------------------------------------
# Layer groups
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GroupLayout:
    """Where one stack of decoder layers lives, as candidate dotted paths (first match wins).

    ``layers`` points at the ModuleList of blocks (from the adapter's root module);
    ``down_proj`` is relative to one block; ``final_norm`` is from the root (may be empty).
    """

    layers: tuple[str, ...]
    down_proj: tuple[str, ...] = ("mlp.down_proj",)
    final_norm: tuple[str, ...] = ()


@dataclass(frozen=True)
class LayerGroup:
    """One resolved stack of decoder layers (pi0.5 has two: knowledge and action experts)."""

    name: str
    layers_path: str
    down_proj_path: str
    final_norm_path: str | None
    n_layers: int
    d_model: int
    d_ffn: int

    @property
    def layers(self) -> list[int]:
        return list(range(self.n_layers))

    def residual_hook(self, layer: int) -> str:
        """The module name of the residual after block ``layer``, as activation stores and SAE
        cfg.json files record it (``hook_name``): it names the layer group as well as the layer."""
        return f"{self.layers_path}.{layer}.output"


def value_vectors_of(down_proj: nn.Module) -> torch.Tensor:
    """``[d_ffn, d_model]``: row i is what FFN neuron i adds to the residual stream.

    nn.Linear stores ``[d_model, d_ffn]`` (so transpose); GPT-2's Conv1D stores ``[d_ffn, d_model]``
    already (its forward is ``x @ W + b``).
    """
    if isinstance(down_proj, nn.Linear):
        return down_proj.weight.detach().T
    if hasattr(down_proj, "nf") and getattr(down_proj, "weight", None) is not None:  # HF Conv1D
        return down_proj.weight.detach()
    raise ModelError(f"FFN output projection is a {type(down_proj).__name__}; expected nn.Linear or Conv1D")


# --------------------------------------------------------------------------------------------
# OpenVLA-style action tokens and normalisation
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ActionTokenCodec:
    """OpenVLA's action tokenizer, reusable by any model that emits action-bin tokens.

    Each normalised action value in ``[low, high]`` is discretised by ``np.digitize`` over
    ``n_bins`` uniform bin edges (giving 1..n_bins) and emitted as ``vocab_end - digit``, so the
    action tokens are the ``n_bins`` ids just below ``vocab_end`` (OpenVLA: 31744..31999, the
    tail of Llama's 32000-token base vocabulary). Decoding follows OpenVLA's ``predict_action``:
    ``clip(vocab_end - id - 1, 0, n_bins - 2)`` indexes the ``n_bins - 1`` bin centres.
    """

    vocab_end: int = 32000
    n_bins: int = 256
    low: float = -1.0
    high: float = 1.0

    @property
    def bins(self) -> np.ndarray:
        return np.linspace(self.low, self.high, self.n_bins)

    @property
    def bin_centers(self) -> np.ndarray:
        bins = self.bins
        return (bins[:-1] + bins[1:]) / 2.0

    @property
    def token_ids(self) -> range:
        return range(self.vocab_end - self.n_bins, self.vocab_end)

    def encode(self, normalized: np.ndarray) -> np.ndarray:
        clipped = np.clip(np.asarray(normalized, dtype=np.float64), self.low, self.high)
        return self.vocab_end - np.digitize(clipped, self.bins)

    def bin_index(self, token_ids: np.ndarray | int) -> np.ndarray:
        digit = self.vocab_end - np.asarray(token_ids, dtype=np.int64)
        return np.clip(digit - 1, 0, self.n_bins - 2)

    def decode(self, token_ids: np.ndarray | int) -> np.ndarray:
        return self.bin_centers[self.bin_index(token_ids)]


@dataclass(frozen=True)
class ActionNormStats:
    """OpenVLA's per-dimension action statistics: 1st / 99th percentiles and a mask of the
    dimensions that are normalised (the gripper usually is not)."""

    q01: np.ndarray
    q99: np.ndarray
    mask: np.ndarray

    @classmethod
    def from_mapping(cls, stats: Mapping[str, Any]) -> ActionNormStats:
        """From ``{"q01": [...], "q99": [...], "mask"?: [...]}`` (OpenVLA's ``norm_stats[key]["action"]``)."""
        missing = [k for k in ("q01", "q99") if k not in stats]
        if missing:
            raise ModelError(f"action norm stats lack {', '.join(missing)}; found keys {sorted(stats)}")
        q01 = np.asarray(stats["q01"], dtype=np.float64)
        q99 = np.asarray(stats["q99"], dtype=np.float64)
        mask = np.asarray(stats.get("mask", np.ones_like(q01, dtype=bool)), dtype=bool)
        if not (q01.shape == q99.shape == mask.shape):
            raise ModelError(f"action norm stats shapes differ: q01 {q01.shape}, q99 {q99.shape}, mask {mask.shape}")
        return cls(q01, q99, mask)

    def unnormalize(self, normalized: np.ndarray) -> np.ndarray:
        scaled = 0.5 * (normalized + 1.0) * (self.q99 - self.q01) + self.q01
        return np.where(self.mask, scaled, normalized)

    def normalize(self, action: np.ndarray) -> np.ndarray:
        span = np.where(self.q99 > self.q01, self.q99 - self.q01, 1.0)
        scaled = np.clip(2.0 * (np.asarray(action) - self.q01) / span - 1.0, -1.0, 1.0)
        return np.where(self.mask, scaled, action)


# --------------------------------------------------------------------------------------------
# Inputs of one forward pass
# --------------------------------------------------------------------------------------------
@dataclass
class ModelInputs:
    """The inputs of one decoder forward pass (batch size 1) and what each position holds.

    ``inputs_embeds``: float ``[1, T, d_model]``, the sequence the decoder blocks see (image
    features already spliced in), so ``block(L)``'s output is ``[1, T, d_model]``.
    ``attention_mask``: long ``[1, T]`` of ones.
    ``input_ids``: long ``[1, T]``, the token id at each text position and -1 at positions that
    hold no token (image patches, a projected state).
    ``masks``: kind -> bool ``[T]`` for the kinds in :data:`POSITION_KINDS` that apply.
    """

    inputs_embeds: torch.Tensor
    attention_mask: torch.Tensor
    input_ids: torch.Tensor
    masks: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def seq_len(self) -> int:
        return int(self.inputs_embeds.shape[1])

    def mask(self, kind: str) -> torch.Tensor:
        if kind not in self.masks:
            raise ModelError(f"no {kind!r} positions in this input; it has {sorted(self.masks)}")
        return self.masks[kind]

    def positions(self, kind: str) -> torch.Tensor:
        """The indices (long ``[n]``) of the positions of one kind."""
        return torch.nonzero(self.mask(kind), as_tuple=False).flatten()


@dataclass
class Segment:
    """A run of consecutive positions of one kind: token ids, or precomputed embeddings."""

    kind: str
    token_ids: list[int] | None = None
    embeds: torch.Tensor | None = None  # [1, n, d_model]


# --------------------------------------------------------------------------------------------
# The protocol
# --------------------------------------------------------------------------------------------
class VLAAdapter(ABC):
    """Abstract adapter. Subclasses set the class attributes below and implement ``_segments``
    and ``act``; everything else is shared.

    ``LAYOUTS``: group name -> :class:`GroupLayout`; the first entry is the default group.
    ``DECODER``: candidate paths to the default group's decoder stack, a module that maps
    ``inputs_embeds`` to ``last_hidden_state`` (final norm applied) with a KV cache.
    ``INPUT_EMBEDDING`` / ``UNEMBEDDING``: candidate paths to the token embedding and the LM head
    (or, for tied models, the embedding as a last resort).
    """

    name: ClassVar[str] = "abstract"
    LAYOUTS: ClassVar[dict[str, GroupLayout]] = {}
    DECODER: ClassVar[tuple[str, ...]] = ()
    INPUT_EMBEDDING: ClassVar[tuple[str, ...]] = ()
    UNEMBEDDING: ClassVar[tuple[str, ...]] = ()

    def __init__(self, module: nn.Module, tokenizer: Any = None) -> None:
        if not isinstance(module, nn.Module):
            raise ModelError(f"{type(self).__name__} needs a torch nn.Module, got {type(module).__name__}")
        self.module = module
        self.tokenizer = tokenizer
        self.action_codec: ActionTokenCodec | None = None
        self.last_inputs: ModelInputs | None = None
        self._groups = {name: self._resolve_group(name, lay) for name, lay in self.LAYOUTS.items()}
        self._decoder_path, self._decoder = resolve_path(module, self.DECODER, "decoder stack")
        self._embedding_path, self._embedding = resolve_path(module, self.INPUT_EMBEDDING, "token embedding")
        self._unembedding_path, self._unembedding = resolve_path(module, self.UNEMBEDDING, "LM head")

    # ---- structure --------------------------------------------------------------------------
    def _resolve_group(self, name: str, layout: GroupLayout) -> LayerGroup:
        layers_path, layers = resolve_path(self.module, layout.layers, f"{name} decoder layers")
        if not isinstance(layers, (nn.ModuleList, nn.Sequential)) or len(layers) == 0:
            raise ModelError(f"'{layers_path}' is a {type(layers).__name__}; expected a non-empty ModuleList")
        down_path, down = resolve_path(layers[0], layout.down_proj, f"FFN output projection in {layers_path}.0")
        norm_path = resolve_path(self.module, layout.final_norm, f"{name} final norm")[0] if layout.final_norm else None
        d_ffn, d_model = value_vectors_of(down).shape
        return LayerGroup(name, layers_path, down_path, norm_path, len(layers), int(d_model), int(d_ffn))

    @property
    def layer_groups(self) -> dict[str, LayerGroup]:
        return dict(self._groups)

    @property
    def default_group(self) -> str:
        return next(iter(self._groups))

    def group(self, group: str | None = None) -> LayerGroup:
        name = self.default_group if group is None else group
        if name not in self._groups:
            raise ModelError(f"{self.name} has no layer group {name!r}; it has {', '.join(self._groups)}")
        return self._groups[name]

    @property
    def decoder(self) -> nn.Module:
        """The default group's decoder stack: one call is one forward pass (prefill or decode step)."""
        return self._decoder

    @property
    def direct_pass_modules(self) -> tuple[nn.Module, ...]:
        """Modules besides ``decoder`` each call of which is one forward pass and which the
        model's own code calls as ``module.forward(...)``, past any module hook (lerobot's joint
        expert models: the prefix pass, then one pass per denoising step). :mod:`interp.hooks`
        follows them by wrapping their ``forward`` while a hook context is open. None by default."""
        return ()

    @property
    def n_layers(self) -> int:
        return self.group().n_layers

    @property
    def d_model(self) -> int:
        return self.group().d_model

    @property
    def d_ffn(self) -> int:
        return self.group().d_ffn

    def block(self, layer: int, group: str | None = None) -> nn.Module:
        """Decoder layer ``layer``; its output (first element, if a tuple) is the residual stream."""
        spec = self.group(group)
        if not 0 <= layer < spec.n_layers:
            raise ModelError(f"layer {layer} out of range: group {spec.name!r} has {spec.n_layers} layers")
        return get_path(self.module, spec.layers_path)[layer]

    def down_proj(self, layer: int, group: str | None = None) -> nn.Module:
        """The FFN output projection of one block: its input is the ``[.., d_ffn]`` activation."""
        return get_path(self.block(layer, group), self.group(group).down_proj_path)

    def value_vector_matrix(self, layer: int, group: str | None = None) -> torch.Tensor:
        """``[d_ffn, d_model]`` value vectors of one layer (a detached view: do not modify)."""
        return value_vectors_of(self.down_proj(layer, group))

    def final_norm(self, group: str | None = None) -> nn.Module:
        spec = self.group(group)
        if spec.final_norm_path is None:
            raise ModelError(f"{self.name} knows no final norm for group {spec.name!r}")
        return get_path(self.module, spec.final_norm_path)

    def unembedding(self) -> torch.Tensor:
        """``[vocab, d_model]`` LM-head weight (a detached view; tied models share the embedding)."""
        return self._unembedding.weight.detach()

    def input_embedding(self) -> torch.Tensor:
        """``[vocab, d_model]`` token-embedding weight (before any model-specific scaling)."""
        return self._embedding.weight.detach()

    @property
    def vocab_size(self) -> int:
        """Rows of the unembedding (the logits' width; may include padding ids)."""
        return int(self.unembedding().shape[0])

    def module_paths(self) -> dict[str, str]:
        """Resolved dotted paths; ``{i}`` stands for the layer index."""
        paths: dict[str, str] = {}
        for g in self._groups.values():
            paths[f"{g.name}.block"] = f"{g.layers_path}.{{i}}"
            paths[f"{g.name}.down_proj"] = f"{g.layers_path}.{{i}}.{g.down_proj_path}"
            if g.final_norm_path:
                paths[f"{g.name}.final_norm"] = g.final_norm_path
        paths["decoder"] = self._decoder_path
        paths["input_embedding"] = f"{self._embedding_path}.weight"
        paths["unembedding"] = f"{self._unembedding_path}.weight"
        return paths

    # ---- tokens -----------------------------------------------------------------------------
    def action_token_ids(self) -> list[int]:
        return list(self.action_codec.token_ids) if self.action_codec else []

    def describe_token(self, token_id: int) -> str:
        """Action-bin tokens as ``<act bin B = +0.123>``; other ids as their decoded text."""
        token_id = int(token_id)
        codec = self.action_codec
        if codec is not None and token_id in codec.token_ids:
            # The bin the token stands for (digit - 1, 0..n_bins-1: the first id is the top bin), not the
            # clipped index of the centre it decodes to (the top two bins share the last centre).
            return f"<act bin {codec.vocab_end - 1 - token_id} = {float(codec.decode(token_id)):+.3f}>"
        if self.tokenizer is None:
            return f"<id {token_id}>"
        return self.tokenizer.decode([token_id])

    def _require_tokenizer(self) -> Any:
        if self.tokenizer is None:
            raise ModelError(f"{self.name} adapter was built without a tokenizer; pass tokenizer=...")
        return self.tokenizer

    def encode_text(self, text: str, add_special_tokens: bool = False) -> list[int]:
        ids = self._require_tokenizer()(text, add_special_tokens=add_special_tokens)["input_ids"]
        return [int(i) for i in ids]

    # ---- positions and forward --------------------------------------------------------------
    @abstractmethod
    def _segments(self, instruction: str, observation: Mapping[str, Any] | None) -> list[Segment]:
        """The runs of positions of one forward pass, in sequence order."""

    def build_inputs(self, instruction: str, observation: Mapping[str, Any] | None = None) -> ModelInputs:
        """Inputs for one forward pass over ``instruction`` (and ``observation``, for VLAs)."""
        return self._assemble(self._segments(instruction, observation))

    def embed_tokens(self, token_ids: torch.Tensor) -> torch.Tensor:
        """``[1, n]`` ids -> ``[1, n, d_model]`` through the embedding module, as the decoder's first layer
        reads them (its scaling included, under any transformers release: :mod:`interp.hf_compat`)."""
        return first_layer_embeds(self._decoder, self._embedding(token_ids.to(self._embedding.weight.device)))

    def _assemble(self, segments: list[Segment]) -> ModelInputs:
        embeds, ids, kinds = [], [], []
        for seg in segments:
            if seg.token_ids is not None:
                seg_ids = torch.tensor([seg.token_ids], dtype=torch.long)
                seg_embeds = self.embed_tokens(seg_ids)
            else:
                seg_embeds = seg.embeds
                seg_ids = torch.full((1, seg_embeds.shape[1]), -1, dtype=torch.long)
            embeds.append(seg_embeds.to(self._embedding.weight.dtype))
            ids.append(seg_ids)
            kinds += [seg.kind] * seg_ids.shape[1]
        masks = {kind: torch.tensor([k == kind for k in kinds]) for kind in POSITION_KINDS if kind in kinds}
        inputs_embeds = torch.cat(embeds, dim=1)
        context = getattr(getattr(self.module, "config", None), "max_position_embeddings", None)
        if isinstance(context, int):
            prompt = " ".join(self.tokenizer.decode(s.token_ids) for s in segments if s.kind == "instruction")
            check_prompt_length(inputs_embeds.shape[1], context, prompt, type(self.module).__name__)
        ones = torch.ones(inputs_embeds.shape[:2], dtype=torch.long, device=inputs_embeds.device)
        self.last_inputs = ModelInputs(inputs_embeds, ones, torch.cat(ids, dim=1), masks)
        return self.last_inputs

    def _logits(self, hidden: torch.Tensor) -> torch.Tensor:
        return hidden @ self._unembedding.weight.T.to(hidden.dtype)

    def forward(self, inputs: ModelInputs) -> torch.Tensor:
        """Run the default group's decoder on ``inputs``: logits ``[1, T, vocab_size]``
        (``last_hidden_state @ unembedding().T``; gradients are the caller's choice)."""
        out = call_forward(
            self._decoder,
            inputs_embeds=decoder_input_embeds(self._decoder, inputs.inputs_embeds),
            attention_mask=inputs.attention_mask,
        )
        return self._logits(out.last_hidden_state)

    @torch.no_grad()
    def greedy_decode(self, inputs: ModelInputs, n_tokens: int) -> list[int]:
        """Greedy decoding of ``n_tokens`` after ``inputs`` with a KV cache (one prefill pass,
        then one single-token pass per step), as HF ``generate(do_sample=False)`` does. The cache's
        name in the call and in the output is the installed transformers' (:mod:`interp.hf_compat`)."""
        out = call_forward(
            self._decoder,
            inputs_embeds=decoder_input_embeds(self._decoder, inputs.inputs_embeds),
            attention_mask=inputs.attention_mask,
            use_cache=True,
        )
        mask, tokens = inputs.attention_mask, []
        for step in range(n_tokens):
            next_id = self._logits(out.last_hidden_state[:, -1]).argmax(dim=-1, keepdim=True)
            tokens.append(int(next_id))
            if step + 1 == n_tokens:
                break
            mask = torch.cat([mask, torch.ones_like(mask[:, :1])], dim=1)
            step_embeds = decoder_input_embeds(self._decoder, self.embed_tokens(next_id))
            out = call_forward(
                self._decoder, inputs_embeds=step_embeds, attention_mask=mask, use_cache=True, cache=output_cache(out)
            )
        return tokens

    # ---- acting -----------------------------------------------------------------------------
    @abstractmethod
    def act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        """One 7-D action for ``observation`` under ``instruction``; ModelError where impossible."""

    def blank_observation(self, level: int) -> Mapping[str, Any] | None:
        """An observation ``act`` takes whose every camera frame is the uniform grey ``level``
        (0 black, 255 white) and whose state is zero (:mod:`interp.adapters.sanity` compares the
        actions); None where the adapter cannot make one (text-only models, or a policy whose own
        processors read the observation)."""
        return None


def module_dtype(module: nn.Module) -> torch.dtype:
    """The dtype of a module's first parameter (float32 for a parameterless module)."""
    return next((p.dtype for p in module.parameters()), torch.float32)
