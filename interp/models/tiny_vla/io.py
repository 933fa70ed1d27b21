"""Saving and loading the tiny VLA and its base LM, and strict safetensors weight loading.

A tiny-VLA directory: config.json, model.safetensors, tokenizer files, action_bins.json,
norm_stats.json, the golden outputs (:mod:`interp.models.tiny_vla.golden`) and the marker, written
last. A base-LM directory is a plain HF ``LlamaForCausalLM`` (or ``GemmaForCausalLM``) directory
with its tokenizer, golden.json and the marker.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from torch import nn

from interp.hf_compat import config_errors, state_in_installed_layout
from interp.models.golden import write_golden
from interp.models.io import read_json, require_files, require_saved, write_marker
from interp.models.tiny_vla.configuration import (
    ACTION_BINS_FILE,
    BASE_LM_FILES,
    CONFIG_FILE,
    MODEL_FILES,
    NORM_STATS_FILE,
    TOKENIZER_FILE,
    WEIGHTS_FILE,
    TinyVLAConfig,
)
from interp.models.tiny_vla.golden import make_lm_golden, make_policy_golden, verify_lm, verify_policy
from interp.models.tiny_vla.normalization import NormStats
from interp.models.tokenizer import ActionBins, load_tokenizer
from vla_steer.errors import ModelError
from vla_steer.files import atomic_path, check_finite, write_json_atomic


# ---- the tiny VLA -------------------------------------------------------------------------------
def save_policy(
    model: nn.Module,
    directory: str | Path,
    provenance: Mapping[str, Any] | None = None,
    golden_observations: Sequence[Mapping[str, Any]] | None = None,
    golden_instructions: Sequence[str] | None = None,
) -> Path:
    """Write a tiny VLA's directory (``TinyVLA.save_pretrained``); its golden samples are computed
    before any file is written, so a broken environment leaves nothing behind."""
    from safetensors.torch import save_file

    golden = make_policy_golden(model, golden_observations, golden_instructions)  # before any file
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    write_json_atomic(directory / CONFIG_FILE, model.config.to_dict())
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}

    with atomic_path(directory / WEIGHTS_FILE) as tmp:
        save_file(state, str(tmp), metadata={"format": "pt", "model_type": "tiny_vla"})
    model.tokenizer.save_pretrained(str(directory))
    model.bins.save(directory / ACTION_BINS_FILE)
    write_json_atomic(directory / NORM_STATS_FILE, model.norm_stats.to_json())
    write_golden(directory, *golden)
    write_marker(directory, "tiny_vla", provenance or {})
    return directory


def load_policy(
    directory: str | Path, build: Callable[[TinyVLAConfig, Any, NormStats], nn.Module], verify: bool = True
) -> Any:
    """A saved tiny VLA (``TinyVLA.from_pretrained``): ``build(config, tokenizer, norm_stats)`` makes
    the model the weights load into; ModelError naming the file that is missing or inconsistent, or
    (with ``verify``) the first golden sample whose action ids changed."""
    directory = require_saved(directory, "tiny_vla", "model", "a base LM: load it with load_base_lm()")
    require_files(directory, MODEL_FILES)
    config = TinyVLAConfig.from_dict(read_json(directory / CONFIG_FILE, "config"), str(directory / CONFIG_FILE))
    tokenizer = load_tokenizer(directory)
    bins = ActionBins.from_json(read_json(directory / ACTION_BINS_FILE), str(directory / ACTION_BINS_FILE))
    _check_vocab(directory, config.vocab_size, len(tokenizer), bins)
    norm = NormStats.from_json(
        read_json(directory / NORM_STATS_FILE),
        config.action_dim,
        config.state_dim,
        config.scene_dim,
        str(directory / NORM_STATS_FILE),
    )
    model = build(config, tokenizer, norm)
    load_weights(model, directory / WEIGHTS_FILE, directory / CONFIG_FILE)
    if verify:
        verify_policy(model, directory)
    return model.eval()


def _check_vocab(directory: Path, config_vocab: int, tokenizer_vocab: int, bins: ActionBins) -> None:
    if tokenizer_vocab != config_vocab:
        raise ModelError(
            f"{directory / CONFIG_FILE}: vocab_size {config_vocab} but {directory / TOKENIZER_FILE} "
            f"has {tokenizer_vocab} tokens"
        )
    if bins.vocab_size != config_vocab:
        raise ModelError(
            f"{directory / ACTION_BINS_FILE}: vocab_size {bins.vocab_size} but "
            f"{directory / CONFIG_FILE} says {config_vocab}"
        )


# ---- weights --------------------------------------------------------------------------------------
def load_weights(module: nn.Module, path: Path, config_path: Path | None = None) -> None:
    """Strictly load a safetensors state dict; ModelError naming the file on any mismatch."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as err:
        raise ModelError(f"{path}: not a readable safetensors file: {err}") from err
    check_finite(state, path, ModelError)
    expected = module.state_dict()
    state = state_in_installed_layout(state, expected)  # a tiny pi0.5 saved under another release
    # A tied weight (Gemma's lm_head = embed_tokens) is saved once; the others sharing it are not missing.
    stored = {expected[k].data_ptr() for k in state if k in expected}
    missing = sorted(k for k in set(expected) - set(state) if expected[k].data_ptr() not in stored)
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(state) & set(expected) if state[k].shape != expected[k].shape)
    if missing or unexpected or wrong:
        detail = "; ".join(
            f"{name} {keys[:4]}{'...' if len(keys) > 4 else ''}"
            for name, keys in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong))
            if keys
        )
        raise ModelError(f"{path} does not match {config_path or 'the config'}: {detail}")
    module.load_state_dict(state, strict=not missing and len(state) == len(expected))


# ---- the base LM --------------------------------------------------------------------------------
def save_base_lm(
    model: nn.Module,
    tokenizer: Any,
    directory: str | Path,
    provenance: Mapping[str, Any] | None = None,
    golden_prompts: Sequence[str] | None = None,
) -> Path:
    """A plain HF LlamaForCausalLM directory (config.json + model.safetensors) + tokenizer + golden.json
    (a few prompts and their greedy next-token ids, which loading recomputes) + marker."""
    golden = make_lm_golden(model, tokenizer, golden_prompts)  # before any file
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(directory), safe_serialization=True)
    tokenizer.save_pretrained(str(directory))
    write_golden(directory, golden)
    write_marker(directory, "base_lm", provenance or {})
    return directory


def load_base_lm(directory: str | Path, verify: bool = True) -> tuple[nn.Module, Any]:
    """(LlamaForCausalLM or GemmaForCausalLM, tokenizer) of a saved base LM; ModelError naming a missing/bad file, and
    (with ``verify``, the default) naming the first golden prompt whose greedy ids changed."""
    import transformers

    directory = require_saved(directory, "base_lm", "base LM", "a policy: load it with TinyVLA.from_pretrained")
    require_files(directory, BASE_LM_FILES)
    raw = read_json(directory / CONFIG_FILE, "config")
    if not isinstance(raw, dict):
        raise ModelError(f"{directory / CONFIG_FILE}: holds a JSON {type(raw).__name__}, not an object")
    # llama: the tiny VLA's; gemma: the tiny pi0.5's knowledge expert before it became a policy
    classes = {"llama": ("LlamaConfig", "LlamaForCausalLM"), "gemma": ("GemmaConfig", "GemmaForCausalLM")}
    if raw.get("model_type") not in classes:
        raise ModelError(
            f"{directory / CONFIG_FILE}: model_type {raw.get('model_type')!r}; expected one of "
            f"{', '.join(repr(k) for k in classes)}"
        )
    config_class, model_class = (getattr(transformers, name) for name in classes[raw["model_type"]])
    tokenizer = load_tokenizer(directory)
    try:  # transformers checks the fields' types; a negative size fails when the model is built
        config = config_class.from_pretrained(str(directory), local_files_only=True)
        if config.vocab_size != len(tokenizer):
            raise ModelError(
                f"{directory / CONFIG_FILE}: vocab_size {config.vocab_size} but "
                f"{directory / TOKENIZER_FILE} has {len(tokenizer)} tokens"
            )
        model = model_class(config)
    except config_errors() as err:
        raise ModelError(f"{directory / CONFIG_FILE}: not a valid {config_class.__name__} ({err})") from None
    load_weights(model, directory / WEIGHTS_FILE, directory / CONFIG_FILE)
    if verify:
        verify_lm(model, tokenizer, directory)
    return model.eval(), tokenizer
