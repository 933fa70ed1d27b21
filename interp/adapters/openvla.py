"""OpenVLA (and any module in its attribute layout), without OpenVLA's remote code.

Resolved layout (that of ``OpenVLAForActionPrediction``)::

    vision_backbone                         pixel_values -> patch features [1, P, d_vision]
    projector                               patch features -> [1, P, d_model]
    language_model.model.layers.{i}         Llama decoder layers
    language_model.model.layers.{i}.mlp.down_proj
    language_model.model.norm, language_model.model.embed_tokens, language_model.lm_head

Prompt: ``In: What action should the robot take to {instruction.lower()}?\\nOut:`` tokenised with
BOS, plus the empty token (id 29871, Llama's "▁") that OpenVLA's ``predict_action`` appends.
Sequence the decoder sees: ``[BOS] [P image patches] [prompt tokens...]`` (image right after BOS).
Actions: 7 tokens decoded greedily with a KV cache; ``id -> bin_centers[clip(32000 - id - 1, 0,
254)]`` over 256 uniform bins on [-1, 1]; un-normalised with the q01/q99 statistics where the mask
is true. The real checkpoint's remote code needs transformers 4.40 and timm 0.9: load it in that
environment (``load_adapter(path, trust_remote_code=True)``, see interp.adapters.remote_code) or
hand a module built there to this adapter.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from interp.protocol import (
    ActionNormStats,
    ActionTokenCodec,
    GroupLayout,
    ModelInputs,
    Segment,
    VLAAdapter,
    get_path,
    module_dtype,
)
from vla_steer.errors import ModelError

PROMPT_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut:"
#: Llama's "▁" token; OpenVLA appends it to every prompt before generating actions.
LLAMA_EMPTY_TOKEN_ID = 29871

ImageProcessor = Callable[[np.ndarray], torch.Tensor]


def default_pixel_values(image: np.ndarray) -> torch.Tensor:
    """HxWx3 uint8 -> float ``[1, 3, H, W]`` in [0, 1]. The real OpenVLA needs its own
    processor (resize to 224, two normalisations stacked into 6 channels): pass it instead."""
    array = np.ascontiguousarray(np.asarray(image))
    if array.ndim != 3 or array.shape[-1] != 3:
        raise ModelError(f"observation image has shape {array.shape}; expected (H, W, 3)")
    return torch.from_numpy(array).permute(2, 0, 1).float().div(255.0).unsqueeze(0)


def _is_llama_tokenizer(tokenizer: Any) -> bool:
    """True when id 29871 is Llama's "▁" (so OpenVLA's empty-token rule applies)."""
    try:
        return tokenizer.convert_ids_to_tokens(LLAMA_EMPTY_TOKEN_ID) == "▁"
    except (IndexError, KeyError, TypeError, ValueError):
        return False


class OpenVLAAdapter(VLAAdapter):
    """OpenVLA's layout. ``norm_stats``: an :class:`ActionNormStats`, a mapping with q01 / q99 /
    mask, or None to read ``module.config.norm_stats[unnorm_key]["action"]`` as OpenVLA does.
    ``append_empty_token``: None means "if the tokenizer is Llama's"."""

    name = "openvla"
    LAYOUTS = {
        "language": GroupLayout(
            layers=("language_model.model.layers",),
            down_proj=("mlp.down_proj",),
            final_norm=("language_model.model.norm",),
        )
    }
    DECODER = ("language_model.model",)
    INPUT_EMBEDDING = ("language_model.model.embed_tokens",)
    UNEMBEDDING = ("language_model.lm_head",)

    def __init__(
        self,
        module: nn.Module,
        tokenizer: Any,
        norm_stats: ActionNormStats | Mapping[str, Any] | None = None,
        *,
        unnorm_key: str | None = None,
        codec: ActionTokenCodec | None = None,
        append_empty_token: bool | None = None,
        image_processor: ImageProcessor | None = None,
        image_key: str = "image",
        image_size: int = 224,
        action_dim: int = 7,
    ) -> None:
        super().__init__(module, tokenizer)
        self._require_tokenizer()
        self.action_codec = codec or ActionTokenCodec()
        self._unchosen_keys: list[str] = []
        self.norm_stats = self._norm_stats(norm_stats, unnorm_key)
        self.append_empty_token = _is_llama_tokenizer(tokenizer) if append_empty_token is None else append_empty_token
        self.image_processor = image_processor or default_pixel_values
        self.image_key = image_key
        self.image_size = image_size  # the side of the frames blank_observation makes
        self.action_dim = action_dim
        self._vision = self._vision_modules()

    def _norm_stats(self, given: ActionNormStats | Mapping[str, Any] | None, key: str | None) -> ActionNormStats | None:
        if isinstance(given, ActionNormStats):
            return given
        if given is not None:
            return ActionNormStats.from_mapping(given)
        stats = getattr(getattr(self.module, "config", None), "norm_stats", None)
        if stats is None:
            return None  # act() will say norm stats are needed; structure analysis works without
        if key is None and len(stats) != 1:
            self._unchosen_keys = sorted(stats)  # structure analysis needs no stats: act() says to pick one
            return None
        key = key or next(iter(stats))
        if key not in stats:
            raise ModelError(f"unnorm_key {key!r} (--unnorm-key) not in config.norm_stats; it has {sorted(stats)}")
        return ActionNormStats.from_mapping(stats[key]["action"])

    def _vision_modules(self) -> tuple[nn.Module, nn.Module] | None:
        backbone, projector = get_path(self.module, "vision_backbone"), get_path(self.module, "projector")
        if (backbone is None) != (projector is None):
            raise ModelError("OpenVLA layout needs both 'vision_backbone' and 'projector' (or neither); found one")
        return None if backbone is None else (backbone, projector)

    # ---- prompt and positions ---------------------------------------------------------------
    def prompt(self, instruction: str) -> str:
        return PROMPT_TEMPLATE.format(instruction=instruction.lower())

    def prompt_ids(self, instruction: str) -> list[int]:
        """BOS + prompt tokens (+ 29871 when ``append_empty_token``), as OpenVLA feeds them."""
        ids = self.encode_text(self.prompt(instruction), add_special_tokens=True)
        if self.append_empty_token and ids[-1] != LLAMA_EMPTY_TOKEN_ID:
            ids.append(LLAMA_EMPTY_TOKEN_ID)
        return ids

    def image_embeds(self, observation: Mapping[str, Any]) -> torch.Tensor:
        """``[1, P, d_model]``: projected patch features of the observation's image."""
        if self._vision is None:
            raise ModelError(f"{type(self.module).__name__} has no vision_backbone/projector")
        if "pixel_values" in observation:
            pixels = torch.as_tensor(observation["pixel_values"])
            pixels = pixels.unsqueeze(0) if pixels.ndim == 3 else pixels
        elif self.image_key in observation:
            pixels = self.image_processor(observation[self.image_key])
        else:
            raise ModelError(f"observation needs 'pixel_values' or {self.image_key!r}; it has {sorted(observation)}")
        backbone, projector = self._vision
        return projector(backbone(pixels.to(module_dtype(backbone))))

    def _segments(self, instruction: str, observation: Mapping[str, Any] | None) -> list[Segment]:
        ids = self.prompt_ids(instruction)
        bos = self.tokenizer.bos_token_id
        head, rest = (ids[:1], ids[1:]) if bos is not None and ids[0] == bos else ([], ids)
        segments = [Segment("bos", token_ids=head)] if head else []
        if observation is not None and self._vision is not None:
            segments.append(Segment("image", embeds=self.image_embeds(observation)))
        return segments + [Segment("instruction", token_ids=rest)]

    def build_inputs(
        self, instruction: str, observation: Mapping[str, Any] | None = None, action: np.ndarray | None = None
    ) -> ModelInputs:
        """Without ``action``: the prefill pass before decoding. With a raw 7-D ``action``: its
        7 action tokens appended (teacher forcing), marked as ``action`` positions."""
        segments = self._segments(instruction, observation)
        if action is not None:
            normalized = self._stats().normalize(np.asarray(action, dtype=np.float64))
            segments.append(Segment("action", token_ids=[int(t) for t in self.action_codec.encode(normalized)]))
        return self._assemble(segments)

    # ---- acting -----------------------------------------------------------------------------
    def blank_observation(self, level: int) -> dict[str, np.ndarray] | None:
        if self._vision is None:
            return None
        return {self.image_key: np.full((self.image_size, self.image_size, 3), level, dtype=np.uint8)}

    def _stats(self) -> ActionNormStats:
        if self.norm_stats is None and self._unchosen_keys:
            raise ModelError(
                f"config.norm_stats has keys {self._unchosen_keys}: pick the dataset whose action "
                "statistics un-normalise actions with unnorm_key= (--unnorm-key)"
            )
        if self.norm_stats is None:
            raise ModelError("OpenVLA actions need norm stats (q01, q99, mask): pass norm_stats=")
        return self.norm_stats

    def decode_actions(self, token_ids: list[int] | np.ndarray) -> np.ndarray:
        """Action token ids -> un-normalised actions (OpenVLA's decode)."""
        return self._stats().unnormalize(self.action_codec.decode(np.asarray(token_ids)))

    def act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        """Greedy-decode ``action_dim`` tokens after the prompt and image; return the action."""
        self._stats()  # fail before any compute when the stats are missing
        if self._vision is not None and observation is None:
            raise ModelError("OpenVLA act() needs an observation with an image")
        tokens = self.greedy_decode(self.build_inputs(instruction, observation), self.action_dim)
        return self.decode_actions(tokens).astype(np.float64)
