"""Plain Hugging Face causal language models (Llama, Gemma, Qwen2, GPT-2 families).

Used for text-only analysis, such as the tiny VLA's base LM before VLA fine-tuning (the analogue
of Gemma-2B before it became pi0.5). Resolved layouts:

- Llama / Gemma / Qwen2: ``model.layers.{i}``, ``model.layers.{i}.mlp.down_proj`` (nn.Linear),
  ``model.norm``, ``model.embed_tokens``, ``lm_head`` (Gemma ties it to the embedding).
- GPT-2: ``transformer.h.{i}``, ``transformer.h.{i}.mlp.c_proj`` (a Conv1D whose weight is
  already ``[d_ffn, d_model]``), ``transformer.ln_f``, ``transformer.wte``, ``lm_head`` (tied).

Positions: every token of the text, BOS included, is an ``instruction`` position.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from interp.protocol import GroupLayout, Segment, VLAAdapter
from vla_steer.errors import ModelError


class HFCausalLMAdapter(VLAAdapter):
    """A text-only model: structure and positions, but no ``act``."""

    name = "hf_causal_lm"
    LAYOUTS = {
        "language": GroupLayout(
            layers=("model.layers", "transformer.h"),
            down_proj=("mlp.down_proj", "mlp.c_proj"),
            final_norm=("model.norm", "transformer.ln_f"),
        )
    }
    DECODER = ("model", "transformer")
    INPUT_EMBEDDING = ("model.embed_tokens", "transformer.wte")
    UNEMBEDDING = ("lm_head", "model.embed_tokens", "transformer.wte")

    def _segments(self, instruction: str, observation: Mapping[str, Any] | None) -> list[Segment]:
        return [Segment("instruction", token_ids=self.encode_text(instruction, add_special_tokens=True))]

    def act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        raise ModelError(
            f"{type(self.module).__name__} is a text-only language model: it has no action head; "
            "act() needs a VLA (the tiny VLA, OpenVLA, pi0.5 or SmolVLA)"
        )
