"""Adapters: one protocol (:class:`VLAAdapter`) over the model families the toolkit analyses.

- :class:`HFCausalLMAdapter`: plain HF causal LMs (Llama, Gemma, Qwen2, GPT-2), text only.
- :class:`OpenVLAAdapter`: OpenVLA's layout, action tokens decoded without its remote code.
- :class:`PI05Adapter`, :class:`SmolVLAAdapter`: lerobot's pi0.5 / SmolVLA policy layouts.
- ``inspect.load_adapter`` / ``inspect.inspect_model``: build one from a local directory and
  describe it (``vla-steer inspect``); ``inspect.ADAPTER_LOADERS`` is where new families register.
"""

from interp.adapters.hf_causal_lm import HFCausalLMAdapter
from interp.adapters.lerobot import PI05Adapter, SmolVLAAdapter
from interp.adapters.openvla import OpenVLAAdapter
from interp.protocol import (
    POSITION_KINDS,
    ActionNormStats,
    ActionTokenCodec,
    GroupLayout,
    LayerGroup,
    ModelInputs,
    Segment,
    VLAAdapter,
    get_path,
    resolve_path,
    value_vectors_of,
)

__all__ = [
    "POSITION_KINDS",
    "ActionNormStats",
    "ActionTokenCodec",
    "GroupLayout",
    "HFCausalLMAdapter",
    "LayerGroup",
    "ModelInputs",
    "OpenVLAAdapter",
    "PI05Adapter",
    "Segment",
    "SmolVLAAdapter",
    "VLAAdapter",
    "get_path",
    "resolve_path",
    "value_vectors_of",
]
