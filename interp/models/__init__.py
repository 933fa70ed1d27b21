"""The embedded models: the tiny VLA and the tiny pi0.5, their corpus, tokenizer and training.

Heavy modules (torch, transformers) load on first use of a name, so importing this package is cheap.

- :func:`build_corpus` (corpus), :func:`train_tokenizer`, :class:`ActionBins`,
  :func:`action_to_token_ids`, :func:`token_ids_to_action` (tokenizer)
- :class:`TinyVLA`, :class:`TinyVLAConfig`, :class:`NormStats`, :func:`load_base_lm` (the
  ``tiny_vla`` package: configuration, normalization, modeling, io, golden)
- the ``tiny_pi05`` package (the same files): :class:`~interp.models.tiny_pi05.TinyPI05Policy`,
  :func:`~interp.models.tiny_pi05.load_pi05`
- :func:`pretrain_base_lm`, :func:`train_policy`, :data:`PRESETS` (train); ``train_pi05``
- :data:`SHIPPED_CHECKPOINTS`: the trained default policies and their base LMs, shipped as package data.
"""

from __future__ import annotations

from importlib import import_module, resources
from pathlib import Path
from typing import Any

_EXPORTS = {
    "build_corpus": "corpus",
    "SYNONYMS": "corpus",
    "train_tokenizer": "tokenizer",
    "load_tokenizer": "tokenizer",
    "ActionBins": "tokenizer",
    "action_to_token_ids": "tokenizer",
    "token_ids_to_action": "tokenizer",
    "InstructionEncoder": "tokenizer",
    "TinyVLA": "tiny_vla",
    "TinyVLAConfig": "tiny_vla",
    "NormStats": "tiny_vla",
    "VLAInputs": "tiny_vla",
    "load_base_lm": "tiny_vla",
    "save_base_lm": "tiny_vla",
    "pretrain_base_lm": "train",
    "train_policy": "train",
    "PRESETS": "train",
    "Preset": "train",
    "TrainResult": "train",
    "read_marker": "io",
    "MARKER_FILE": "io",
}


#: The checkpoints shipped as package data, by the name every ``--model`` accepts from any directory.
SHIPPED_CHECKPOINTS: dict[str, str] = {
    "tiny-vla-default": "the trained default tiny VLA policy (default preset, seed 0; see TRAINED_BY.md)",
    "base-lm": "the language-pretrained base LM that tiny-vla-default was fine-tuned from",
    "tiny-pi05-default": "the trained tiny pi0.5 (knowledge + action expert; its Gemma base LM in base_lm/; "
    "see TRAINED_BY.md)",
}


def checkpoint_path(name: str = "tiny-vla-default") -> Path:
    """Directory of a shipped checkpoint (a name in :data:`SHIPPED_CHECKPOINTS`)."""
    return Path(str(resources.files("interp.models") / "checkpoints" / name))


def resolve_model(model: str | Path) -> Path:
    """A ``--model`` argument as a directory: an existing path as given (so a folder of that name in
    the working directory wins), else a shipped checkpoint's name (works from any directory), else
    the path as given, for the loader to report as missing."""
    path = Path(model).expanduser()
    if not path.exists() and str(model) in SHIPPED_CHECKPOINTS:
        return checkpoint_path(str(model))
    return path


def shipped_checkpoints() -> list[dict[str, Any]]:
    """Name, kind (from the marker file), path, size on disk and description of each shipped checkpoint."""
    import json

    rows = []
    for name, description in SHIPPED_CHECKPOINTS.items():
        path = checkpoint_path(name)
        files = [f for f in path.rglob("*") if f.is_file()] if path.is_dir() else []
        try:
            kind = json.loads((path / "vla_steer_tiny_vla.json").read_text()).get("kind")
        except (OSError, ValueError, AttributeError):
            kind = None
        rows.append(
            {
                "name": name,
                "kind": kind,
                "path": str(path),
                "exists": path.is_dir() and kind is not None,
                "bytes": sum(f.stat().st_size for f in files),
                "description": description,
            }
        )
    return rows


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(f"interp.models.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'interp.models' has no attribute {name!r}")


__all__ = sorted([*_EXPORTS, "checkpoint_path", "resolve_model", "shipped_checkpoints", "SHIPPED_CHECKPOINTS"])
