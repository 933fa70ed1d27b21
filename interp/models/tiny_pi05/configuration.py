"""The tiny pi0.5's configuration (:class:`TinyPI05Config`, saved as tiny_pi05.json) and the names of
the files a saved tiny-pi0.5 directory holds."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from vla_steer.errors import ModelError
from vla_steer.files import check_fields

CONFIG_FILE = "tiny_pi05.json"
WEIGHTS_FILE = "model.safetensors"
NORM_FILE = "norm_stats.json"
#: What the perception path reads (TinyPI05Config.perception); the keypoint encoders' tokens per camera
PERCEPTIONS = ("image_tokens", "keypoints")
KEYPOINTS_PER_CAMERA, KEYPOINT_PATCH, KEYPOINT_CHANNELS = (12, 6), 4, (32, 64)  # the shipped tiny VLA's


@dataclass
class TinyPI05Config:
    """Sizes of both experts, the vision tower and the action chunk (saved as tiny_pi05.json)."""

    vocab_size: int
    width: int = 128  # knowledge expert
    depth: int = 4
    ffn: int = 512
    heads: int = 4
    kv_heads: int = 1
    head_dim: int = 32
    expert_width: int = 64  # action expert (same depth, heads, kv_heads, head_dim: one KV per layer)
    expert_ffn: int = 256
    image_size: int = 64
    patch_size: int = 16
    vision_width: int = 64
    vision_depth: int = 2
    vision_heads: int = 2
    cameras: tuple[str, ...] = ("agentview", "eye_in_hand")
    state_dim: int = 9
    scene_dim: int = 0
    # The perception path (not pi0.5's): the scene's object state estimated from the cameras and the robot
    # state, carried by the prompt's state after the robot's (see perceive). perception: what it reads,
    # "image_tokens" (the vision tower's, shared with the prefix) or "keypoints" (encoders of its own,
    # the tiny VLA's spatial-softmax keypoints at patch 4)
    scene_in_state: bool = False
    perception: str = "image_tokens"
    action_dim: int = 7
    chunk: int = 8
    denoise_steps: int = 5
    n_action_steps: int = 1  # actions executed per chunk (lerobot's name; 1: replan every step)
    noise_scale: float = 1.0  # of the initial flow noise when acting (0: one deterministic chunk)

    def __post_init__(self) -> None:
        if not 1 <= self.n_action_steps <= self.chunk:
            raise ModelError(f"{CONFIG_FILE}: n_action_steps {self.n_action_steps}; expected 1..chunk ({self.chunk})")
        if not self.noise_scale >= 0:
            raise ModelError(f"{CONFIG_FILE}: noise_scale {self.noise_scale}; expected >= 0")
        if self.scene_in_state and not self.scene_dim:
            raise ModelError(f"{CONFIG_FILE}: scene_in_state needs scene_dim > 0 (the object state it estimates)")
        if self.perception not in PERCEPTIONS:
            raise ModelError(f"{CONFIG_FILE}: perception {self.perception!r}; expected one of {list(PERCEPTIONS)}")

    @property
    def chunk_size(self) -> int:
        """lerobot's name for ``chunk`` (the toolkit's adapter shapes a chunk's noise by lerobot's names)."""
        return self.chunk

    @property
    def max_action_dim(self) -> int:
        """lerobot's name for the width of the flow's action rows (here ``action_dim``: nothing is padded)."""
        return self.action_dim

    @property
    def image_tokens(self) -> int:
        """Image tokens of the prefix: one per patch of every camera."""
        return len(self.cameras) * (self.image_size // self.patch_size) ** 2

    def gemma(self, expert: bool = False) -> Any:
        from transformers import GemmaConfig

        width, ffn = (self.expert_width, self.expert_ffn) if expert else (self.width, self.ffn)
        return GemmaConfig(
            vocab_size=8 if expert else self.vocab_size,
            hidden_size=width,
            intermediate_size=ffn,
            num_hidden_layers=self.depth,
            num_attention_heads=self.heads,
            num_key_value_heads=self.kv_heads,
            head_dim=self.head_dim,
            max_position_embeddings=512,
            hidden_activation="gelu_pytorch_tanh",
            tie_word_embeddings=not expert,
            pad_token_id=0,
        )

    def siglip(self) -> Any:
        from transformers import SiglipVisionConfig

        return SiglipVisionConfig(
            hidden_size=self.vision_width,
            intermediate_size=2 * self.vision_width,
            num_hidden_layers=self.vision_depth,
            num_attention_heads=self.vision_heads,
            image_size=self.image_size,
            patch_size=self.patch_size,
            num_channels=3,
        )

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))  # tuples -> lists

    @classmethod
    def from_json(cls, data: Mapping[str, Any], source: str = CONFIG_FILE) -> TinyPI05Config:
        check_fields(cls, data, source, ModelError, zero_ok=("scene_dim",))
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown or "vocab_size" not in data:
            raise ModelError(f"{source}: unknown keys {unknown} or no vocab_size; expected keys of TinyPI05Config")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)
