"""The one place where the toolkit passes keywords to a Hugging Face ``forward``.

transformers renames arguments between releases and its forwards end in ``**kwargs``, so a
keyword that the installed release calls by another name is swallowed without a word. That is
how the KV cache got lost: 5.27 names it ``cache``, 5.5 and 5.23 ``past_key_values``, and a
``cache=`` passed to 5.23's ``LlamaModel.forward`` went into ``**kwargs``, so every decode step
saw one token and no context.

Rules, for every call of an HF module in the toolkit (decoders, causal LMs, vision towers):

- Call it through :func:`call_forward` (or build the keywords with :func:`forward_kwargs`), so
  the call still goes through ``module.__call__`` and every hook sees it.
- Pass the KV cache as ``cache=`` (either known name is accepted): it is renamed to whatever the
  installed ``forward`` names explicitly (:func:`cache_argument`).
- Any other keyword must be named explicitly by the installed ``forward``'s signature; one that
  would only land in ``**kwargs`` raises :class:`ModelError` naming the keyword, the module class
  and the transformers version.
- Read the cache a call returned with :func:`output_cache` (``out.cache`` in 5.27,
  ``out.past_key_values`` before), and the cache a call was given with :func:`passed_cache`.
- Start a decode with no cache (``cache=None, use_cache=True``) and go on from the cache each
  call returned, never from the object a call was given: 5.x fills a ``DynamicCache`` in place,
  but 4.40 copies the one it is given into a new one and returns that in the legacy form, a tuple
  of per-layer ``(key, value)`` pairs (which it takes back as the next step's cache), so a cache
  reused by reference stays empty there. :func:`cache_length` measures either form.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import sys
from collections.abc import Mapping
from functools import lru_cache
from typing import Any

import torch

from vla_steer.errors import ModelError

#: Names transformers has given the KV-cache argument of a forward (and the output field), newest first.
CACHE_NAMES: tuple[str, ...] = ("cache", "past_key_values")


def transformers_version() -> str:
    """The version of the transformers in use (the one imported, else the one installed)."""
    module = sys.modules.get("transformers")
    if module is not None and getattr(module, "__version__", None):
        return str(module.__version__)
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("transformers")
    except (ImportError, PackageNotFoundError):
        return "not installed"


def _forward_function(module: Any) -> Any:
    forward = getattr(module, "forward", None)
    if forward is None or not callable(forward):
        raise ModelError(f"{type(module).__name__} has no forward method to call")
    return getattr(forward, "__func__", forward)  # the function, shared by every instance of the class


@lru_cache(maxsize=512)
def _explicit_parameters(function: Any) -> frozenset[str]:
    try:
        signature = inspect.signature(function)
    except (TypeError, ValueError) as err:
        raise ModelError(f"cannot read the signature of {getattr(function, '__qualname__', function)}: {err}") from err
    explicit = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return frozenset(name for name, p in signature.parameters.items() if p.kind in explicit and name != "self")


def forward_parameters(module: Any) -> frozenset[str]:
    """The keywords ``module.forward`` names explicitly (never what only ``**kwargs`` would take)."""
    return _explicit_parameters(_forward_function(module))


def cache_argument(module: Any, required: bool = True) -> str | None:
    """The name the installed ``module.forward`` gives its KV cache (``cache`` or ``past_key_values``).

    ModelError when it names neither (None instead when not ``required``)."""
    params = forward_parameters(module)
    for name in CACHE_NAMES:
        if name in params:
            return name
    if not required:
        return None
    raise ModelError(
        f"{type(module).__name__}.forward (transformers {transformers_version()}) takes no KV cache: "
        f"it names neither of {', '.join(CACHE_NAMES)} (its parameters: {', '.join(sorted(params))})"
    )


def forward_kwargs(module: Any, **kwargs: Any) -> dict[str, Any]:
    """``kwargs`` as the installed ``module.forward`` names them: the cache under its name, every
    other keyword checked against the signature (ModelError naming the first it does not name)."""
    given = [name for name in CACHE_NAMES if name in kwargs]
    if len(given) > 1:
        raise ModelError(f"a call of {type(module).__name__} passes the KV cache twice ({' and '.join(given)})")
    params = forward_parameters(module)
    out: dict[str, Any] = {}
    for name, value in kwargs.items():
        if name in CACHE_NAMES:
            target = cache_argument(module, required=value is not None)
            if target is not None:  # no cache to pass to a forward that takes none: nothing lost
                out[target] = value
        elif name in params:
            out[name] = value
        else:
            raise ModelError(
                f"{type(module).__name__}.forward (transformers {transformers_version()}) does not name the "
                f"keyword {name!r}: it would land in **kwargs and be ignored silently (it names "
                f"{', '.join(sorted(params))})"
            )
    return out


def call_forward(module: Any, **kwargs: Any) -> Any:
    """``module(**forward_kwargs(module, **kwargs))``: through ``__call__``, so hooks see the pass."""
    return module(**forward_kwargs(module, **kwargs))


def output_cache(output: Any) -> Any:
    """The KV cache a forward returned, under whichever name its output class gives it."""
    if dataclasses.is_dataclass(output) and not isinstance(output, type):
        names = {f.name for f in dataclasses.fields(output)}
    else:
        names = {name for name in CACHE_NAMES if hasattr(output, name)}
    for name in CACHE_NAMES:
        if name in names:
            return getattr(output, name)
    raise ModelError(
        f"{type(output).__name__} (transformers {transformers_version()}) carries no KV cache: "
        f"it has no field {' or '.join(CACHE_NAMES)} (was it called with use_cache=True and "
        "return_dict?)"
    )


def passed_cache(module: Any, kwargs: Mapping[str, Any]) -> Any:
    """The KV cache a call of ``module`` was given (None without one), read by the installed name."""
    name = cache_argument(module, required=False)
    return None if name is None else kwargs.get(name)


def cache_length(cache: Any) -> int:
    """Tokens held by a KV cache: a ``Cache`` object, or the legacy tuple of per-layer
    ``(key [B, heads, T, d], value)`` pairs that transformers 4.40 returns; 0 for None or empty."""
    if cache is None:
        return 0
    if hasattr(cache, "get_seq_length"):
        return int(cache.get_seq_length())
    if isinstance(cache, (tuple, list)):
        first = cache[0] if cache else None
        return 0 if first is None else int(first[0].shape[-2])
    raise ModelError(
        f"a KV cache of type {type(cache).__name__} (transformers {transformers_version()}): expected "
        "a transformers Cache or a tuple of (key, value) pairs per layer"
    )


def map_cache_tensors(value: Any, fn: Any = None) -> Any:
    """A copy of a KV cache (a Cache object of any transformers version, or legacy tuples) with ``fn``
    applied to each tensor (None: the tensors themselves); the structure is copied shallowly."""
    if isinstance(value, torch.Tensor):
        return value if fn is None else fn(value)
    if isinstance(value, (list, tuple)):
        return type(value)(map_cache_tensors(v, fn) for v in value)
    if isinstance(value, dict):
        return {k: map_cache_tensors(v, fn) for k, v in value.items()}
    if hasattr(value, "__dict__") and not isinstance(value, type):
        clone = copy.copy(value)
        clone.__dict__.update({k: map_cache_tensors(v, fn) for k, v in vars(value).items()})
        return clone
    return value


def crop_cache(cache: Any, length: int) -> Any:
    """A copy of a KV cache holding its first ``length`` positions only (either form, any release):
    the key and value tensors ``[B, heads, T, head_dim]`` are sliced, nothing is changed in place.
    Releases disagree on ``DynamicCache.crop`` (5.23 takes the number of positions to remove), and
    4.40's legacy tuples have none."""
    return map_cache_tensors(cache, lambda tensor: tensor[:, :, :length] if tensor.dim() == 4 else tensor)


#: SigLIP's vision tower keeps its embeddings and encoder under ``vision_model.`` up to transformers 5.5
#: and directly under the tower from 5.6 (SiglipVisionModel's own layout change), so a state dict saved
#: under one release misses every vision key under the other.
SIGLIP_WRAPPED, SIGLIP_FLAT = ".vision_tower.vision_model.", ".vision_tower."


def state_in_installed_layout(state: Mapping[str, Any], expected: Any) -> dict[str, Any]:
    """``state`` (a saved state dict) with each SigLIP key that ``expected`` (the module's keys under
    the installed transformers) lacks renamed to the other release's layout where that one is expected;
    every other key as it is."""
    expected = set(expected)

    def installed(key: str) -> str:
        if key in expected:
            return key
        other = (
            key.replace(SIGLIP_WRAPPED, SIGLIP_FLAT, 1)
            if SIGLIP_WRAPPED in key
            else key.replace(SIGLIP_FLAT, SIGLIP_WRAPPED, 1)
        )
        return other if other in expected else key

    return {installed(key): value for key, value in state.items()}


def _gemma_scales_in_forward(decoder: Any) -> bool:
    """Whether ``decoder`` is a Gemma decoder of transformers 4.x, whose forward multiplies
    ``inputs_embeds`` by sqrt(hidden_size); 5.x moved that scale into the embedding module
    (``GemmaTextScaledWordEmbedding``, with an ``embed_scale`` buffer) and takes ``inputs_embeds`` as
    they are."""
    config, embedding = getattr(decoder, "config", None), getattr(decoder, "embed_tokens", None)
    return (
        getattr(config, "model_type", None) == "gemma"
        and embedding is not None
        and not hasattr(embedding, "embed_scale")
    )


def _gemma_scale(decoder: Any, dtype: torch.dtype) -> torch.Tensor:
    return torch.tensor(decoder.config.hidden_size**0.5, dtype=dtype)


def first_layer_embeds(decoder: Any, embedded: torch.Tensor) -> torch.Tensor:
    """What ``decoder``'s embedding module gave (``embedded``) as its first layer reads it when the
    decoder embeds the ids itself (a Gemma's scaled by sqrt(hidden_size)), under any release: for a
    sequence that mixes them with embeddings made otherwise, to pass through :func:`decoder_input_embeds`."""
    return embedded * _gemma_scale(decoder, embedded.dtype) if _gemma_scales_in_forward(decoder) else embedded


def token_embeds(decoder: Any, ids: torch.Tensor) -> torch.Tensor:
    """:func:`first_layer_embeds` of ``decoder.embed_tokens(ids)``."""
    return first_layer_embeds(decoder, decoder.embed_tokens(ids))


def decoder_input_embeds(decoder: Any, embeds: torch.Tensor) -> torch.Tensor:
    """``embeds`` as ``decoder.forward(inputs_embeds=...)`` must receive them for its first layer to read
    ``embeds`` as given (4.x's Gemma multiplies them by sqrt(hidden_size) in its forward). Without it,
    the tiny pi0.5's image tokens and noisy action chunk were scaled by sqrt(width) under 4.40 only
    and its text was not, so the same weights computed another policy there."""
    return embeds / _gemma_scale(decoder, embeds.dtype) if _gemma_scales_in_forward(decoder) else embeds


def config_errors() -> tuple[type[BaseException], ...]:
    """What building a transformers config or model from a bad config.json raises, every release:
    newer huggingface_hub releases validate configs as strict dataclasses (``StrictDataclassError``);
    older ones (the transformers 4.40 profile) have no such class."""
    errors: tuple[type[BaseException], ...] = (OSError, ValueError, RuntimeError, KeyError, TypeError)
    try:
        from huggingface_hub.errors import StrictDataclassError
    except ImportError:
        return errors
    return (*errors, StrictDataclassError)
