"""The policy a run names: 'random', 'expert', or a model directory loaded through its adapter."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from interp.adapters.inspect import LoadOptions, load_adapter
from interp.adapters.sanity import require_sane
from rollouts.episode import RandomPolicy
from rollouts.experts import ExpertPolicy


def load_policy(model: str, seed: int = 0, options: Any = None):
    """'random', 'expert', or a model directory (any adapter; ``options``: its
    :class:`interp.adapters.inspect.LoadOptions`). A model other than the embedded ones (checked by
    their golden outputs as they load) must pass the cheap sanity checks first
    (:func:`interp.adapters.sanity.require_sane`: ModelError naming each failed check)."""
    if model == "random":
        return RandomPolicy(seed)
    if model == "expert":
        return ExpertPolicy()
    options = options or LoadOptions()
    adapter = load_adapter(Path(model), options.trust_remote_code, options.unnorm_key)
    require_sane(adapter, model)
    return adapter
