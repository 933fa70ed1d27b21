"""The embedded tiny pi0.5: a PaliGemma-style knowledge expert and a Gemma action expert that
denoises a chunk of 7-D actions by flow matching while attending to the knowledge expert's prefix.

Built from transformers' ``GemmaModel`` and ``SiglipVisionModel`` under lerobot's attribute paths,
so :class:`interp.adapters.PI05Adapter` runs on it as on lerobot's ``PI05Policy``::

    TinyPI05Policy
      .model                                   (TinyPI05Model: embed_prefix, sample_actions, losses)
        .paligemma_with_expert                 (one forward per pass: the prefix, or one denoising step)
          .paligemma.model.vision_tower        SiglipVisionModel
          .paligemma.model.multi_modal_projector
          .paligemma.model.language_model      GemmaModel, the knowledge expert (its .layers / .norm / .embed_tokens)
          .paligemma.lm_head                   tied to embed_tokens
          .gemma_expert.model                  GemmaModel, the action expert (same depth, heads, head_dim)
      .select_action(batch)                    batch: preprocess's (pixel_values [1, n_cam, 3, H, W], state, task)

Prefix (pi0.5's): one block of image tokens per camera, then the prompt
``Task: {instruction}, State: {256-bin state};\\nAction: `` tokenised whole. The knowledge expert
runs it with causal attention; each denoising step runs the chunk's ``chunk`` action tokens through
the action expert, whose every layer attends to that layer's prefix keys and values (the knowledge
expert's KV cache) and, causally, to the chunk. Knowledge insulation as in pi0.5: the prefix cache
the action expert reads is computed without gradient, and the knowledge expert learns from its own
losses, next-token prediction of the first action's 7 bin tokens after ``Action: `` (the discrete
actions pi0.5 co-trains with) and a scene-state regression from its image tokens (privileged
supervision at training time only, as the tiny VLA's perception head).

With ``scene_in_state`` (the ``perceive`` / ``perceive-keypoints`` presets; not pi0.5's) a perception
path runs first: the tiny VLA's ``SceneHead`` over image tokens (the vision tower's, or keypoint
encoders of its own: ``perception``) and the robot state estimates the scene's object state, and the prompt's ``State:`` bins carry it after the robot's, as the tiny VLA feeds its estimate
into its state token. ``observation`` makes that state, so the adapter, the prompt and its
``state`` positions need nothing else.

Differences from lerobot's PI05 that do not change the module layout: causal attention inside
the prefix and the chunk (lerobot: bidirectional prefix, bidirectional chunk), the flow-matching
time enters by an MLP over [action, time] features (pi0's), not adaRMS; any widths (lerobot's
reshape fixes 8 heads). ``select_action`` executes ``n_action_steps`` actions of each chunk from a
queue, as lerobot's; the toolkit's adapter keeps that queue itself, one per episode, so batched
rollouts share one policy, and plans for the episodes whose queues ran out in one call with each
row's noise drawn as alone (``predict_action_chunk(batch, noise=...)``, lerobot's keyword).
"""
from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from interp.hf_compat import call_forward, decoder_input_embeds, map_cache_tensors, output_cache, token_embeds
from vla_steer.errors import ModelError

CONFIG_FILE = "tiny_pi05.json"
WEIGHTS_FILE = "model.safetensors"
NORM_FILE = "norm_stats.json"
CAMERA_OBS_KEYS = {"agentview": "agentview_image", "eye_in_hand": "robot0_eye_in_hand_image"}
STATE_KEY = "robot_states"
#: What the perception path reads (TinyPI05Config.perception); the keypoint encoders' tokens per camera
PERCEPTIONS = ("image_tokens", "keypoints")
KEYPOINTS_PER_CAMERA, KEYPOINT_PATCH, KEYPOINT_CHANNELS = (12, 6), 4, (32, 64)   # the shipped tiny VLA's
#: Standardised scene units mapped onto the state bins' [-1, 1]: +-3 standard deviations (256 bins, ~0.02 each)
SCENE_SPAN = 3.0


@dataclass
class TinyPI05Config:
    """Sizes of both experts, the vision tower and the action chunk (saved as tiny_pi05.json)."""

    vocab_size: int
    width: int = 128                 # knowledge expert
    depth: int = 4
    ffn: int = 512
    heads: int = 4
    kv_heads: int = 1
    head_dim: int = 32
    expert_width: int = 64           # action expert (same depth, heads, kv_heads, head_dim: one KV per layer)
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
    n_action_steps: int = 1          # actions executed per chunk (lerobot's name; 1: replan every step)
    noise_scale: float = 1.0         # of the initial flow noise when acting (0: one deterministic chunk)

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
        return GemmaConfig(vocab_size=8 if expert else self.vocab_size, hidden_size=width, intermediate_size=ffn,
                           num_hidden_layers=self.depth, num_attention_heads=self.heads,
                           num_key_value_heads=self.kv_heads, head_dim=self.head_dim, max_position_embeddings=512,
                           hidden_activation="gelu_pytorch_tanh", tie_word_embeddings=not expert, pad_token_id=0)

    def siglip(self) -> Any:
        from transformers import SiglipVisionConfig

        return SiglipVisionConfig(hidden_size=self.vision_width, intermediate_size=2 * self.vision_width,
                                  num_hidden_layers=self.vision_depth, num_attention_heads=self.vision_heads,
                                  image_size=self.image_size, patch_size=self.patch_size, num_channels=3)

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))        # tuples -> lists

    @classmethod
    def from_json(cls, data: Mapping[str, Any], source: str = CONFIG_FILE) -> TinyPI05Config:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown or "vocab_size" not in data:
            raise ModelError(f"{source}: unknown keys {unknown} or no vocab_size; expected keys of TinyPI05Config")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)


# ---- the two experts under lerobot's names ----------------------------------------------------
class TinyPaliGemmaModel(nn.Module):
    """``paligemma.model``: SigLIP vision tower, linear projector, Gemma language model."""

    def __init__(self, config: TinyPI05Config):
        super().__init__()
        from transformers import GemmaModel, SiglipVisionModel

        self.vision_tower = SiglipVisionModel(config.siglip())
        self.multi_modal_projector = nn.Linear(config.vision_width, config.width)
        self.language_model = GemmaModel(config.gemma())

    def get_image_features(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W]`` in [-1, 1] -> ``[B, patches, width]`` (PaliGemma's image tokens)."""
        patches = call_forward(self.vision_tower, pixel_values=pixel_values).last_hidden_state
        return self.multi_modal_projector(patches)


class TinyPaliGemma(nn.Module):
    """``paligemma``: the knowledge expert and its (tied) LM head."""

    def __init__(self, config: TinyPI05Config):
        super().__init__()
        self.model = TinyPaliGemmaModel(config)
        self.lm_head = nn.Linear(config.width, config.vocab_size, bias=False)
        self.lm_head.weight = self.model.language_model.embed_tokens.weight


class TinyGemmaExpert(nn.Module):
    """``gemma_expert``: lerobot keeps a ``GemmaForCausalLM`` here and uses only its ``.model``."""

    def __init__(self, config: TinyPI05Config):
        super().__init__()
        from transformers import GemmaModel

        self.model = GemmaModel(config.gemma(expert=True))


@dataclass
class PrefixPass:
    """What the prefix pass leaves for the denoising steps: the cache, its mask and its length per row."""

    cache: Any
    mask: torch.Tensor          # [B, P] 1 = a real prefix position
    hidden: torch.Tensor        # [B, P, width] the knowledge expert's final hidden states


class PaliGemmaWithExpert(nn.Module):
    """One call per pass, as lerobot's joint model: ``inputs_embeds=[prefix, None]`` runs the knowledge
    expert over the prefix (filling the cache); ``[None, suffix]`` one denoising step of the chunk."""

    def __init__(self, config: TinyPI05Config):
        super().__init__()
        self.paligemma = TinyPaliGemma(config)
        self.gemma_expert = TinyGemmaExpert(config)

    def forward(self, inputs_embeds: Sequence[torch.Tensor | None], attention_mask: torch.Tensor,
                past_key_values: Any = None) -> Any:
        prefix, suffix = inputs_embeds
        positions = (attention_mask.long().cumsum(-1) - 1).clamp(min=0)
        if prefix is not None:
            knowledge = self.paligemma.model.language_model
            return call_forward(knowledge, inputs_embeds=decoder_input_embeds(knowledge, prefix),
                                attention_mask=attention_mask, position_ids=positions, cache=None, use_cache=True)
        length = suffix.shape[1]
        # The cache is the prefix's; every step starts from a copy of its structure (a step appends
        # its keys by concatenation, never in place), so steps never see each other and the prefix's
        # tensors, and their gradient when training reads them uninsulated, are shared.
        # use_cache=True: 4.40 turns the legacy tuple it returned into a Cache only then.
        expert = self.gemma_expert.model
        return call_forward(expert, inputs_embeds=decoder_input_embeds(expert, suffix), attention_mask=attention_mask,
                            position_ids=positions[:, -length:], cache=map_cache_tensors(past_key_values),
                            use_cache=True).last_hidden_state


class KeypointPerception(nn.Module):
    """The perception path's own eyes: per camera the tiny VLA's ``KeypointEncoder`` (spatial-softmax
    keypoints, whose tokens carry image coordinates), then its ``SceneHead`` over them and the state."""

    def __init__(self, config: TinyPI05Config):
        super().__init__()
        from interp.models.tiny_vla import KeypointEncoder, SceneHead

        if len(config.cameras) != len(KEYPOINTS_PER_CAMERA):
            raise ModelError(f"{CONFIG_FILE}: keypoint perception is sized for {len(KEYPOINTS_PER_CAMERA)} cameras, "
                             f"cameras are {list(config.cameras)}")
        self.encoders = nn.ModuleList(KeypointEncoder(config.image_size, KEYPOINT_PATCH, n, KEYPOINT_CHANNELS,
                                                      config.width) for n in KEYPOINTS_PER_CAMERA)
        self.head = SceneHead(sum(KEYPOINTS_PER_CAMERA), config.width, config.state_dim, config.scene_dim)

    def forward(self, images: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        unit = (images + 1.0) / 2.0                                   # the encoders read [0, 1]
        tokens = torch.cat([encoder(unit[:, i]) for i, encoder in enumerate(self.encoders)], dim=1)
        return self.head(tokens, states)


def time_features(t: torch.Tensor, width: int) -> torch.Tensor:
    """Sinusoidal features of the flow-matching time ``t`` ``[B]`` -> ``[B, width]`` (periods 4e-3..4)."""
    half = width // 2
    freqs = torch.exp(torch.linspace(math.log(2 * math.pi / 4.0), math.log(2 * math.pi / 4e-3), half))
    angles = t[:, None].float() * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class TinyPI05Model(nn.Module):
    """``policy.model``: the joint experts, the action projections and pi0.5's prefix."""

    def __init__(self, config: TinyPI05Config):
        super().__init__()
        self.config = config
        self.paligemma_with_expert = PaliGemmaWithExpert(config)
        e = config.expert_width
        self.action_in_proj = nn.Linear(config.action_dim, e)
        self.action_time_mlp_in = nn.Linear(2 * e, e)
        self.action_time_mlp_out = nn.Linear(e, e)
        self.action_out_proj = nn.Linear(e, config.action_dim)
        self.scene_head = nn.Linear(config.width, config.scene_dim) if config.scene_dim else None
        self.scene_encoder = None
        if config.scene_in_state:
            from interp.models.tiny_vla import SceneHead

            self.scene_encoder = (KeypointPerception(config) if config.perception == "keypoints" else
                                  SceneHead(config.image_tokens, config.width, config.state_dim, config.scene_dim))

    @property
    def language_model(self) -> nn.Module:
        return self.paligemma_with_expert.paligemma.model.language_model

    def embed_prefix(self, images: torch.Tensor, img_masks: torch.Tensor, tokens: torch.Tensor,
                     masks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """lerobot's signature: images ``[B, n_cam, 3, H, W]``, img_masks ``[B, n_cam]``, tokens and
        masks ``[B, L]`` -> (embeddings ``[B, P, width]``, pad mask ``[B, P]``, attention-type mask)."""
        cams = images.shape[1]
        image = self.image_tokens(images)
        per_cam = image.shape[1] // cams
        image_mask = img_masks.bool().repeat_interleave(per_cam, dim=1)
        text = token_embeds(self.language_model, tokens)
        embeds = torch.cat([image, text], dim=1)
        pad = torch.cat([image_mask, masks.bool()], dim=1)
        return embeds, pad, torch.zeros_like(pad)

    def image_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """Cameras ``[B, n_cam, 3, H, W]`` -> their image tokens ``[B, n_cam * patches, width]``, camera by camera."""
        pg = self.paligemma_with_expert.paligemma.model
        return pg.get_image_features(images.flatten(0, 1)).unflatten(0, images.shape[:2]).flatten(1, 2)

    def perceive(self, images: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """The perception path's object state ``[B, scene_dim]`` (standardised units) from the cameras
        ``[B, n_cam, 3, H, W]`` and the normalised robot state ``[B, state_dim]``: the tiny VLA's
        ``SceneHead`` over the image tokens the prefix embeds (the vision tower runs for both) or over
        keypoint tokens of its own (``perception``)."""
        if isinstance(self.scene_encoder, KeypointPerception):
            return self.scene_encoder(images, states)
        return self.scene_encoder(self.image_tokens(images), states)

    def scene_estimate(self, hidden: torch.Tensor, n_image: int) -> torch.Tensor:
        """The scene head's object state ``[B, scene_dim]`` (standardised units) from a prefix pass's
        output ``[B, P, width]`` whose first ``n_image`` positions are image tokens (their mean)."""
        return self.scene_head(hidden[:, :n_image].mean(1))

    def prefix_pass(self, embeds: torch.Tensor, pad: torch.Tensor) -> PrefixPass:
        out = self.paligemma_with_expert(inputs_embeds=[embeds, None], attention_mask=pad.long())
        return PrefixPass(output_cache(out), pad.long(), out.last_hidden_state)

    def velocity(self, prefix: PrefixPass, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """One denoising step: the action expert's velocity ``[B, chunk, 7]`` at ``x_t``, time ``t`` ``[B]``."""
        e = self.config.expert_width
        act = self.action_in_proj(x_t)
        time = time_features(t, e).to(act.dtype)[:, None].expand_as(act)
        suffix = self.action_time_mlp_out(nn.functional.silu(self.action_time_mlp_in(torch.cat([act, time], -1))))
        mask = torch.cat([prefix.mask, torch.ones(x_t.shape[:2], dtype=prefix.mask.dtype)], dim=1)
        hidden = call_forward(self.paligemma_with_expert, inputs_embeds=[None, suffix], attention_mask=mask,
                              cache=prefix.cache)
        return self.action_out_proj(hidden)

    def sample_noise(self, shape: Sequence[int], device: Any = None) -> torch.Tensor:
        """lerobot's: the initial flow noise when acting, ``noise_scale`` times a normal draw made through
        a generator seeded from torch's global stream (so a caller's ``torch.manual_seed`` fixes it)."""
        generator = torch.Generator().manual_seed(int(torch.randint(0, 2**62, (1,)).item()))
        noise = torch.randn(*shape, generator=generator) * self.config.noise_scale
        return noise if device is None else noise.to(device)

    def sample_actions(self, embeds: torch.Tensor, pad: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Euler integration of the flow from noise (t = 1) to actions (t = 0), ``denoise_steps`` steps."""
        prefix = self.prefix_pass(embeds, pad)
        x_t, steps = noise, self.config.denoise_steps
        for k in range(steps):
            t = torch.full((noise.shape[0],), 1.0 - k / steps)
            x_t = x_t - self.velocity(prefix, x_t, t) / steps
        return x_t


class TinyPI05Policy(nn.Module):
    """The policy: ``select_action`` as lerobot's, plus the observation conversion the toolkit's env needs."""

    def __init__(self, config: TinyPI05Config, tokenizer: Any = None, norm: Mapping[str, Any] | None = None):
        super().__init__()
        self.config, self.tokenizer = config, tokenizer
        self.model = TinyPI05Model(config)
        self.norm = dict(norm or {"state_q01": [-1.0] * config.state_dim, "state_q99": [1.0] * config.state_dim})
        self.reset()

    # ---- observations and prompts -------------------------------------------------------------
    def normalize_state(self, state: np.ndarray) -> np.ndarray:
        low, high = np.asarray(self.norm["state_q01"]), np.asarray(self.norm["state_q99"])
        span = np.where(high > low, high - low, 1.0)
        return np.clip(2.0 * (np.asarray(state, dtype=np.float64) - low) / span - 1.0, -1.0, 1.0)

    def observation(self, env_obs: Mapping[str, Any]) -> dict[str, Any]:
        """An env observation (uint8 camera images, robot_states) -> pixel_values in [-1, 1] and the
        normalised state, the keys PI05Adapter and select_action read; already converted ones pass."""
        if "pixel_values" in env_obs:
            return dict(env_obs)
        from interp.models.tiny_vla import images_to_tensor

        frames = np.stack([np.ascontiguousarray(env_obs[CAMERA_OBS_KEYS[c]]) for c in self.config.cameras])
        pixels = images_to_tensor(frames, self.config.image_size) * 2.0 - 1.0      # area-resized when needed
        state = self.normalize_state(env_obs[STATE_KEY])
        if self.model.scene_encoder is not None:
            state = np.concatenate([state, self.perceived_scene(pixels[None], state[None])[0]])
        return {"pixel_values": pixels, "state": state}

    @torch.no_grad()
    def perceived_scene(self, pixels: torch.Tensor, states: np.ndarray) -> np.ndarray:
        """The perception path's estimate ``[B, scene_dim]`` in the state's [-1, 1] (``SCENE_SPAN``), for the prompt."""
        estimate = self.model.perceive(pixels.float(), torch.as_tensor(np.asarray(states), dtype=torch.float32))
        return scene_to_state(estimate).numpy().astype(np.float64)

    def prompt(self, instruction: str, state: np.ndarray) -> str:
        from interp.adapters.lerobot import pi05_prompt

        return pi05_prompt(instruction, state)

    def preprocess(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """lerobot's pi0.5 preprocessor, for this policy: one observation converted into a batch of one
        (``pixel_values`` ``[1, n_cam, 3, H, W]``, ``state`` ``[1, D]``, as lerobot's add a batch
        dimension, so preprocessed rows concatenate into a batch) and ``task`` replaced by the whole
        prompt (instruction and state bins), which ``predict_action_chunk`` tokenises."""
        tasks = batch["task"] if isinstance(batch["task"], (list, tuple)) else [batch["task"]]
        observation = self.observation({k: v for k, v in batch.items() if k != "task"})
        return {"pixel_values": torch.as_tensor(observation["pixel_values"])[None],
                "state": torch.as_tensor(observation["state"])[None],
                "task": [self.prompt(tasks[0], observation["state"])]}

    def tokenize(self, prompts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Right-padded ids and masks ``[B, L]`` of whole prompts (the adapter tokenises the same way)."""
        if self.tokenizer is None:
            raise ModelError("TinyPI05Policy has no tokenizer: load it with TinyPI05Policy.from_pretrained")
        return right_padded([self.tokenizer(p)["input_ids"] for p in prompts])

    def prefix_inputs(self, observations: Sequence[Mapping[str, Any]], prompts: Sequence[str]):
        """embed_prefix's arguments for observations (either form) and whole prompts."""
        converted = [self.observation(o) for o in observations]
        pixels = torch.stack([torch.as_tensor(o["pixel_values"]).float() for o in converted])
        tokens, masks = self.tokenize(prompts)
        img_masks = torch.ones(pixels.shape[:2], dtype=torch.bool)
        return pixels, img_masks, tokens, masks

    # ---- acting -------------------------------------------------------------------------------
    def reset(self) -> None:
        """lerobot's API: a new episode empties the queue of planned actions."""
        self._action_queue: deque[torch.Tensor] = deque()

    @torch.no_grad()
    def actions(self, observations: Sequence[Mapping[str, Any]], prompts: Sequence[str],
                generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """``[B, chunk, 7]`` action chunks for a batch of observations and their whole prompts, from the
        initial flow ``noise`` ``[B, chunk, 7]`` as given, else ``noise_scale`` times a draw from ``generator``."""
        embeds, pad, _ = self.model.embed_prefix(*self.prefix_inputs(observations, prompts))
        if noise is None:
            shape = (len(observations), self.config.chunk, self.config.action_dim)
            noise = torch.randn(*shape, generator=generator) * self.config.noise_scale
        return self.model.sample_actions(embeds, pad, noise.to(embeds.dtype)).clamp(-1.0, 1.0)

    @torch.no_grad()
    def predict_action_chunk(self, batch: Mapping[str, Any], noise: torch.Tensor | None = None) -> torch.Tensor:
        """Fresh chunks ``[B, chunk, 7]``, one per row of a :meth:`preprocess` batch (``task``: the rows'
        prompts), from lerobot's ``noise`` when given, else from :meth:`TinyPI05Model.sample_noise`."""
        pixels = torch.as_tensor(batch["pixel_values"])
        pixels = pixels[None] if pixels.ndim == 4 else pixels          # one observation's cameras
        prompts = list(batch["task"]) if isinstance(batch["task"], (list, tuple)) else [batch["task"]]
        if noise is None:
            noise = self.model.sample_noise((len(prompts), self.config.chunk, self.config.action_dim))
        return self.actions([{"pixel_values": p} for p in pixels], prompts, noise=noise)

    @torch.no_grad()
    def select_action(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """The next action ``[1, 7]``: the first ``n_action_steps`` of a chunk, one per call."""
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch)[:, :self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()


def scene_to_state(estimate: torch.Tensor) -> torch.Tensor:
    """Standardised scene units -> the [-1, 1] the prompt's state bins cover (``SCENE_SPAN``, clipped)."""
    return (estimate / SCENE_SPAN).clamp(-1.0, 1.0)


def right_padded(rows: Sequence[Sequence[int]]) -> tuple[torch.Tensor, torch.Tensor]:
    """Token id rows -> right-padded ids and masks ``[B, L]`` (pad id 0)."""
    length = max(len(r) for r in rows)
    tokens = torch.zeros(len(rows), length, dtype=torch.long)
    masks = torch.zeros(len(rows), length, dtype=torch.bool)
    for i, row in enumerate(rows):
        tokens[i, :len(row)], masks[i, :len(row)] = torch.tensor(list(row), dtype=torch.long), True
    return tokens, masks


# ---- saving and loading -----------------------------------------------------------------------
def save_pi05(policy: TinyPI05Policy, directory: str | Path, provenance: Mapping[str, Any] | None = None) -> Path:
    """tiny_pi05.json + model.safetensors (tied weights stored once) + tokenizer + norm_stats.json + the
    golden outputs (:mod:`interp.models.golden`: action chunks from seeded noise) + the marker, last."""
    from safetensors.torch import save_model

    from interp.models.golden import make_pi05_golden, write_golden
    from interp.models.io import write_marker

    golden = make_pi05_golden(policy)                     # before any file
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
    from interp.models.io import read_json, require_files, require_saved
    from interp.models.tiny_vla import load_weights
    from interp.models.tokenizer import load_tokenizer

    directory = require_saved(directory, "tiny_pi05", "tiny pi0.5", "load it with the loader of its kind")
    require_files(directory, (CONFIG_FILE, WEIGHTS_FILE, NORM_FILE))
    config = TinyPI05Config.from_json(read_json(directory / CONFIG_FILE, "config"), str(directory / CONFIG_FILE))
    tokenizer = load_tokenizer(directory)
    if len(tokenizer) != config.vocab_size:
        raise ModelError(f"{directory / CONFIG_FILE}: vocab_size {config.vocab_size} but the tokenizer has "
                         f"{len(tokenizer)} tokens")
    policy = TinyPI05Policy(config, tokenizer, read_json(directory / NORM_FILE, "normalisation statistics"))
    load_weights(policy, directory / WEIGHTS_FILE, directory / CONFIG_FILE)
    if verify:
        from interp.models.golden import verify_pi05

        verify_pi05(policy, directory)
    return policy.eval()


def pi05_adapter(policy: TinyPI05Policy):
    """lerobot's layout adapter on the tiny pi0.5, with its preprocessor and observation conversion."""
    from interp.adapters.lerobot import PI05Adapter

    adapter = PI05Adapter(policy, policy.tokenizer, preprocessor=policy.preprocess, observation_fn=policy.observation)
    adapter.image_size = policy.config.image_size          # what rollouts render the cameras at
    return adapter
