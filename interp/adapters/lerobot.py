"""pi0.5 and SmolVLA over lerobot's attribute layouts (``PI05Policy`` / ``SmolVLAPolicy``).

Both are a VLM (the "knowledge" expert) plus a smaller action expert that attends to the VLM's
prefix. The adapter's root module is the policy itself; resolved layouts:

pi0.5 (``PI05Adapter``), with ``PG = model.paligemma_with_expert.paligemma``::

    knowledge  PG.model.language_model.layers.{i}(.mlp.down_proj)    final norm PG.model.language_model.norm
    action     model.paligemma_with_expert.gemma_expert.model.layers.{i}(.mlp.down_proj)
    embedding  PG.model.language_model.embed_tokens; unembedding PG.lm_head (tied to it)
    prefix     [image tokens per camera] [prompt "Task: {task}, State: {bins};\\nAction: "]

SmolVLA (``SmolVLAAdapter``), with ``VLM = model.vlm_with_expert.vlm``::

    vlm        VLM.model.text_model.layers.{i}(.mlp.down_proj)       final norm VLM.model.text_model.norm
    expert     model.vlm_with_expert.lm_expert.layers.{i}(.mlp.down_proj)
    embedding  VLM.model.text_model.embed_tokens; unembedding VLM.lm_head
    prefix     [image tokens per camera] [task tokens] [one projected state token, model.state_proj]

``forward`` runs the prefix through the knowledge expert alone, with causal attention, on
embeddings as the HF model computes them: enough to capture and steer the VLM's residual stream
at known positions. The action expert's layers run only inside the policy's own
``select_action`` (lerobot's joint-attention forward), which is what ``act`` calls. lerobot needs
Python >= 3.12, so on this Python 3.11 toolkit the policy is built in a lerobot environment.
"""
from __future__ import annotations

from abc import abstractmethod
from collections.abc import Mapping
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from interp.adapters.base import GroupLayout, Segment, VLAAdapter, get_path, module_dtype
from interp.hf_compat import call_forward
from vla_steer.errors import ModelError

Processor = Callable[[Any], Any]


class LeRobotAdapter(VLAAdapter):
    """What pi0.5 and SmolVLA share: camera handling, the prefix and ``act`` delegation.

    ``observation`` keys: ``pixel_values`` (float ``[n_cameras, 3, H, W]`` or ``[3, H, W]``, already
    preprocessed for the vision tower) and optionally ``state`` (1-D, already normalised to
    [-1, 1]). ``act`` hands ``{**observation, "task": [instruction]}`` to ``preprocessor`` (lerobot's
    policy preprocessor, when given), then to ``select_action``, then to ``postprocessor``.
    """

    policy_class: str = "a lerobot policy"

    def __init__(
        self,
        module: nn.Module,
        tokenizer: Any = None,
        *,
        preprocessor: Processor | None = None,
        postprocessor: Processor | None = None,
    ) -> None:
        super().__init__(module, tokenizer)
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor

    # ---- prefix -----------------------------------------------------------------------------
    @abstractmethod
    def _image_embeds(self, pixels: torch.Tensor) -> torch.Tensor:
        """``[1, 3, H, W]`` -> ``[1, P, d_model]`` for one camera."""

    def _image_segments(self, observation: Mapping[str, Any] | None) -> list[Segment]:
        if observation is None or "pixel_values" not in observation:
            return []
        pixels = torch.as_tensor(observation["pixel_values"])
        pixels = pixels.unsqueeze(0) if pixels.ndim == 3 else pixels
        dtype = module_dtype(self._decoder)
        return [Segment("image", embeds=self._image_embeds(cam.unsqueeze(0).to(dtype))) for cam in pixels]

    # ---- acting -----------------------------------------------------------------------------
    def act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        select = getattr(self.module, "select_action", None)
        if not callable(select):
            raise ModelError(
                f"{self.name} act() delegates to {self.policy_class}.select_action(batch), and "
                f"{type(self.module).__name__} has none: build the policy with lerobot (it needs "
                "Python >= 3.12) and pass it, with its pre/postprocessors, to this adapter"
            )
        batch: Any = {**observation, "task": [instruction]}
        if self.preprocessor is not None:
            batch = self.preprocessor(batch)
        with torch.no_grad():
            action = select(batch)
        if self.postprocessor is not None:
            action = self.postprocessor(action)
        return torch.as_tensor(action).detach().float().cpu().numpy().reshape(-1).astype(np.float64)


# ---- pi0.5 ----------------------------------------------------------------------------------
_PG = "model.paligemma_with_expert.paligemma"
_GEMMA_EXPERT = "model.paligemma_with_expert.gemma_expert.model"


def discretize_state(state: np.ndarray, n_bins: int = 256) -> np.ndarray:
    """pi0.5's text-state bins: a normalised state in [-1, 1] -> integers 0..n_bins-1."""
    edges = np.linspace(-1.0, 1.0, n_bins + 1)[:-1]
    return np.digitize(np.asarray(state, dtype=np.float64), bins=edges) - 1


class PI05Adapter(LeRobotAdapter):
    """lerobot's ``PI05Policy`` layout: PaliGemma knowledge expert + Gemma action expert."""

    name = "pi05"
    policy_class = "lerobot's PI05Policy"
    LAYOUTS = {
        "knowledge": GroupLayout(
            layers=(f"{_PG}.model.language_model.layers",), final_norm=(f"{_PG}.model.language_model.norm",)
        ),
        "action": GroupLayout(layers=(f"{_GEMMA_EXPERT}.layers",), final_norm=(f"{_GEMMA_EXPERT}.norm",)),
    }
    DECODER = (f"{_PG}.model.language_model",)
    INPUT_EMBEDDING = (f"{_PG}.model.language_model.embed_tokens",)
    UNEMBEDDING = (f"{_PG}.lm_head", f"{_PG}.model.language_model.embed_tokens")  # tied

    def _image_embeds(self, pixels: torch.Tensor) -> torch.Tensor:
        features = get_path(self.module, f"{_PG}.model").get_image_features(pixels)
        return getattr(features, "pooler_output", features)  # transformers 5 wraps the projection

    def _segments(self, instruction: str, observation: Mapping[str, Any] | None) -> list[Segment]:
        task = instruction.strip().replace("_", " ").replace("\n", " ")
        state = None if observation is None else observation.get("state")
        if state is None:
            text = [("instruction", f"Task: {task};\nAction: ")]
        else:
            bins = " ".join(str(int(b)) for b in discretize_state(np.asarray(state).reshape(-1)))
            text = [("instruction", f"Task: {task}, State: "), ("state", bins), ("instruction", ";\nAction: ")]
        segments = self._image_segments(observation)
        for index, (kind, piece) in enumerate(text):
            segments.append(Segment(kind, token_ids=self.encode_text(piece, add_special_tokens=index == 0)))
        return segments


# ---- SmolVLA --------------------------------------------------------------------------------
_VLM = "model.vlm_with_expert.vlm"


class SmolVLAAdapter(LeRobotAdapter):
    """lerobot's ``SmolVLAPolicy`` layout: SmolVLM text model + a narrower ``lm_expert``."""

    name = "smolvla"
    policy_class = "lerobot's SmolVLAPolicy"
    LAYOUTS = {
        "vlm": GroupLayout(layers=(f"{_VLM}.model.text_model.layers",), final_norm=(f"{_VLM}.model.text_model.norm",)),
        "expert": GroupLayout(
            layers=("model.vlm_with_expert.lm_expert.layers",), final_norm=("model.vlm_with_expert.lm_expert.norm",)
        ),
    }
    DECODER = (f"{_VLM}.model.text_model",)
    INPUT_EMBEDDING = (f"{_VLM}.model.text_model.embed_tokens",)
    UNEMBEDDING = (f"{_VLM}.lm_head",)

    def _image_embeds(self, pixels: torch.Tensor) -> torch.Tensor:
        vlm = get_path(self.module, f"{_VLM}.model")
        return vlm.connector(call_forward(vlm.vision_model, pixel_values=pixels).last_hidden_state)

    def _state_embeds(self, state: Any) -> torch.Tensor:
        """A 1-D state, zero-padded to ``state_proj.in_features`` as lerobot pads it -> ``[1, 1, d]``."""
        proj = get_path(self.module, "model.state_proj")
        if proj is None:
            raise ModelError("observation has a 'state' but the policy has no 'model.state_proj'")
        flat = torch.as_tensor(np.asarray(state, dtype=np.float32).reshape(-1))
        if flat.numel() > proj.in_features:
            raise ModelError(f"state has {flat.numel()} values; model.state_proj takes at most {proj.in_features}")
        padded = torch.zeros(proj.in_features).index_copy(0, torch.arange(flat.numel()), flat)
        return proj(padded.to(proj.weight.dtype)).reshape(1, 1, -1)

    def _segments(self, instruction: str, observation: Mapping[str, Any] | None) -> list[Segment]:
        segments = self._image_segments(observation)
        segments.append(Segment("instruction", token_ids=self.encode_text(f"{instruction}\n", add_special_tokens=True)))
        if observation is not None and observation.get("state") is not None:
            segments.append(Segment("state", embeds=self._state_embeds(observation["state"])))
        return segments
