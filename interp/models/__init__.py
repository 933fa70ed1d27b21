"""The embedded tiny VLA: corpus, tokenizer, architecture and two-stage training.

Heavy modules (torch, transformers) load on first use of a name, so importing this package is cheap.

- :func:`build_corpus` (corpus), :func:`train_tokenizer`, :class:`ActionBins`,
  :func:`action_to_token_ids`, :func:`token_ids_to_action` (tokenizer)
- :class:`TinyVLA`, :class:`TinyVLAConfig`, :class:`NormStats`, :func:`load_base_lm` (tiny_vla)
- :func:`pretrain_base_lm`, :func:`train_policy`, :data:`PRESETS` (train)
- :data:`SHIPPED_CHECKPOINTS`: the trained default policy and its base LM, shipped as package data.
"""
from __future__ import annotations

from importlib import import_module, resources
from pathlib import Path
from typing import Any

_EXPORTS = {
    "build_corpus": "corpus", "SYNONYMS": "corpus",
    "train_tokenizer": "tokenizer", "load_tokenizer": "tokenizer", "ActionBins": "tokenizer",
    "action_to_token_ids": "tokenizer", "token_ids_to_action": "tokenizer", "InstructionEncoder": "tokenizer",
    "TinyVLA": "tiny_vla", "TinyVLAConfig": "tiny_vla", "NormStats": "tiny_vla", "VLAInputs": "tiny_vla",
    "load_base_lm": "tiny_vla", "save_base_lm": "tiny_vla",
    "pretrain_base_lm": "train", "train_policy": "train", "PRESETS": "train", "Preset": "train",
    "TrainResult": "train",
    "read_marker": "io", "MARKER_FILE": "io",
    "run_closed_loop": "closed_loop",
}


def checkpoint_path(name: str = "tiny-vla-default") -> Path:
    """Directory of a shipped checkpoint: "tiny-vla-default" or "base-lm"."""
    return Path(str(resources.files("interp.models") / "checkpoints" / name))


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(f"interp.models.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'interp.models' has no attribute {name!r}")


__all__ = sorted([*_EXPORTS, "checkpoint_path"])
