"""Saving and loading the tiny pi0.5: tiny_pi05.json, model.safetensors (tied weights stored once),
the tokenizer, norm_stats.json, the golden outputs (:mod:`interp.models.tiny_pi05.golden`) and the
marker, written last."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from interp.models.golden import write_golden
from interp.models.io import read_json, require_files, require_saved, write_marker
from interp.models.tiny_pi05.configuration import CONFIG_FILE, NORM_FILE, WEIGHTS_FILE, TinyPI05Config
from interp.models.tiny_pi05.golden import make_pi05_golden, verify_pi05
from interp.models.tiny_pi05.modeling import TinyPI05Policy
from interp.models.tiny_vla.io import load_weights
from interp.models.tokenizer import load_tokenizer
from vla_steer.errors import ModelError


def save_pi05(policy: TinyPI05Policy, directory: str | Path, provenance: Mapping[str, Any] | None = None) -> Path:
    """tiny_pi05.json + model.safetensors (tied weights stored once) + tokenizer + norm_stats.json + the
    golden outputs (:mod:`interp.models.tiny_pi05.golden`: action chunks from seeded noise) + the marker, last."""
    from safetensors.torch import save_model

    golden = make_pi05_golden(policy)  # before any file
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    save_model(policy, str(directory / WEIGHTS_FILE))
    policy.tokenizer.save_pretrained(str(directory))
    (directory / CONFIG_FILE).write_text(json.dumps(policy.config.to_json(), indent=2))
    (directory / NORM_FILE).write_text(json.dumps(policy.norm, indent=2))
    write_golden(directory, *golden)
    write_marker(directory, "tiny_pi05", provenance or {})
    return directory


def load_pi05(directory: str | Path, verify: bool = True) -> TinyPI05Policy:
    """A saved tiny pi0.5 (ModelError naming a missing or malformed file). With ``verify`` its golden
    chunks are recomputed and a ModelError names the first that differs from the stored one."""
    directory = require_saved(directory, "tiny_pi05", "tiny pi0.5", "load it with the loader of its kind")
    require_files(directory, (CONFIG_FILE, WEIGHTS_FILE, NORM_FILE))
    config = TinyPI05Config.from_json(read_json(directory / CONFIG_FILE, "config"), str(directory / CONFIG_FILE))
    tokenizer = load_tokenizer(directory)
    if len(tokenizer) != config.vocab_size:
        raise ModelError(
            f"{directory / CONFIG_FILE}: vocab_size {config.vocab_size} but the tokenizer has {len(tokenizer)} tokens"
        )
    policy = TinyPI05Policy(config, tokenizer, read_json(directory / NORM_FILE, "normalisation statistics"))
    load_weights(policy, directory / WEIGHTS_FILE, directory / CONFIG_FILE)
    if verify:
        verify_pi05(policy, directory)
    return policy.eval()
