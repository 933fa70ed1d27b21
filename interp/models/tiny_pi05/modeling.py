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
encoders of its own: ``perception``) and the robot state estimates the scene's object state, and the
prompt's ``State:`` bins carry it after the robot's, as the tiny VLA feeds its estimate into its state
token. ``observation`` makes that state, so the adapter, the prompt and its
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

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from interp.hf_compat import (
    call_forward,
    decoder_input_embeds,
    map_cache_tensors,
    output_cache,
    token_embeds,
)
from interp.models.io import CAMERA_OBS_KEYS, STATE_KEY
from interp.models.pi05_prompt import pi05_prompt
from interp.models.tiny_pi05.configuration import (
    CONFIG_FILE,
    KEYPOINT_CHANNELS,
    KEYPOINT_PATCH,
    KEYPOINTS_PER_CAMERA,
    TinyPI05Config,
)
from interp.models.tiny_pi05.normalization import identity_norm, normalize_state, scene_to_state
from interp.models.tiny_vla.modeling import KeypointEncoder, SceneHead, images_to_tensor
from vla_steer.errors import ModelError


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
    mask: torch.Tensor  # [B, P] 1 = a real prefix position
    hidden: torch.Tensor  # [B, P, width] the knowledge expert's final hidden states


class PaliGemmaWithExpert(nn.Module):
    """One call per pass, as lerobot's joint model: ``inputs_embeds=[prefix, None]`` runs the knowledge
    expert over the prefix (filling the cache); ``[None, suffix]`` one denoising step of the chunk."""

    def __init__(self, config: TinyPI05Config):
        super().__init__()
        self.paligemma = TinyPaliGemma(config)
        self.gemma_expert = TinyGemmaExpert(config)

    def forward(
        self, inputs_embeds: Sequence[torch.Tensor | None], attention_mask: torch.Tensor, past_key_values: Any = None
    ) -> Any:
        prefix, suffix = inputs_embeds
        positions = (attention_mask.long().cumsum(-1) - 1).clamp(min=0)
        if prefix is not None:
            knowledge = self.paligemma.model.language_model
            return call_forward(
                knowledge,
                inputs_embeds=decoder_input_embeds(knowledge, prefix),
                attention_mask=attention_mask,
                position_ids=positions,
                cache=None,
                use_cache=True,
            )
        length = suffix.shape[1]
        # The cache is the prefix's; every step starts from a copy of its structure (a step appends
        # its keys by concatenation, never in place), so steps never see each other and the prefix's
        # tensors, and their gradient when training reads them uninsulated, are shared.
        # use_cache=True: 4.40 turns the legacy tuple it returned into a Cache only then.
        expert = self.gemma_expert.model
        return call_forward(
            expert,
            inputs_embeds=decoder_input_embeds(expert, suffix),
            attention_mask=attention_mask,
            position_ids=positions[:, -length:],
            cache=map_cache_tensors(past_key_values),
            use_cache=True,
        ).last_hidden_state


class KeypointPerception(nn.Module):
    """The perception path's own eyes: per camera the tiny VLA's ``KeypointEncoder`` (spatial-softmax
    keypoints, whose tokens carry image coordinates), then its ``SceneHead`` over them and the state."""

    def __init__(self, config: TinyPI05Config):
        super().__init__()
        if len(config.cameras) != len(KEYPOINTS_PER_CAMERA):
            raise ModelError(
                f"{CONFIG_FILE}: keypoint perception is sized for {len(KEYPOINTS_PER_CAMERA)} cameras, "
                f"cameras are {list(config.cameras)}"
            )
        self.encoders = nn.ModuleList(
            KeypointEncoder(config.image_size, KEYPOINT_PATCH, n, KEYPOINT_CHANNELS, config.width)
            for n in KEYPOINTS_PER_CAMERA
        )
        self.head = SceneHead(sum(KEYPOINTS_PER_CAMERA), config.width, config.state_dim, config.scene_dim)

    def forward(self, images: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        unit = (images + 1.0) / 2.0  # the encoders read [0, 1]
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
            self.scene_encoder = (
                KeypointPerception(config)
                if config.perception == "keypoints"
                else SceneHead(config.image_tokens, config.width, config.state_dim, config.scene_dim)
            )

    @property
    def language_model(self) -> nn.Module:
        return self.paligemma_with_expert.paligemma.model.language_model

    def embed_prefix(
        self, images: torch.Tensor, img_masks: torch.Tensor, tokens: torch.Tensor, masks: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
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
        hidden = call_forward(
            self.paligemma_with_expert, inputs_embeds=[None, suffix], attention_mask=mask, cache=prefix.cache
        )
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
        self.norm = dict(norm or identity_norm(config.state_dim))
        self.reset()

    # ---- observations and prompts -------------------------------------------------------------
    def normalize_state(self, state: np.ndarray) -> np.ndarray:
        return normalize_state(self.norm, state)

    def observation(self, env_obs: Mapping[str, Any]) -> dict[str, Any]:
        """An env observation (uint8 camera images, robot_states) -> pixel_values in [-1, 1] and the
        normalised state, the keys PI05Adapter and select_action read; already converted ones pass."""
        if "pixel_values" in env_obs:
            return dict(env_obs)
        frames = np.stack([np.ascontiguousarray(env_obs[CAMERA_OBS_KEYS[c]]) for c in self.config.cameras])
        pixels = images_to_tensor(frames, self.config.image_size) * 2.0 - 1.0  # area-resized when needed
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
        return pi05_prompt(instruction, state)

    def preprocess(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """lerobot's pi0.5 preprocessor, for this policy: one observation converted into a batch of one
        (``pixel_values`` ``[1, n_cam, 3, H, W]``, ``state`` ``[1, D]``, as lerobot's add a batch
        dimension, so preprocessed rows concatenate into a batch) and ``task`` replaced by the whole
        prompt (instruction and state bins), which ``predict_action_chunk`` tokenises."""
        tasks = batch["task"] if isinstance(batch["task"], (list, tuple)) else [batch["task"]]
        observation = self.observation({k: v for k, v in batch.items() if k != "task"})
        return {
            "pixel_values": torch.as_tensor(observation["pixel_values"])[None],
            "state": torch.as_tensor(observation["state"])[None],
            "task": [self.prompt(tasks[0], observation["state"])],
        }

    def tokenize(self, prompts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Right-padded ids and masks ``[B, L]`` of whole prompts (the adapter tokenises the same way)."""
        if self.tokenizer is None:
            raise ModelError("TinyPI05Policy has no tokenizer: load a saved one with load_pi05")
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
    def actions(
        self,
        observations: Sequence[Mapping[str, Any]],
        prompts: Sequence[str],
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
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
        pixels = pixels[None] if pixels.ndim == 4 else pixels  # one observation's cameras
        prompts = list(batch["task"]) if isinstance(batch["task"], (list, tuple)) else [batch["task"]]
        if noise is None:
            noise = self.model.sample_noise((len(prompts), self.config.chunk, self.config.action_dim))
        return self.actions([{"pixel_values": p} for p in pixels], prompts, noise=noise)

    @torch.no_grad()
    def select_action(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """The next action ``[1, 7]``: the first ``n_action_steps`` of a chunk, one per call."""
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()


def right_padded(rows: Sequence[Sequence[int]]) -> tuple[torch.Tensor, torch.Tensor]:
    """Token id rows -> right-padded ids and masks ``[B, L]`` (pad id 0)."""
    length = max(len(r) for r in rows)
    tokens = torch.zeros(len(rows), length, dtype=torch.long)
    masks = torch.zeros(len(rows), length, dtype=torch.bool)
    for i, row in enumerate(rows):
        tokens[i, : len(row)], masks[i, : len(row)] = torch.tensor(list(row), dtype=torch.long), True
    return tokens, masks
