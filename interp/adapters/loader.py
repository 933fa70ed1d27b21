"""The policy a run names: 'random', 'expert', or a model directory loaded through its adapter."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from interp.adapters.inspect import LoadOptions, load_adapter
from interp.adapters.sanity import require_sane
from rollouts.episode import RandomPolicy
from rollouts.experts import ExpertPolicy
from vla_steer.errors import ModelError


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
    if options.device != "cpu":
        place_on_device(adapter, options.device, model)
    return adapter


def place_on_device(adapter: Any, device: str, model: str = "") -> None:
    """Move the adapter's model to ``device`` (``cuda``, ``cuda:N``); observations go there as they
    come in and actions come back to the CPU, where the envs run. Only adapters that place their
    own inputs (``places_inputs_on_device``: the tiny VLA) can; ModelError for the rest or when no
    such device is visible."""
    import torch

    try:
        target = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise ModelError(f"--device {device!r}: not a torch device ({err}); expected cpu, cuda or cuda:N") from None
    if target.type == "cuda" and not torch.cuda.is_available():
        raise ModelError(f"--device {device}: no CUDA device is visible here (torch.cuda.is_available() is False)")
    if not getattr(adapter, "places_inputs_on_device", False):
        kind = getattr(adapter, "name", type(adapter).__name__)
        raise ModelError(
            f"--device {device}: the {kind} adapter of {model or 'this model'} runs on the CPU only "
            "(its inputs are built there); the tiny VLA runs on a device"
        )
    adapter.model.to(target)
