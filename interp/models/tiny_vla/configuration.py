"""The tiny VLA's configuration (:class:`TinyVLAConfig`, saved as config.json) and the names of the
files a saved tiny-VLA directory holds."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from interp.models.io import CAMERA_OBS_KEYS, MARKER_FILE
from vla_steer.errors import ModelError
from vla_steer.files import check_fields

CONFIG_FILE, WEIGHTS_FILE = "config.json", "model.safetensors"
NORM_STATS_FILE, ACTION_BINS_FILE = "norm_stats.json", "action_bins.json"
TOKENIZER_FILE = "tokenizer.json"
MODEL_FILES = (MARKER_FILE, CONFIG_FILE, WEIGHTS_FILE, TOKENIZER_FILE, ACTION_BINS_FILE, NORM_STATS_FILE)
BASE_LM_FILES = (MARKER_FILE, CONFIG_FILE, WEIGHTS_FILE, TOKENIZER_FILE)

#: Camera name -> key of the LIBERO demo ``obs`` group (the env observation keys: interp.models.io).
CAMERA_DEMO_KEYS = {"agentview": "agentview_rgb", "eye_in_hand": "eye_in_hand_rgb"}
POSITION_KINDS = ("image", "instruction", "state", "action")
#: The config's whole numbers that may be 0 (token ids, optional features); every other one is a size, >= 1.
ZERO_OK = ("pad_token_id", "bos_token_id", "eos_token_id", "state_fourier", "scene_dim")
#: The image encoders ``image_encoder`` names (their classes: interp.models.tiny_vla.modeling.ENCODERS).
IMAGE_ENCODERS = ("keypoints", "grid")


def grid_stages(size: int, n_tokens: int) -> int:
    """How many stride-2 convolutions take a ``size`` map to ``sqrt(n_tokens)`` per side."""
    side = int(round(math.sqrt(n_tokens)))
    stages = math.log2(size / side) if side * side == n_tokens else -1
    if stages < 0 or stages != int(stages):
        raise ModelError(
            f"grid encoder: {n_tokens} tokens must be a square whose side divides the "
            f"{size}x{size} patch map by a power of 2"
        )
    return int(stages)


@dataclass
class TinyVLAConfig:
    """Architecture of the tiny VLA (decoder sizes follow Llama's names in ``llama_config``)."""

    vocab_size: int
    pad_token_id: int = 0
    bos_token_id: int = 1
    eos_token_id: int = 2
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    n_kv_heads: int = 4
    d_ffn: int = 512
    max_positions: int = 128
    rope_theta: float = 10_000.0
    image_size: int = 64
    cameras: tuple[str, ...] = ("agentview", "eye_in_hand")
    image_encoder: str = "keypoints"  # "keypoints" or "grid" (see the encoders in modeling)
    image_tokens: tuple[int, ...] = (16, 8)  # tokens per camera (grid: a square number)
    patch_size: int = 4
    encoder_channels: tuple[int, ...] = (32, 64)
    state_dim: int = 9
    state_fourier: int = 4  # octaves of sin/cos features of the state (0 = none)
    scene_dim: int = 0  # perceived object-state features fed to the state token
    action_dim: int = 7
    n_bins: int = 256

    def __post_init__(self) -> None:
        self.cameras, self.image_tokens = tuple(self.cameras), tuple(int(n) for n in self.image_tokens)
        self.encoder_channels = tuple(int(c) for c in self.encoder_channels)
        unknown = [c for c in self.cameras if c not in CAMERA_OBS_KEYS]
        if unknown or not self.cameras:
            raise ModelError(f"cameras {list(self.cameras)}: expected a non-empty subset of {list(CAMERA_OBS_KEYS)}")
        if len(self.image_tokens) != len(self.cameras) or min(self.image_tokens) < 1:
            raise ModelError(
                f"image_tokens {list(self.image_tokens)} needs one positive count per camera {list(self.cameras)}"
            )
        if self.image_encoder not in IMAGE_ENCODERS:
            raise ModelError(f"image_encoder {self.image_encoder!r}; expected one of {sorted(IMAGE_ENCODERS)}")
        if self.image_size % self.patch_size:
            raise ModelError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.image_encoder == "grid":
            for n in self.image_tokens:
                grid_stages(self.image_size // self.patch_size, n)
        if self.d_model % self.n_heads or self.n_heads % self.n_kv_heads:
            raise ModelError(
                f"d_model {self.d_model}, n_heads {self.n_heads}, n_kv_heads {self.n_kv_heads} must divide evenly"
            )

    @property
    def n_image_tokens(self) -> int:
        return sum(self.image_tokens)

    def llama_config(self) -> Any:
        from transformers import LlamaConfig

        return LlamaConfig(
            vocab_size=self.vocab_size,
            hidden_size=self.d_model,
            intermediate_size=self.d_ffn,
            num_hidden_layers=self.n_layers,
            num_attention_heads=self.n_heads,
            num_key_value_heads=self.n_kv_heads,
            max_position_embeddings=self.max_positions,
            rope_theta=self.rope_theta,
            rms_norm_eps=1e-5,
            tie_word_embeddings=False,
            pad_token_id=self.pad_token_id,
            bos_token_id=self.bos_token_id,
            eos_token_id=self.eos_token_id,
            attention_dropout=0.0,
            attn_implementation="sdpa",
        )

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for key in ("cameras", "image_tokens", "encoder_channels"):
            out[key] = list(out[key])
        return {"model_type": "tiny_vla", **out}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = CONFIG_FILE) -> TinyVLAConfig:
        check_fields(cls, data, source, ModelError, zero_ok=ZERO_OK)
        if data.get("model_type") != "tiny_vla":
            raise ModelError(f"{source}: model_type {data.get('model_type')!r}; expected 'tiny_vla'")
        names = {f.name for f in fields(cls)}
        missing = sorted(n for n in ("vocab_size",) if n not in data)
        if missing:
            raise ModelError(f"{source}: missing keys {missing}")
        try:
            return cls(**{k: v for k, v in data.items() if k in names})
        except (TypeError, ValueError) as err:
            raise ModelError(f"{source}: inconsistent config: {err}") from err
        except ModelError as err:
            raise ModelError(f"{source}: {err}") from err
