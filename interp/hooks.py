"""Capture and intervene on a model's activations through the adapter protocol.

Every function here is a context manager that registers PyTorch hooks on entry and removes every
one of them on exit, whatever ends the body (a return, an exception, KeyboardInterrupt). They nest
and compose (``with capture(...) as cap, override_neurons(...):`` or :func:`compose`); hooks run in
the order their contexts were entered, so a capture entered inside an intervention sees the
intervened value. No hook mutates a tensor it did not create: it clones, edits the clone and
returns it in place of the original.

Sites (:class:`Site`)
    ``resid``  the residual stream after block L: the output of ``adapter.block(L)``, ``[B, T, d_model]``
    ``ffn``    the FFN activation: the INPUT of ``adapter.down_proj(L)``, ``[B, T, d_ffn]``
    ``attn``   the attention output of block L (first output of its ``self_attn`` / ``attn`` module)
    ``keys`` / ``values``  the key / value projections of block L's attention (``k_proj`` / ``v_proj``
               outputs, before rotary embedding: what a later pass reads from the KV cache)

Phases, under KV-cache decoding
    Each call of ``adapter.decoder`` is one forward pass. A pass whose past length is 0 (no cache,
    or an empty one) is a **prefill**: the prompt pass of a decode, or any plain full forward. A
    pass that extends a cache is a **decode** step (``StepInfo.step`` = 1, 2, ... after its
    prefill). The past length comes from the cache argument (under the name the installed
    transformers gives it, see :mod:`interp.hf_compat`), or else from ``attention_mask`` being
    longer than the inputs. ``phase="prefill"`` acts on prefill
    passes only; ``phase="every_step"`` on every pass. A hooked module that runs outside the
    decoder counts as a prefill of its own length. ``adapter.direct_pass_modules`` are passes
    too (their ``forward`` is wrapped while a context is open; a pass inside a pass is one pass):
    in lerobot's pi0.5 / SmolVLA ``select_action`` the prefix pass is the prefill and the k-th
    denoising step of the action expert, which reads the prefix from the cache, decode step k.
    The tiny VLA decodes its 7 action tokens in fewer passes while nothing is hooked on its decoder
    (speculative decoding, ``TinyVLA._decode_jacobi``). Hooks of ``phase="prefill"`` (marked
    ``prefill_only``) keep it, and so do interventions that edit each position from that position
    alone (``position_wise``: :func:`add_vector`, :func:`override_neurons`): the prefill pass runs
    alone, then the guessed tokens, as decode steps of several tokens. Any other hook (captures,
    replacements, anything that reads ``StepInfo.step``) gives it back the passes described here:
    the prefill, then one single-token step per token.

Positions (which token positions of each pass), in absolute sequence positions
    ``"all"`` / ``"last"``: every / the last position of the pass.
    ``"instruction"``, ``"image"``, ``"state"``, ``"action"``: at a prefill, the masks of
    ``adapter.last_inputs`` (set by ``build_inputs``; ``act()`` builds its inputs that way), which
    must describe exactly this pass. At a decode step the new positions are generated tokens: they
    are ``action`` positions (what a VLA decodes) and never instruction, image or state ones.
    An explicit bool mask or index list: those absolute positions wherever a pass covers them
    (index T0 + k is the k-th decoded token after a T0-position prompt).

Collecting activations over many forward passes (what ``interp.activations`` builds on)::

    with capture(adapter, [Site("resid", 3)], positions="all", phase="every_step") as cap:
        for observation in observations:
            adapter.act(observation, instruction)
    residuals = cap.stack(Site("resid", 3))        # [N, d_model], passes concatenated in order
    cap.records[i].info, cap.records[i].positions  # which pass and which absolute positions

``capture(..., on_record=store.append, keep=False)`` streams each :class:`CaptureRecord` to a
callback instead of keeping it, so memory stays bounded over long runs.

Batches (several episodes in one pass, e.g. ``TinyVLAAdapter.act_batch``)
    Positions are per row, in each row's own sequence: what they would be in that row's batch-1
    pass. The tracker reads each pass's ``position_ids`` and ``attention_mask`` (a batch whose
    instructions differ in length is right-padded inside the instruction segment: pads are masked
    and skipped by the position ids), and named positions read the ``[B, T]`` masks of
    ``adapter.last_inputs``. Padding belongs to no position (not even ``"all"``). Where rows
    differ, a callback is called once per group of rows that share their selection (and, for
    captures and replacements, their absolute positions), with those rows' activations
    ``[b, T, W]`` and a :class:`StepInfo` whose ``offset`` / ``positions`` are theirs and whose
    ``rows`` names them; its result is written back to those rows only. A batch-1 pass, or one
    whose rows are alike, is one call with ``rows=None``, as before.
    :func:`restrict_rows` scopes every hook context entered inside it to the rows a
    :class:`RowScope` names (updated by the batching runner before each call), so a batch can mix
    interventions: each acts on its own episodes' rows and leaves the others untouched.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field, replace
from typing import Any, ContextManager, Literal, Union

import torch
from torch import nn
from torch.utils.hooks import RemovableHandle

from interp.hf_compat import CACHE_NAMES, passed_cache
from interp.protocol import POSITION_KINDS, VLAAdapter, get_path
from vla_steer.errors import ModelError, VlaSteerError

SiteKind = Literal["resid", "ffn", "attn", "keys", "values"]
Phase = Literal["prefill", "every_step"]
Positions = Union[str, Sequence[int], torch.Tensor]
#: Index over the position axis: a slice where the positions are contiguous, else a LongTensor.
Selection = Union[slice, torch.Tensor]

SITE_KINDS: tuple[str, ...] = ("resid", "ffn", "attn", "keys", "values")
#: The projection module of each KV site kind, inside a block's attention module.
KV_PROJECTIONS: dict[str, str] = {"keys": "k_proj", "values": "v_proj"}
PHASES: tuple[str, ...] = ("prefill", "every_step")
NAMED_POSITIONS: tuple[str, ...] = ("all", "last", *POSITION_KINDS)
#: Candidate names of a block's attention module (Llama/Gemma/Qwen2, GPT-2, others).
ATTENTION_PATHS: tuple[str, ...] = ("self_attn", "attn", "self_attention", "attention")


class HookError(VlaSteerError):
    """A site, position or phase that does not exist (the message names the value and the choices)."""


# --------------------------------------------------------------------------------------------
# Sites and step information
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Site:
    """Where to hook: ``kind`` of activation at ``layer`` of layer group ``group`` (None: default)."""

    kind: SiteKind
    layer: int
    group: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in SITE_KINDS:
            raise HookError(f"unknown site kind {self.kind!r}; expected one of: {', '.join(SITE_KINDS)}")


def sites(kind: SiteKind, layers: Sequence[int], group: str | None = None) -> list[Site]:
    """One :class:`Site` of ``kind`` per layer."""
    return [Site(kind, int(layer), group) for layer in layers]


@dataclass(frozen=True)
class StepInfo:
    """One decoder forward pass as hooks see it.

    ``phase``: "prefill" or "decode"; ``offset``: absolute position of the pass's first token
    (0 at a prefill); ``step``: 0 at a prefill, k at the k-th decode step after it;
    ``forward_index``: decoder passes seen by this context before this one.
    In a batch whose rows differ (see the module docstring): ``rows``, the batch rows the
    callback's activation holds (None: every row), ``offset`` their own past length and
    ``positions`` the absolute positions (long ``[n]``) of the selection in their sequences.
    """

    phase: Literal["prefill", "decode"]
    offset: int
    step: int
    forward_index: int
    rows: torch.Tensor | None = field(default=None, compare=False)
    positions: torch.Tensor | None = field(default=None, compare=False)


@dataclass(frozen=True)
class RowLayout:
    """Where each row's tokens sit in one batched pass: ``positions`` long ``[B, t]``, the absolute
    position of each local index in the row's own sequence, and ``valid`` bool ``[B, t]`` (False
    at padding)."""

    positions: torch.Tensor
    valid: torch.Tensor


def row_layout(args: tuple, kwargs: Mapping[str, Any], offset: int) -> RowLayout | None:
    """The per-row layout of a batched decoder call, or None when every row's positions are
    ``offset .. offset + t - 1`` and none is padding. A batch-1 pass is always None (positions
    count from its offset, as they always have): rows only need telling apart in a batch."""
    inputs = next(
        (
            v
            for v in (kwargs.get("inputs_embeds"), kwargs.get("input_ids"), args[0] if args else None)
            if isinstance(v, torch.Tensor) and v.ndim >= 2
        ),
        None,
    )
    if inputs is None or inputs.shape[0] == 1:
        return None
    batch, length = int(inputs.shape[0]), int(inputs.shape[1])
    mask, given = kwargs.get("attention_mask"), kwargs.get("position_ids")
    if mask is None and given is None:
        return None
    valid = positions = None
    if isinstance(mask, torch.Tensor) and mask.ndim == 2 and mask.shape[1] >= length:
        current = mask[:, mask.shape[1] - length :].bool()
        if not bool(current.all()):
            valid = current
    default = torch.arange(offset, offset + length, device=inputs.device)
    if isinstance(given, torch.Tensor) and given.ndim == 2 and given.shape[-1] == length:
        if not bool((given == default).all()):
            positions = given
    if valid is None and positions is None:
        return None
    positions = (default if positions is None else positions).expand(batch, length)
    valid = torch.ones(batch, length, dtype=torch.bool, device=inputs.device) if valid is None else valid
    return RowLayout(positions.cpu(), valid.expand(batch, length).cpu())


class RowScope:
    """The rows of a batched pass that hook contexts entered under :func:`restrict_rows` act on.

    ``rows``: indices into the batch (None: every row; empty: none). Whoever batches the calls
    sets it before each call; a scope is read at every pass, never cached across calls."""

    def __init__(self, rows: Sequence[int] | torch.Tensor | None = None) -> None:
        self.set(rows)

    def set(self, rows: Sequence[int] | torch.Tensor | None) -> None:
        self.rows = None if rows is None else torch.as_tensor(rows, dtype=torch.long).flatten()


#: The adapter attribute :func:`restrict_rows` sets while it is active.
_SCOPE_ATTRIBUTE = "_hook_row_scope"


@contextmanager
def restrict_rows(adapter: VLAAdapter, scope: RowScope) -> Iterator[RowScope]:
    """Every hook context entered inside this block acts only on the rows ``scope`` names, for its
    whole life (it keeps the scope after this block ends); the block itself registers nothing."""
    previous = getattr(adapter, _SCOPE_ATTRIBUTE, None)
    setattr(adapter, _SCOPE_ATTRIBUTE, scope)
    try:
        yield scope
    finally:
        setattr(adapter, _SCOPE_ATTRIBUTE, previous)


class RowScopedIntervention:
    """An intervention context that acts only on the rows :meth:`set_rows` names (None: every row).

    Entering it enters the wrapped context under :func:`restrict_rows`, so every hook the wrapped
    context registers keeps reading this scope; the lockstep runner (:mod:`rollouts.batched`) calls
    ``set_rows`` before each batched call with the rows that belong to the context's condition.
    The wrapped context's episode hooks (:mod:`rollouts.episode`), where it has them, are its own."""

    def __init__(self, adapter: VLAAdapter, manager: ContextManager[Any]) -> None:
        self.adapter, self.manager, self.scope = adapter, manager, RowScope(None)
        if callable(getattr(manager, "observe", None)):  # a context that watches its episodes
            self.observe, self.bind_rows, self.end_episode = manager.observe, manager.bind_rows, manager.end_episode

    def set_rows(self, rows: Sequence[int] | None) -> None:
        self.scope.set(rows)

    def __enter__(self) -> Any:
        with restrict_rows(self.adapter, self.scope):
            return self.manager.__enter__()

    def __exit__(self, *exc: Any) -> Any:
        return self.manager.__exit__(*exc)


def row_scoped(
    adapter: VLAAdapter, make: Callable[[Any], ContextManager[Any]]
) -> Callable[[Any], RowScopedIntervention]:
    """The per-row intervention factory :class:`rollouts.batched.LockstepRunner` takes:
    ``make(condition)``'s context, acting only on that condition's rows."""
    return lambda condition: RowScopedIntervention(adapter, make(condition))


def _input_length(args: tuple, kwargs: Mapping[str, Any]) -> int | None:
    for value in (kwargs.get("inputs_embeds"), kwargs.get("input_ids"), args[0] if args else None):
        if isinstance(value, torch.Tensor) and value.ndim >= 2:
            return int(value.shape[1])
    return None


def past_length(args: tuple, kwargs: Mapping[str, Any], module: nn.Module | None = None) -> int:
    """Tokens already in the KV cache when the decoder ``module`` is called with ``args`` / ``kwargs``
    (the cache is read under the name ``module``'s forward gives it; any known name without one)."""
    if module is not None:
        cache = passed_cache(module, kwargs)
    else:
        cache = next((kwargs[name] for name in CACHE_NAMES if kwargs.get(name) is not None), None)
    if cache is not None:
        if hasattr(cache, "get_seq_length"):
            return int(cache.get_seq_length())
        if isinstance(cache, (tuple, list)) and cache and cache[0] is not None:  # legacy tuples
            return int(cache[0][0].shape[-2])
    mask, length = kwargs.get("attention_mask"), _input_length(args, kwargs)
    if isinstance(mask, torch.Tensor) and mask.ndim == 2 and length is not None:
        return max(int(mask.shape[1]) - length, 0)
    return 0


class _ForwardWrapper:
    """A module's instance ``forward`` replaced by one that tells a :class:`StepTracker` where each
    call starts and ends; ``remove()`` puts back what was there (wrappers nest, removed in reverse)."""

    _MISSING = object()

    def __init__(self, module: nn.Module, tracker: StepTracker) -> None:
        self.module = module
        self.previous = module.__dict__.get("forward", self._MISSING)
        inner = module.forward

        @functools.wraps(inner)
        def forward(*args: Any, **kwargs: Any) -> Any:
            tracker._enter(module, args, kwargs)
            try:
                return inner(*args, **kwargs)
            finally:
                tracker._leave(module, args, None)

        module.forward = forward

    def remove(self) -> None:
        if self.previous is self._MISSING:
            self.module.__dict__.pop("forward", None)
        else:
            self.module.forward = self.previous


def _passive(method: Callable) -> Callable:
    """The tracker's hook: it only follows passes, so it edits no pass after a prefill (a decoder whose
    other hooks are all ``prefill_only`` may speculate, see ``TinyVLA.decode_action_ids``)."""

    @functools.wraps(method)
    def hook(*args: Any, **kwargs: Any) -> Any:
        return method(*args, **kwargs)

    hook.prefill_only = True
    return hook


class StepTracker:
    """Follows the calls of ``adapter.decoder`` so hooks inside it know which pass is running."""

    def __init__(self) -> None:
        self.current: StepInfo | None = None
        self.layout: RowLayout | None = None
        self.forwards = 0
        self._last_step = 0
        self._depth = 0

    def attach(self, decoder: nn.Module) -> list[RemovableHandle]:
        return [
            decoder.register_forward_pre_hook(_passive(self._enter), with_kwargs=True),
            # always_call: a pass that raises still ends, so a later out-of-decoder call is not misread
            decoder.register_forward_hook(_passive(self._leave), always_call=True),
        ]

    def wrap(self, module: nn.Module) -> _ForwardWrapper:
        """Follow a module whose owner calls ``module.forward(...)`` itself (module hooks never see
        such a call, e.g. lerobot's joint expert models): its instance ``forward`` is wrapped until
        the returned handle's ``remove()``."""
        return _ForwardWrapper(module, self)

    def _enter(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        if self.current is not None:  # a pass module called inside another pass: the same pass
            self._depth += 1
            return
        offset = past_length(args, kwargs, module)
        step = 0 if offset == 0 else self._last_step + 1
        self.current = StepInfo("prefill" if offset == 0 else "decode", offset, step, self.forwards)
        self.layout = row_layout(args, kwargs, offset)
        self._last_step = step
        self.forwards += 1

    def _leave(self, module: nn.Module, args: tuple, output: Any) -> None:
        if self._depth:
            self._depth -= 1
            return
        self.current = None
        self.layout = None

    def info(self) -> StepInfo:
        if self.current is not None:
            return self.current
        self.forwards += 1  # a hooked module called on its own: a full pass of its own length
        self.layout = None
        return StepInfo("prefill", 0, 0, self.forwards - 1)


# --------------------------------------------------------------------------------------------
# Positions
# --------------------------------------------------------------------------------------------
def _as_selection(indices: torch.Tensor) -> Selection | None:
    """Local indices -> a slice when contiguous (a view, no gather), None when empty."""
    if indices.numel() == 0:
        return None
    first, last = int(indices[0]), int(indices[-1])
    if last - first + 1 == indices.numel():
        return slice(first, last + 1)
    return indices


def _explicit_positions(spec: Sequence[int] | torch.Tensor) -> torch.Tensor:
    tensor = torch.as_tensor(spec)
    if tensor.dtype == torch.bool:
        if tensor.ndim != 1:
            raise HookError(f"a position mask must be 1-D over the sequence; got shape {tuple(tensor.shape)}")
        return torch.nonzero(tensor, as_tuple=False).flatten()
    if tensor.ndim != 1 or tensor.is_floating_point():
        raise HookError(f"explicit positions must be a 1-D bool mask or integer indices; got {spec!r:.80}")
    if tensor.numel() and int(tensor.min()) < 0:
        raise HookError(f"explicit positions must be absolute (>= 0); got {tensor.tolist()!r:.80}")
    return torch.unique(tensor.long())  # sorted


class PositionResolver:
    """Turns a positions spec into the local index of each forward pass (cached per pass)."""

    def __init__(self, adapter: VLAAdapter, spec: Positions) -> None:
        self.adapter = adapter
        if isinstance(spec, str):
            if spec not in NAMED_POSITIONS:
                raise HookError(
                    f"unknown positions {spec!r}; expected one of: {', '.join(NAMED_POSITIONS)}"
                    " or an explicit mask / index list"
                )
            self.name, self.explicit = spec, None
        else:
            self.name, self.explicit = None, _explicit_positions(spec)
        self._cache: tuple[tuple[int, int], Selection | None] | None = None
        self._groups: tuple[tuple, list[tuple[Selection, StepInfo]]] | None = None

    def select(self, info: StepInfo, length: int) -> Selection | None:
        """The selection of a pass whose rows are alike (batch 1, or no padding)."""
        key = (info.forward_index, length)
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, self._resolve(info, length))
        return self._cache[1]

    def groups(
        self,
        info: StepInfo,
        layout: RowLayout | None,
        batch: int,
        length: int,
        scope: RowScope | None = None,
        by_position: bool = True,
    ) -> list[tuple[Selection, StepInfo]]:
        """(selection, info) per group of rows of one pass, for the rows ``scope`` allows; one
        group with ``info.rows`` None where every row is alike and allowed. ``by_position``: rows
        whose selections agree but whose absolute positions differ are separate groups."""
        scope_rows = None if scope is None or scope.rows is None else scope.rows
        key = (
            info.forward_index,
            length,
            batch,
            by_position,
            None if scope_rows is None else tuple(scope_rows.tolist()),
        )
        if self._groups is None or self._groups[0] != key:
            self._groups = (key, self._group_rows(info, layout, batch, length, scope_rows, by_position))
        return self._groups[1]

    def _group_rows(
        self,
        info: StepInfo,
        layout: RowLayout | None,
        batch: int,
        length: int,
        scope_rows: torch.Tensor | None,
        by_position: bool,
    ) -> list[tuple[Selection, StepInfo]]:
        if layout is None and not self._masks_differ(info, batch, length):
            selection = self.select(info, length)
            if selection is None:
                return []
            if scope_rows is None:
                return [(selection, info)]
            rows = scope_rows[scope_rows < batch]
            if rows.numel() == 0:
                return []
            return [
                (
                    selection,
                    info
                    if rows.numel() == batch and bool((rows == torch.arange(batch)).all())
                    else replace(info, rows=rows),
                )
            ]
        chosen = self._row_masks(info, layout, batch, length)  # bool [B, t]
        if chosen is None:
            return []
        absolute = _absolute_positions(info, layout, batch, length)
        allowed = set(range(batch)) if scope_rows is None else set(scope_rows.tolist())
        found: dict[tuple, list[int]] = {}
        for row in range(batch):
            if row not in allowed or not bool(chosen[row].any()):
                continue
            local = chosen[row].nonzero(as_tuple=False).flatten()
            key = (tuple(local.tolist()), tuple(absolute[row, local].tolist()) if by_position else ())
            found.setdefault(key, []).append(row)
        out = []
        for (local, _), rows in found.items():
            local_t = torch.tensor(local, dtype=torch.long)
            selection = _as_selection(local_t)
            row_t = torch.tensor(rows, dtype=torch.long)
            if by_position:
                positions = absolute[rows[0], local_t].clone()
                offset = int(absolute[rows[0], 0]) if info.phase == "decode" else 0
            else:
                positions, offset = None, info.offset
            whole = len(rows) == batch
            if whole and (positions is None or bool((positions == local_t + info.offset).all())):
                out.append((selection, info))
            else:
                out.append(
                    (selection, replace(info, offset=offset, rows=None if whole else row_t, positions=positions))
                )
        return out

    def _masks_differ(self, info: StepInfo, batch: int, length: int) -> bool:
        """True when a named prefill selection reads ``[B, T]`` masks whose rows differ."""
        if self.explicit is not None or info.phase != "prefill" or self.name in ("all", "last") or batch == 1:
            return False
        mask = self._prefill_mask(length)
        return mask.ndim == 2 and not bool((mask == mask[:1]).all())

    def _row_masks(self, info: StepInfo, layout: RowLayout | None, batch: int, length: int) -> torch.Tensor | None:
        """bool ``[B, length]``: the local positions each row selects (padding never), None for none."""
        valid = layout.valid if layout is not None else torch.ones(batch, length, dtype=torch.bool)
        if self.explicit is not None:
            return torch.isin(_absolute_positions(info, layout, batch, length), self.explicit) & valid
        if self.name == "all" or (self.name == "action" and info.phase == "decode"):
            return valid
        if self.name == "last":
            chosen = torch.zeros(batch, length, dtype=torch.bool)
            chosen[:, -1] = True
            return chosen & valid
        if info.phase == "decode":
            return None
        mask = self._prefill_mask(length)
        mask = mask.expand(batch, length) if mask.ndim == 1 else mask
        if mask.shape[0] != batch:
            raise ModelError(
                f"positions {self.name!r}: the last built inputs hold {mask.shape[0]} rows but this pass "
                f"has {batch}; build the batch's inputs (act_batch does) or pass an explicit mask"
            )
        return mask.bool() & valid

    def _resolve(self, info: StepInfo, length: int) -> Selection | None:
        if self.explicit is not None:
            inside = self.explicit[(self.explicit >= info.offset) & (self.explicit < info.offset + length)]
            return _as_selection(inside - info.offset)
        if self.name == "all" or (self.name == "action" and info.phase == "decode"):
            return slice(0, length)
        if self.name == "last":
            return slice(length - 1, length)
        if info.phase == "decode":
            return None  # instruction / image / state positions live in the cache, not in a step
        mask = self._prefill_mask(length)
        mask = mask[0] if mask.ndim == 2 else mask  # a batch whose rows are alike
        return _as_selection(mask.nonzero(as_tuple=False).flatten())

    def _prefill_mask(self, length: int) -> torch.Tensor:
        inputs = self.adapter.last_inputs
        if inputs is None or inputs.seq_len != length:
            built = "no inputs were built" if inputs is None else f"the last built inputs have {inputs.seq_len}"
            raise ModelError(
                f"positions {self.name!r} need the masks of this {length}-position forward pass but {built}: "
                "build it with adapter.build_inputs (act() does), or pass an explicit mask"
            )
        if self.name == "action" and "action" not in inputs.masks:
            return torch.zeros(length, dtype=torch.bool)  # a prompt before decoding holds no action yet
        return inputs.mask(self.name)  # [T], or [B, T] for a batch (rows may differ)


def _absolute_positions(info: StepInfo, layout: RowLayout | None, batch: int, length: int) -> torch.Tensor:
    """long ``[B, length]``: each row's absolute position of every local index of the pass."""
    if layout is not None:
        return layout.positions
    return torch.arange(info.offset, info.offset + length).expand(batch, length)


def absolute_positions(selection: Selection, info: StepInfo) -> torch.Tensor:
    """Absolute sequence positions (long ``[n]``) of a selection made in the pass ``info``
    (in a batch, those of the rows ``info.rows``)."""
    if info.positions is not None:
        return info.positions
    if isinstance(selection, slice):
        return torch.arange(selection.start + info.offset, selection.stop + info.offset)
    return selection + info.offset


# --------------------------------------------------------------------------------------------
# Registration
# --------------------------------------------------------------------------------------------
#: A site callback: (site, activation [B, T, W], selection, pass) -> replacement activation or None.
SiteCallback = Callable[[Site, torch.Tensor, Selection, StepInfo], Union[torch.Tensor, None]]


def site_module(adapter: VLAAdapter, site: Site) -> nn.Module:
    """The module whose output (resid, attn, keys, values) or input (ffn) is the site's activation."""
    if site.kind == "ffn":
        return adapter.down_proj(site.layer, site.group)
    block = adapter.block(site.layer, site.group)
    if site.kind == "resid":
        return block
    for path in ATTENTION_PATHS:
        module = get_path(block, path)
        if isinstance(module, nn.Module):
            if site.kind in KV_PROJECTIONS:
                projection = get_path(module, KV_PROJECTIONS[site.kind])
                if not isinstance(projection, nn.Module):
                    raise ModelError(
                        f"block {site.layer}'s attention ({type(module).__name__}) has no "
                        f"{KV_PROJECTIONS[site.kind]}; {site.kind} sites need separate key and value projections"
                    )
                return projection
            return module
    raise ModelError(
        f"block {site.layer} ({type(block).__name__}) has no attention module; looked for {', '.join(ATTENTION_PATHS)}"
    )


def _output_hook(run: Callable[[torch.Tensor], torch.Tensor | None]) -> Callable:
    def hook(module: nn.Module, args: tuple, output: Any) -> Any:
        hidden = output[0] if isinstance(output, tuple) else output
        new = run(hidden)
        if new is None:
            return None
        return (new, *output[1:]) if isinstance(output, tuple) else new

    return hook


def _input_hook(run: Callable[[torch.Tensor], torch.Tensor | None]) -> Callable:
    def hook(module: nn.Module, args: tuple) -> Any:
        if not args:
            raise ModelError(f"{type(module).__name__} was called without a positional input; cannot hook it")
        new = run(args[0])
        return None if new is None else (new, *args[1:])

    return hook


def _check_phase(phase: str) -> None:
    if phase not in PHASES:
        raise HookError(f"unknown phase {phase!r}; expected one of: {', '.join(PHASES)}")


@contextmanager
def hook_sites(
    adapter: VLAAdapter,
    site_list: Sequence[Site],
    callback: SiteCallback,
    positions: Positions = "all",
    phase: Phase = "every_step",
    per_row_positions: bool = True,
    position_wise: bool = False,
) -> Iterator[StepTracker]:
    """Call ``callback`` on each site's activation at the selected positions of each pass of the
    chosen phase; its return value (if not None) replaces the activation. The general primitive
    behind :func:`capture` and the interventions. Yields the pass tracker.

    In a batch whose rows differ the callback is called per group of rows (module docstring);
    ``per_row_positions=False`` groups rows by their local selection only (for callbacks that
    ignore ``info.offset`` / ``info.positions``: fewer calls). Under :func:`restrict_rows`, only
    the scope's rows. ``position_wise``: the callback edits each selected position from that
    position alone, whatever pass it is in (not ``info.step``, not the pass's length): then a
    decoder may compute several new tokens in one pass (``TinyVLA.decode_action_ids``), as each
    token's position is selected and edited all the same ("last" excepted: it names one per pass)."""
    _check_phase(phase)
    resolver = PositionResolver(adapter, positions)
    modules = [(site, site_module(adapter, site)) for site in site_list]  # fail before registering
    tracker = StepTracker()
    scope: RowScope | None = getattr(adapter, _SCOPE_ATTRIBUTE, None)

    def runner(site: Site) -> Callable[[torch.Tensor], torch.Tensor | None]:
        def run(activation: torch.Tensor) -> torch.Tensor | None:
            info = tracker.info()
            if phase == "prefill" and info.phase != "prefill":
                return None
            batch = int(activation.shape[0]) if activation.ndim >= 3 else 1
            if batch == 1 and scope is None:  # one row: the selection of the pass, as always
                selection = resolver.select(info, int(activation.shape[-2]))
                return None if selection is None else callback(site, activation, selection, info)
            groups = resolver.groups(info, tracker.layout, batch, int(activation.shape[-2]), scope, per_row_positions)
            if len(groups) == 1 and groups[0][1].rows is None:
                selection, pass_info = groups[0]
                return callback(site, activation, selection, pass_info)
            out = None
            for selection, group_info in groups:  # rows that differ: each group on its own rows
                rows = group_info.rows.to(activation.device)
                new = callback(site, activation.index_select(0, rows), selection, group_info)
                if new is not None:
                    out = activation.clone() if out is None else out
                    out[rows] = new.to(out.dtype)
            return out

        return run

    handles: list[RemovableHandle] = []
    try:
        handles += tracker.attach(adapter.decoder)
        handles += [tracker.wrap(module) for module in adapter.direct_pass_modules]
        for site, module in modules:
            hook = _input_hook(runner(site)) if site.kind == "ffn" else _output_hook(runner(site))
            hook.prefill_only = phase == "prefill"  # a decoder may then speculate past its prefill
            hook.position_wise = position_wise and not (isinstance(positions, str) and positions == "last")
            register = module.register_forward_pre_hook if site.kind == "ffn" else module.register_forward_hook
            handles.append(register(hook))
        yield tracker
    finally:
        for handle in reversed(handles):
            handle.remove()


def compose(*managers: ContextManager[Any]) -> ContextManager[list[Any]]:
    """Enter several hook contexts as one (in order); exits them all, in reverse, whatever happens."""

    @contextmanager
    def stacked() -> Iterator[list[Any]]:
        with ExitStack() as stack:
            yield [stack.enter_context(manager) for manager in managers]

    return stacked()


# --------------------------------------------------------------------------------------------
# Capture
# --------------------------------------------------------------------------------------------
@dataclass
class CaptureRecord:
    """One site's activation in one pass: ``value`` ``[B, n, W]`` (a copy) at absolute ``positions`` ``[n]``."""

    site: Site
    info: StepInfo
    positions: torch.Tensor
    value: torch.Tensor
    rows: torch.Tensor | None = None  # the batch rows ``value`` holds (None: every row of the pass)


@dataclass
class Capture:
    """What :func:`capture` collected, in the order the passes ran."""

    records: list[CaptureRecord] = field(default_factory=list)

    def for_site(self, site: Site) -> list[CaptureRecord]:
        return [r for r in self.records if r.site == site]

    def stack(self, site: Site) -> torch.Tensor:
        """``[N, W]``: every captured position of ``site`` (batch rows, then positions, pass by pass)."""
        records = self.for_site(site)
        if not records:
            raise HookError(
                f"nothing was captured at {site}; captured sites: {sorted({str(r.site) for r in self.records})}"
            )
        return torch.cat([r.value.reshape(-1, r.value.shape[-1]) for r in records])

    def clear(self) -> None:
        self.records.clear()


@contextmanager
def capture(
    adapter: VLAAdapter,
    site_list: Sequence[Site],
    positions: Positions = "all",
    phase: Phase = "prefill",
    *,
    device: str | torch.device = "cpu",
    dtype: torch.dtype | None = None,
    on_record: Callable[[CaptureRecord], None] | None = None,
    keep: bool = True,
) -> Iterator[Capture]:
    """Copy the activations at ``site_list`` (detached, to ``device`` / ``dtype``) at the selected
    positions of every pass of ``phase``. ``on_record`` is called with each record as it is made;
    ``keep=False`` keeps nothing in the yielded :class:`Capture` (stream to ``on_record`` instead)."""
    result = Capture()

    def record(site: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> None:
        value = activation.detach()[:, selection].to(device=device, dtype=dtype or activation.dtype, copy=True)
        rec = CaptureRecord(site, info, absolute_positions(selection, info), value, info.rows)
        if on_record is not None:
            on_record(rec)
        if keep:
            result.records.append(rec)

    with hook_sites(adapter, site_list, record, positions, phase):
        yield result


# --------------------------------------------------------------------------------------------
# Interventions
# --------------------------------------------------------------------------------------------
def write_positions(
    activation: torch.Tensor, selection: Selection, value: torch.Tensor | float, columns: torch.Tensor | None = None
) -> torch.Tensor:
    """A clone of ``activation`` with ``value`` written at ``selection`` (and ``columns`` of the last axis)."""
    if columns is not None and not isinstance(value, torch.Tensor) and _covers(selection, activation.shape[1]):
        # The common neuron override (every position): one out-of-place kernel, half the cost of
        # clone + indexed assignment, which shows in the per-action cost of steering.
        return activation.index_fill(-1, columns, value)
    new = activation.clone()
    if isinstance(selection, torch.Tensor):
        selection = selection.to(activation.device)  # index tensors must share the activation's device
    if columns is None:
        new[:, selection] = value
    elif isinstance(selection, slice):
        new[:, selection, columns] = value
    else:
        new[:, selection[:, None], columns[None, :]] = value
    return new


def _covers(selection: Selection, length: int) -> bool:
    """True when ``selection`` is a slice over every position of an axis of ``length``."""
    return (
        isinstance(selection, slice)
        and selection.step in (None, 1)
        and selection.start in (None, 0)
        and (selection.stop is None or selection.stop >= length)
    )


def _neuron_columns(
    adapter: VLAAdapter, neurons: Mapping[int, Sequence[int]], group: str | None
) -> dict[int, torch.Tensor]:
    d_ffn = adapter.group(group).d_ffn
    columns = {}
    for layer, ids in neurons.items():
        tensor = torch.as_tensor(list(ids), dtype=torch.long)
        if tensor.numel() and (int(tensor.min()) < 0 or int(tensor.max()) >= d_ffn):
            raise HookError(f"layer {layer}: neuron ids must lie in 0..{d_ffn - 1}; got {sorted(set(tensor.tolist()))}")
        if tensor.numel():
            columns[int(layer)] = torch.unique(tensor)
    return columns


@contextmanager
def override_neurons(
    adapter: VLAAdapter,
    neurons: Mapping[int, Sequence[int]],
    value: float,
    positions: Positions = "all",
    phase: Phase = "every_step",
    group: str | None = None,
) -> Iterator[None]:
    """Set FFN neurons (layer -> neuron ids, at the input of ``down_proj``) to ``value`` (Häon et al.)."""
    columns = _neuron_columns(adapter, neurons, group)

    def override(site: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> torch.Tensor:
        return write_positions(activation, selection, value, columns[site.layer].to(activation.device))

    ffn_sites = sites("ffn", sorted(columns), group)
    with hook_sites(adapter, ffn_sites, override, positions, phase, per_row_positions=False, position_wise=True):
        yield


def site_vector(adapter: VLAAdapter, site: Site, vector: torch.Tensor | Sequence[float]) -> torch.Tensor:
    vector = torch.as_tensor(vector)
    group = adapter.group(site.group)
    width = group.d_ffn if site.kind == "ffn" else group.d_model
    if vector.shape != (width,):
        raise HookError(
            f"a vector for {site.kind} at layer {site.layer} must have shape ({width},); got {tuple(vector.shape)}"
        )
    return vector


@contextmanager
def add_vector(
    adapter: VLAAdapter,
    site: Site,
    vector: torch.Tensor | Sequence[float],
    scale: float = 1.0,
    positions: Positions = "all",
    phase: Phase = "every_step",
) -> Iterator[None]:
    """Add ``scale * vector`` to the activation at ``site`` (activation addition; usually ``resid``)."""
    delta = site_vector(adapter, site, vector) * scale

    def add(site_: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> torch.Tensor:
        shifted = activation[:, selection] + delta.to(device=activation.device, dtype=activation.dtype)
        return write_positions(activation, selection, shifted)

    with hook_sites(adapter, [site], add, positions, phase, per_row_positions=False, position_wise=True):
        yield


Replacement = Union[torch.Tensor, Callable[[torch.Tensor, StepInfo], torch.Tensor]]


@contextmanager
def replace_activation(
    adapter: VLAAdapter, site: Site, value: Replacement, positions: Positions = "all", phase: Phase = "every_step"
) -> Iterator[None]:
    """Replace the activation at the selected positions with ``value``: a tensor broadcastable to
    ``[B, n, W]`` (e.g. ``[W]``, or ``[n, W]`` from another episode), or a function
    ``(selected [B, n, W] (a copy), info) -> [B, n, W]``."""

    def replace(site_: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> torch.Tensor:
        # a clone, so a function that edits its argument cannot reach the model's own tensor
        new = value(activation[:, selection].clone(), info) if callable(value) else value
        return write_positions(activation, selection, torch.as_tensor(new).to(activation.device, activation.dtype))

    with hook_sites(adapter, [site], replace, positions, phase):
        yield


# ---- a plain PyTorch hook, the reference the toolkit's hooks are checked against -----------------
@contextmanager
def plain_hook(module: nn.Module, edit: Callable[[torch.Tensor], torch.Tensor | None], on_input: bool = False):
    """While open, every call of ``module`` hands ``edit`` its output (or, ``on_input``, its first
    input) and uses what ``edit`` returns instead (None: unchanged). No positions, phases or rows:
    the bare mechanism, for checking :func:`capture` / :func:`add_vector` against by hand."""

    def swap(value: Any, new: torch.Tensor | None) -> Any:
        if new is None:
            return None
        return (new, *value[1:]) if isinstance(value, tuple) else new

    if on_input:
        handle = module.register_forward_pre_hook(lambda m, args: swap(args, edit(args[0])))
    else:
        handle = module.register_forward_hook(
            lambda m, args, out: swap(out, edit(out[0] if isinstance(out, tuple) else out))
        )
    try:
        yield
    finally:
        handle.remove()


def recorder(store: list) -> Callable[[torch.Tensor], None]:
    """An ``edit`` for :func:`plain_hook` that appends a copy of each activation to ``store``."""
    return lambda activation: store.append(activation.detach().clone())
