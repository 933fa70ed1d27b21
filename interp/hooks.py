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

Phases, under KV-cache decoding
    Each call of ``adapter.decoder`` is one forward pass. A pass whose past length is 0 (no cache,
    or an empty one) is a **prefill**: the prompt pass of a decode, or any plain full forward. A
    pass that extends a cache is a **decode** step (``StepInfo.step`` = 1, 2, ... after its
    prefill). The past length comes from the cache argument (``cache`` / ``past_key_values``), or
    else from ``attention_mask`` being longer than the inputs. ``phase="prefill"`` acts on prefill
    passes only; ``phase="every_step"`` on every pass. A hooked module that runs outside the
    decoder counts as a prefill of its own length.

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
"""
from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from typing import Any, ContextManager, Literal, Union

import torch
from torch import nn
from torch.utils.hooks import RemovableHandle

from interp.adapters.base import POSITION_KINDS, VLAAdapter, get_path
from steering.errors import ModelError, VlaSteerError

SiteKind = Literal["resid", "ffn", "attn"]
Phase = Literal["prefill", "every_step"]
Positions = Union[str, Sequence[int], torch.Tensor]
#: Index over the position axis: a slice where the positions are contiguous, else a LongTensor.
Selection = Union[slice, torch.Tensor]

SITE_KINDS: tuple[str, ...] = ("resid", "ffn", "attn")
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
    """

    phase: Literal["prefill", "decode"]
    offset: int
    step: int
    forward_index: int


def _input_length(args: tuple, kwargs: Mapping[str, Any]) -> int | None:
    for value in (kwargs.get("inputs_embeds"), kwargs.get("input_ids"), args[0] if args else None):
        if isinstance(value, torch.Tensor) and value.ndim >= 2:
            return int(value.shape[1])
    return None


def past_length(args: tuple, kwargs: Mapping[str, Any]) -> int:
    """Tokens already in the KV cache when the decoder is called with ``args`` / ``kwargs``."""
    for name in ("cache", "past_key_values"):
        cache = kwargs.get(name)
        if cache is None:
            continue
        if hasattr(cache, "get_seq_length"):
            return int(cache.get_seq_length())
        if isinstance(cache, (tuple, list)) and cache and cache[0] is not None:  # legacy tuples
            return int(cache[0][0].shape[-2])
    mask, length = kwargs.get("attention_mask"), _input_length(args, kwargs)
    if isinstance(mask, torch.Tensor) and mask.ndim == 2 and length is not None:
        return max(int(mask.shape[1]) - length, 0)
    return 0


class StepTracker:
    """Follows the calls of ``adapter.decoder`` so hooks inside it know which pass is running."""

    def __init__(self) -> None:
        self.current: StepInfo | None = None
        self.forwards = 0
        self._last_step = 0

    def attach(self, decoder: nn.Module) -> list[RemovableHandle]:
        return [
            decoder.register_forward_pre_hook(self._enter, with_kwargs=True),
            # always_call: a pass that raises still ends, so a later out-of-decoder call is not misread
            decoder.register_forward_hook(self._leave, always_call=True),
        ]

    def _enter(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        offset = past_length(args, kwargs)
        step = 0 if offset == 0 else self._last_step + 1
        self.current = StepInfo("prefill" if offset == 0 else "decode", offset, step, self.forwards)
        self._last_step = step
        self.forwards += 1

    def _leave(self, module: nn.Module, args: tuple, output: Any) -> None:
        self.current = None

    def info(self) -> StepInfo:
        if self.current is not None:
            return self.current
        self.forwards += 1  # a hooked module called on its own: a full pass of its own length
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
                raise HookError(f"unknown positions {spec!r}; expected one of: {', '.join(NAMED_POSITIONS)}"
                                " or an explicit mask / index list")
            self.name, self.explicit = spec, None
        else:
            self.name, self.explicit = None, _explicit_positions(spec)
        self._cache: tuple[tuple[int, int], Selection | None] | None = None

    def select(self, info: StepInfo, length: int) -> Selection | None:
        key = (info.forward_index, length)
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, self._resolve(info, length))
        return self._cache[1]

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
        return _as_selection(self._prefill_mask(length).nonzero(as_tuple=False).flatten())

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
        return inputs.mask(self.name)


def absolute_positions(selection: Selection, info: StepInfo) -> torch.Tensor:
    """Absolute sequence positions (long ``[n]``) of a selection made in the pass ``info``."""
    if isinstance(selection, slice):
        return torch.arange(selection.start + info.offset, selection.stop + info.offset)
    return selection + info.offset


# --------------------------------------------------------------------------------------------
# Registration
# --------------------------------------------------------------------------------------------
#: A site callback: (site, activation [B, T, W], selection, pass) -> replacement activation or None.
SiteCallback = Callable[[Site, torch.Tensor, Selection, StepInfo], Union[torch.Tensor, None]]


def site_module(adapter: VLAAdapter, site: Site) -> nn.Module:
    """The module whose output (resid, attn) or input (ffn) is the site's activation."""
    if site.kind == "ffn":
        return adapter.down_proj(site.layer, site.group)
    block = adapter.block(site.layer, site.group)
    if site.kind == "resid":
        return block
    for path in ATTENTION_PATHS:
        module = get_path(block, path)
        if isinstance(module, nn.Module):
            return module
    raise ModelError(f"block {site.layer} ({type(block).__name__}) has no attention module; "
                     f"looked for {', '.join(ATTENTION_PATHS)}")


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
def hook_sites(adapter: VLAAdapter, site_list: Sequence[Site], callback: SiteCallback,
               positions: Positions = "all", phase: Phase = "every_step") -> Iterator[StepTracker]:
    """Call ``callback`` on each site's activation at the selected positions of each pass of the
    chosen phase; its return value (if not None) replaces the activation. The general primitive
    behind :func:`capture` and the interventions. Yields the pass tracker."""
    _check_phase(phase)
    resolver = PositionResolver(adapter, positions)
    modules = [(site, site_module(adapter, site)) for site in site_list]  # fail before registering
    tracker = StepTracker()

    def runner(site: Site) -> Callable[[torch.Tensor], torch.Tensor | None]:
        def run(activation: torch.Tensor) -> torch.Tensor | None:
            info = tracker.info()
            if phase == "prefill" and info.phase != "prefill":
                return None
            selection = resolver.select(info, int(activation.shape[-2]))
            return None if selection is None else callback(site, activation, selection, info)
        return run

    handles: list[RemovableHandle] = []
    try:
        handles += tracker.attach(adapter.decoder)
        for site, module in modules:
            hook = _input_hook(runner(site)) if site.kind == "ffn" else _output_hook(runner(site))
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
            raise HookError(f"nothing was captured at {site}; captured sites: {sorted({str(r.site) for r in self.records})}")
        return torch.cat([r.value.reshape(-1, r.value.shape[-1]) for r in records])

    def clear(self) -> None:
        self.records.clear()


@contextmanager
def capture(adapter: VLAAdapter, site_list: Sequence[Site], positions: Positions = "all",
            phase: Phase = "prefill", *, device: str | torch.device = "cpu", dtype: torch.dtype | None = None,
            on_record: Callable[[CaptureRecord], None] | None = None, keep: bool = True) -> Iterator[Capture]:
    """Copy the activations at ``site_list`` (detached, to ``device`` / ``dtype``) at the selected
    positions of every pass of ``phase``. ``on_record`` is called with each record as it is made;
    ``keep=False`` keeps nothing in the yielded :class:`Capture` (stream to ``on_record`` instead)."""
    result = Capture()

    def record(site: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> None:
        value = activation.detach()[:, selection].to(device=device, dtype=dtype or activation.dtype, copy=True)
        rec = CaptureRecord(site, info, absolute_positions(selection, info), value)
        if on_record is not None:
            on_record(rec)
        if keep:
            result.records.append(rec)

    with hook_sites(adapter, site_list, record, positions, phase):
        yield result


# --------------------------------------------------------------------------------------------
# Interventions
# --------------------------------------------------------------------------------------------
def write_positions(activation: torch.Tensor, selection: Selection, value: torch.Tensor | float,
                    columns: torch.Tensor | None = None) -> torch.Tensor:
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
    return (isinstance(selection, slice) and selection.step in (None, 1) and selection.start in (None, 0)
            and (selection.stop is None or selection.stop >= length))


def _neuron_columns(adapter: VLAAdapter, neurons: Mapping[int, Sequence[int]], group: str | None) -> dict[int, torch.Tensor]:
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
def override_neurons(adapter: VLAAdapter, neurons: Mapping[int, Sequence[int]], value: float,
                     positions: Positions = "all", phase: Phase = "every_step",
                     group: str | None = None) -> Iterator[None]:
    """Set FFN neurons (layer -> neuron ids, at the input of ``down_proj``) to ``value`` (Häon et al.)."""
    columns = _neuron_columns(adapter, neurons, group)

    def override(site: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> torch.Tensor:
        return write_positions(activation, selection, value, columns[site.layer].to(activation.device))

    with hook_sites(adapter, sites("ffn", sorted(columns), group), override, positions, phase):
        yield


def _site_vector(adapter: VLAAdapter, site: Site, vector: torch.Tensor | Sequence[float]) -> torch.Tensor:
    vector = torch.as_tensor(vector)
    group = adapter.group(site.group)
    width = group.d_ffn if site.kind == "ffn" else group.d_model
    if vector.shape != (width,):
        raise HookError(f"a vector for {site.kind} at layer {site.layer} must have shape ({width},); got {tuple(vector.shape)}")
    return vector


@contextmanager
def add_vector(adapter: VLAAdapter, site: Site, vector: torch.Tensor | Sequence[float], scale: float = 1.0,
               positions: Positions = "all", phase: Phase = "every_step") -> Iterator[None]:
    """Add ``scale * vector`` to the activation at ``site`` (activation addition; usually ``resid``)."""
    delta = _site_vector(adapter, site, vector) * scale

    def add(site_: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> torch.Tensor:
        shifted = activation[:, selection] + delta.to(device=activation.device, dtype=activation.dtype)
        return write_positions(activation, selection, shifted)

    with hook_sites(adapter, [site], add, positions, phase):
        yield


Replacement = Union[torch.Tensor, Callable[[torch.Tensor, StepInfo], torch.Tensor]]


@contextmanager
def replace_activation(adapter: VLAAdapter, site: Site, value: Replacement, positions: Positions = "all",
                       phase: Phase = "every_step") -> Iterator[None]:
    """Replace the activation at the selected positions with ``value``: a tensor broadcastable to
    ``[B, n, W]`` (e.g. ``[W]``, or ``[n, W]`` from another episode), or a function
    ``(selected [B, n, W] (a copy), info) -> [B, n, W]``."""

    def replace(site_: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> torch.Tensor:
        # a clone, so a function that edits its argument cannot reach the model's own tensor
        new = value(activation[:, selection].clone(), info) if callable(value) else value
        return write_positions(activation, selection, torch.as_tensor(new).to(activation.device, activation.dtype))

    with hook_sites(adapter, [site], replace, positions, phase):
        yield
