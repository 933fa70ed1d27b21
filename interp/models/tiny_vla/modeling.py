"""The embedded tiny VLA: a small HF Llama decoder that reads images, an instruction and the robot
state in one token stream and emits OpenVLA-style action tokens.

Token stream of one step (batch size 1; training pads the instruction segment, see below):

    [image tokens: agentview grid (+ wrist grid)] [<s> instruction words] [state] [a1 .. a7]

* Image tokens: per camera, a small CNN (with x/y coordinate input channels) and either learned
  spatial-softmax keypoints (one token each: where, and the features there; the default) or a
  ``sqrt(n) x sqrt(n)`` grid of patch tokens.
* State token: ``robot_states`` (gripper qpos, eef pos, eef quat), standardised, through an MLP.
* Action tokens: each of the 7 action dims is normalised to [-1, 1] with the demos' q01/q99
  (gripper kept as is), discretised to 256 bins and emitted as one of the LAST 256 vocabulary ids
  (OpenVLA's convention, see :mod:`interp.models.tokenizer`). Decoding is greedy over the action ids
  only, one token at a time with the Llama KV cache.

The decoder is a real ``transformers.LlamaForCausalLM`` at ``self.language_model`` so hooks address
``language_model.model.layers[i].mlp.{gate_proj,up_proj,down_proj}`` and ``language_model.lm_head``
exactly as in OpenVLA (untied LM head, as Llama-2).

Padding: a batch of instructions of different lengths is right-padded inside the instruction
segment; the attention mask hides the pads and ``position_ids`` skip them, so every real token
gets the same position (and RoPE phase) as in an unpadded batch-1 forward.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from interp.hf_compat import call_forward, crop_cache, output_cache
from interp.models.io import CAMERA_OBS_KEYS, STATE_KEY
from interp.models.tiny_vla.configuration import POSITION_KINDS, TinyVLAConfig, grid_stages
from interp.models.tiny_vla.io import load_policy, save_policy
from interp.models.tiny_vla.normalization import NormStats
from interp.models.tokenizer import ActionBins, InstructionEncoder
from vla_steer.errors import ModelError, check_prompt_length


# ---- encoders ---------------------------------------------------------------------------------
def _conv_block(c_in: int, c_out: int, kernel: int, stride: int) -> list[nn.Module]:
    padding = kernel // 2 if stride == 1 else (1 if kernel == 3 else 0)
    return [nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=padding), nn.GroupNorm(1, c_out), nn.GELU()]


class _CoordInput(nn.Module):
    """Prepends the x/y coordinate channels (in [-1, 1]) to centred images."""

    def __init__(self, image_size: int):
        super().__init__()
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, image_size), torch.linspace(-1, 1, image_size), indexing="ij")
        self.register_buffer("coords", torch.stack([xs, ys])[None], persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return torch.cat([images - 0.5, self.coords.expand(images.shape[0], -1, -1, -1)], dim=1)


class GridEncoder(nn.Module):
    """(B,3,H,W) in [0,1] -> (B, n, d): a ViT-style patchify conv, strided 3x3 convs down to a
    ``sqrt(n) x sqrt(n)`` map, one token per cell (plus a learned position embedding)."""

    def __init__(self, image_size: int, patch: int, n_tokens: int, channels: Sequence[int], d_model: int):
        super().__init__()
        self.inputs = _CoordInput(image_size)
        layers, width = _conv_block(5, channels[0], patch, patch), channels[0]
        for stage in range(grid_stages(image_size // patch, n_tokens)):
            nxt = channels[min(stage + 1, len(channels) - 1)]
            layers += _conv_block(width, nxt, 3, 2)
            width = nxt
        self.body = nn.Sequential(*layers)
        self.proj = nn.Linear(width, d_model)
        self.pos = nn.Parameter(torch.randn(n_tokens, d_model) * 0.02)
        self.out_norm = nn.RMSNorm(d_model)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        feats = self.body(self.inputs(images)).flatten(2).transpose(1, 2)  # (B, n, C)
        return self.out_norm(self.proj(feats) + self.pos)


class KeypointEncoder(nn.Module):
    """(B,3,H,W) in [0,1] -> (B, n, d): one token per learned spatial-softmax keypoint.

    A patchify conv and 3x3 convs give a feature map at 1/patch resolution; each of ``n`` 1x1
    heads turns it into a softmax attention map, and its token embeds the map's expected (x, y)
    and the features pooled under it. Spatial softmax is the standard visuomotor encoder because
    it hands the policy object coordinates directly, which is what reaching and placing need.
    """

    def __init__(self, image_size: int, patch: int, n_tokens: int, channels: Sequence[int], d_model: int):
        super().__init__()
        self.inputs = _CoordInput(image_size)
        layers, width = _conv_block(5, channels[0], patch, patch), channels[0]
        for nxt in channels[1:]:
            layers += _conv_block(width, nxt, 3, 1)
            width = nxt
        self.body = nn.Sequential(*layers)
        self.heads = nn.Linear(width, n_tokens, bias=False)  # a bias would cancel in the softmax
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.proj = nn.Linear(width + 2, d_model)
        self.embed = nn.Parameter(torch.randn(n_tokens, d_model) * 0.02)
        self.out_norm = nn.RMSNorm(d_model)
        side = image_size // patch
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, side), torch.linspace(-1, 1, side), indexing="ij")
        self.register_buffer("grid_xy", torch.stack([xs.flatten(), ys.flatten()], dim=1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        feats = self.body(self.inputs(images)).flatten(2).transpose(1, 2)  # (B, S*S, C)
        logits = self.heads(feats).transpose(1, 2) * self.log_temperature.exp()
        attn = torch.softmax(logits, dim=-1)  # (B, n, S*S)
        xy = attn @ self.grid_xy  # (B, n, 2)
        pooled = attn @ feats  # (B, n, C)
        return self.out_norm(self.proj(torch.cat([pooled, xy], dim=-1)) + self.embed)


#: The image encoders by the name ``TinyVLAConfig.image_encoder`` gives (configuration.IMAGE_ENCODERS).
ENCODERS: dict[str, type[nn.Module]] = {"keypoints": KeypointEncoder, "grid": GridEncoder}


class StateEncoder(nn.Module):
    """Standardised robot state (B, S) -> (B, d): an MLP over the state and its Fourier features.

    Reaching and gripping switch at millimetre offsets; sin/cos features at a few octaves let a
    small MLP represent such sharp functions of the position without many training steps.
    """

    def __init__(self, state_dim: int, octaves: int, d_model: int):
        super().__init__()
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(octaves, dtype=torch.float32), persistent=False)
        width = state_dim * (1 + 2 * octaves)
        self.mlp = nn.Sequential(nn.Linear(width, d_model), nn.GELU(), nn.Linear(d_model, d_model))
        self.out_norm = nn.RMSNorm(d_model)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        angles = (states[..., None] * self.freqs).flatten(-2)
        return self.out_norm(self.mlp(torch.cat([states, torch.sin(angles), torch.cos(angles)], dim=-1)))


class SceneHead(nn.Module):
    """Perception head: the scene's object state (free-body positions, drawer and knob joints, in
    standardised units) estimated from the image tokens and the robot state.

    Trained with an auxiliary loss against the object state the demos' MuJoCo ``states`` record,
    and fed into the state token. Without it the image encoders learn to localise the bowl, but
    the decoder needs far more steps than the CPU budget allows to route those coordinates into
    reaching motions; next to the gripper position in one token, "bowl minus gripper" is one MLP
    layer away.
    """

    def __init__(self, n_tokens: int, d_model: int, state_dim: int, out_dim: int, hidden: int = 256):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(n_tokens * d_model + state_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim)
        )

    def forward(self, image_tokens: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        unit = F.rms_norm(image_tokens, (image_tokens.shape[-1],))  # tokens start at word-embedding scale
        return self.mlp(torch.cat([unit.flatten(1), states], dim=-1))


@dataclass
class VLAInputs:
    """One forward pass: ``inputs_embeds`` (B,T,d), ``attention_mask`` (B,T) long,
    ``position_ids`` (B,T), ``input_ids`` (B,T) with -1 where a position holds no token, and
    boolean ``masks`` (T,) for batch 1 or (B,T) for "image", "instruction" (words after <s>),
    "state" and "action". The <s> position belongs to no mask (as the adapters' "bos" segment)."""

    inputs_embeds: torch.Tensor
    attention_mask: torch.Tensor
    position_ids: torch.Tensor
    input_ids: torch.Tensor
    masks: dict[str, torch.Tensor]


# ---- the model --------------------------------------------------------------------------------
class TinyVLA(nn.Module):
    def __init__(
        self,
        config: TinyVLAConfig,
        tokenizer: Any,
        norm_stats: NormStats | None = None,
        language_model: nn.Module | None = None,
    ):
        super().__init__()
        from transformers import LlamaForCausalLM

        if len(tokenizer) != config.vocab_size:
            raise ModelError(f"tokenizer has {len(tokenizer)} ids but the config says vocab_size {config.vocab_size}")
        self.config = config
        self.language_model = language_model if language_model is not None else LlamaForCausalLM(config.llama_config())
        self.image_encoders = nn.ModuleDict(
            {
                cam: ENCODERS[config.image_encoder](
                    config.image_size, config.patch_size, n, config.encoder_channels, config.d_model
                )
                for cam, n in zip(config.cameras, config.image_tokens)
            }
        )
        self.scene_head = (
            SceneHead(config.n_image_tokens, config.d_model, config.state_dim, config.scene_dim)
            if config.scene_dim
            else None
        )
        self.state_proj = StateEncoder(config.state_dim + config.scene_dim, config.state_fourier, config.d_model)
        self._match_token_scale()
        self.tokenizer = tokenizer
        self.bins = ActionBins(config.vocab_size, config.n_bins)
        self.norm_stats = norm_stats or NormStats.identity(config.action_dim, config.state_dim)
        self.encode_instruction = InstructionEncoder(tokenizer)

    @torch.no_grad()
    def _match_token_scale(self) -> None:
        """Start image and state tokens at the RMS of the text embeddings.

        Unscaled projections come out over an order of magnitude larger than (pretrained) word
        embeddings, so they swamp the residual stream and the instruction barely registers; matching
        scales lets attention mix the modalities from the first step. The gains stay learnable.
        """
        rms = float(self.embed_tokens.weight.pow(2).mean().sqrt())
        for module in [*self.image_encoders.values(), self.state_proj]:
            module.out_norm.weight.fill_(rms)

    # ---- embedding pieces ------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        """Where the weights are (``model.to(device)``); observations are put there as they come in."""
        return self.embed_tokens.weight.device

    @property
    def embed_tokens(self) -> nn.Embedding:
        return self.language_model.model.embed_tokens

    def embed_images(self, images: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """camera -> (B,3,H,W) float in [0,1]; returns (B, n_image_tokens, d)."""
        return torch.cat([self.image_encoders[cam](images[cam]) for cam in self.config.cameras], dim=1)

    def prefix(
        self,
        images: Mapping[str, torch.Tensor],
        instr_ids: torch.Tensor,
        instr_mask: torch.Tensor,
        states: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """[image][<s> instruction (padded)][state] embeddings (B,P,d) and attention mask (B,P)."""
        embeds, mask, _ = self._prefix_parts(images, instr_ids, instr_mask, states)
        return embeds, mask

    def _prefix_parts(
        self,
        images: Mapping[str, torch.Tensor],
        instr_ids: torch.Tensor,
        instr_mask: torch.Tensor,
        states: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        img = self.embed_images(images)
        scene = self.scene_head(img, states) if self.scene_head is not None else None
        # The policy reads the estimate but does not train it: action gradients through it would
        # pull it away from the object state, and it is supervised directly.
        state_in = states if scene is None else torch.cat([states, scene.detach()], dim=-1)
        state = self.state_proj(state_in)[:, None]
        text = self.embed_tokens(instr_ids)
        batch = img.shape[0]
        ones = lambda n: torch.ones(batch, n, dtype=torch.long, device=img.device)  # noqa: E731
        mask = torch.cat([ones(img.shape[1]), instr_mask.long(), ones(1)], dim=1)
        return torch.cat([img, text, state], dim=1), mask, scene

    @staticmethod
    def positions(mask: torch.Tensor) -> torch.Tensor:
        return (mask.cumsum(dim=1) - 1).clamp(min=0)

    def action_logits(
        self,
        images: Mapping[str, torch.Tensor],
        instr_ids: torch.Tensor,
        instr_mask: torch.Tensor,
        states: torch.Tensor,
        action_ids: torch.Tensor,
        with_scene: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor | None]:
        """Teacher-forced logits (B, 7, vocab) for the 7 action tokens (training and scoring);
        with ``with_scene`` also the scene head's estimate (B, scene_dim), None without a head."""
        embeds, mask, scene = self._prefix_parts(images, instr_ids, instr_mask, states)
        n_prefix = embeds.shape[1]
        embeds = torch.cat([embeds, self.embed_tokens(action_ids[:, :-1])], dim=1)
        mask = torch.cat([mask, torch.ones_like(action_ids[:, :-1])], dim=1)
        hidden = call_forward(
            self.language_model.model, inputs_embeds=embeds, attention_mask=mask, position_ids=self.positions(mask)
        ).last_hidden_state
        logits = self.language_model.lm_head(hidden[:, n_prefix - 1 :])
        return (logits, scene) if with_scene else logits

    # ---- observation handling ----------------------------------------------------------------
    def prepare_images(self, observations: Sequence[Mapping[str, Any]]) -> dict[str, torch.Tensor]:
        out = {}
        for cam in self.config.cameras:
            key = CAMERA_OBS_KEYS[cam]
            if any(key not in obs for obs in observations):
                raise ModelError(
                    f"observation lacks {key!r} (camera {cam!r}); the tiny VLA needs "
                    f"{[CAMERA_OBS_KEYS[c] for c in self.config.cameras]} and {STATE_KEY!r}"
                )
            frames = np.stack([np.asarray(obs[key], dtype=np.uint8) for obs in observations])
            out[cam] = images_to_tensor(frames, self.config.image_size).to(self.device)
        return out

    def prepare_states(self, observations: Sequence[Mapping[str, Any]]) -> torch.Tensor:
        if any(STATE_KEY not in obs for obs in observations):
            raise ModelError(f"observation lacks {STATE_KEY!r} (gripper qpos 2 + eef pos 3 + eef quat 4)")
        states = np.stack([np.asarray(obs[STATE_KEY], dtype=np.float64) for obs in observations])
        return torch.as_tensor(self.norm_stats.normalize_state(states), dtype=torch.float32, device=self.device)

    def prepare_instructions(self, instructions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Right-padded (B, L) ids ``[<s> words...]`` and their (B, L) mask."""
        encoded = [self.encode_instruction(text) for text in instructions]
        for text, seq in zip(instructions, encoded):  # image tokens, <s> + words, the state token
            check_prompt_length(
                self.config.n_image_tokens + len(seq) + 1, self.config.max_positions, text, "the tiny VLA"
            )
        width = max(len(ids) for ids in encoded)
        ids = torch.full((len(encoded), width), self.config.pad_token_id, dtype=torch.long, device="cpu")
        mask = torch.zeros((len(encoded), width), dtype=torch.long, device="cpu")
        for row, seq in enumerate(encoded):
            ids[row, : len(seq)] = torch.tensor(seq, device="cpu")
            mask[row, : len(seq)] = 1
        return ids, mask

    def _prefix_for(self, observations: Sequence[Mapping[str, Any]], instructions: Sequence[str]):
        if len(observations) != len(instructions):
            raise ModelError(f"{len(observations)} observations but {len(instructions)} instructions")
        ids, mask = self.prepare_instructions(instructions)  # on the CPU: the positions' bookkeeping
        images, states = self.prepare_images(observations), self.prepare_states(observations)
        embeds, attn = self.prefix(images, ids.to(self.device), mask.to(self.device), states)
        return embeds, attn, ids, mask

    # ---- inputs for analysis -----------------------------------------------------------------
    def build_inputs(
        self, observation: Mapping[str, Any], instruction: str, action: np.ndarray | None = None
    ) -> VLAInputs:
        """Inputs of one forward pass for one observation and instruction (batch 1), with masks.

        Without ``action``: the prefill pass (image, <s>, instruction, state). With a raw 7-D
        ``action``: its 7 action tokens appended (teacher forcing), marked "action". Gradients
        are the caller's choice (wrap in ``torch.no_grad()`` for plain captures).
        """
        embeds, attn, ids, _ = self._prefix_for([observation], [instruction])
        cfg = self.config
        n_img, n_text = cfg.n_image_tokens, ids.shape[1]
        token_ids = torch.cat(
            [torch.full((1, n_img), -1, device="cpu"), ids, torch.full((1, 1), -1, device="cpu")], dim=1
        )
        kinds = ["image"] * n_img + ["bos"] + ["instruction"] * (n_text - 1) + ["state"]
        if action is not None:
            act_ids = torch.as_tensor(
                self.action_to_ids(np.asarray(action)[None]), dtype=torch.long, device=self.device
            )
            embeds = torch.cat([embeds, self.embed_tokens(act_ids)], dim=1)
            attn = torch.cat([attn, torch.ones_like(act_ids)], dim=1)
            token_ids = torch.cat([token_ids, act_ids.cpu()], dim=1)
            kinds += ["action"] * cfg.action_dim
        masks = {kind: torch.tensor([k == kind for k in kinds], device="cpu") for kind in POSITION_KINDS}
        return VLAInputs(embeds, attn, self.positions(attn), token_ids, masks)

    def build_batch_inputs(self, observations: Sequence[Mapping[str, Any]], instructions: Sequence[str]) -> VLAInputs:
        """Prefill inputs of a batch (one row per observation and instruction), with ``[B, T]`` masks.

        Instructions of different lengths are right-padded inside the instruction segment (as in
        training): the attention mask hides the pads, ``position_ids`` skip them, and a pad
        belongs to no mask, so every row's real positions are those of its batch-1
        :meth:`build_inputs` (shifted past the pads only in the padded tensor's index)."""
        embeds, attn, ids, instr_mask = self._prefix_for(observations, instructions)
        batch, n_img, width = ids.shape[0], self.config.n_image_tokens, ids.shape[1]
        token_ids = torch.cat(
            [torch.full((batch, n_img), -1, device="cpu"), ids, torch.full((batch, 1), -1, device="cpu")], dim=1
        )
        masks = {
            kind: torch.zeros(batch, token_ids.shape[1], dtype=torch.bool, device="cpu") for kind in POSITION_KINDS
        }
        masks["image"][:, :n_img] = True
        masks["instruction"][:, n_img + 1 : n_img + width] = instr_mask[:, 1:].bool()
        masks["state"][:, -1] = True
        return VLAInputs(embeds, attn, self.positions(attn), token_ids, masks)

    def forward(self, inputs: VLAInputs) -> torch.Tensor:
        """Logits (B, T, vocab) of a full forward pass over ``inputs``."""
        out = call_forward(
            self.language_model,
            inputs_embeds=inputs.inputs_embeds,
            attention_mask=inputs.attention_mask,
            position_ids=inputs.position_ids,
        )
        return out.logits

    # ---- acting ------------------------------------------------------------------------------
    def action_to_ids(self, actions: np.ndarray) -> np.ndarray:
        """Raw actions (B, 7) -> action token ids (B, 7)."""
        return self.bins.encode(self.norm_stats.normalize_action(actions))

    def ids_to_action(self, token_ids: np.ndarray) -> np.ndarray:
        """Action token ids (B, 7) -> raw actions (B, 7) (bin centres, un-normalised)."""
        return self.norm_stats.unnormalize_action(self.bins.decode(token_ids))

    def _next_action_id(self, hidden: torch.Tensor) -> torch.Tensor:
        """Greedy choice restricted to the action-bin ids; hidden (B, d) -> ids (B, 1)."""
        return self._action_ids(hidden[:, None])

    def _action_ids(self, hidden: torch.Tensor) -> torch.Tensor:
        """Greedy action-bin ids at every position; hidden (B, T, d) -> ids (B, T)."""
        logits = self.language_model.lm_head(hidden)[..., self.bins.first_id :]
        return logits.argmax(dim=-1) + self.bins.first_id

    @torch.inference_mode()
    def decode_action_ids(
        self,
        embeds: torch.Tensor,
        mask: torch.Tensor,
        use_cache: bool = True,
        speculate: bool = True,
        guess: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Greedy decode of ``action_dim`` tokens after a prefix; (B, 7) ids.

        With ``use_cache`` one prefill pass then one single-token pass per token (the Llama KV
        cache); without, every step recomputes the whole sequence (the reference for tests).
        With ``speculate`` (and the cache), a decoder with no hook on it gets the same greedy tokens
        from fewer passes (:meth:`_decode_jacobi`; ``guess``, e.g. each row's previous action tokens
        ``(B, 7)``, only changes how many; a batch's rows settle together). A decoder whose hooks all
        act on the prefill only (``phase="prefill"``: the steering presets) or edit each position
        from that position alone (vectors added, neurons set) gets its prefill pass alone, as the
        loop does, then the same speculation. Any other hook gets the passes above, which is what
        the hooks' phases and positions describe.
        """
        decoder = self.language_model.model
        if use_cache and speculate and not hooked(decoder, past_prefill=True):
            return self._decode_jacobi(embeds, mask, guess, prefill_alone=hooked(decoder))
        positions = self.positions(mask)
        out = self._decoder_pass(embeds, mask, positions, None, use_cache)
        tokens: list[torch.Tensor] = []
        for step in range(self.config.action_dim):
            next_id = self._next_action_id(out.last_hidden_state[:, -1])
            tokens.append(next_id)
            if step + 1 == self.config.action_dim:
                break
            step_embed = self.embed_tokens(next_id)
            mask = torch.cat([mask, torch.ones_like(next_id)], dim=1)
            positions = torch.cat([positions, positions[:, -1:] + 1], dim=1)
            if use_cache:
                out = self._decoder_pass(step_embed, mask, positions[:, -1:], output_cache(out), True)
            else:
                embeds = torch.cat([embeds, step_embed], dim=1)
                out = self._decoder_pass(embeds, mask, positions, None, False)
        return torch.cat(tokens, dim=1)

    def _decode_jacobi(
        self,
        embeds: torch.Tensor,
        mask: torch.Tensor,
        guess: torch.Tensor | None = None,
        prefill_alone: bool = False,
    ) -> torch.Tensor:
        """Greedy decoding by Jacobi iteration (speculative decoding that drafts from a guess and
        from itself): the tokens of :meth:`decode_action_ids`'s loop in 1 to 7 passes, the fewer the
        more of the guess is right (in closed loop the previous action's tokens are a good guess).

        The first pass runs the prefix and the guessed action tokens together (``prefill_alone``: the
        prefix first, on its own, then the guess from its cache); each pass's greedy
        token at the first unsettled position is right (everything before it is), and every later
        token whose guess agreed with what the pass chose before it is right too. The next pass
        drops the cache past the last settled token and re-feeds the pass's own later choices as
        the new guess. Without a ``guess`` (B, 7) it is standing still. In exact arithmetic the
        tokens are the loop's whatever the guess; in floats a multi-token pass may sum in another
        order than single-token ones, which could change a token only where two bins' logits all
        but tie (benchmarks/batched_rollouts.py compares both paths). Rows of a batch
        settle together: a pass commits the positions settled in every row.
        """
        n = self.config.action_dim
        batch, prefix = embeds.shape[0], embeds.shape[1]
        positions = self.positions(mask)
        after = positions[:, -1:] + 1
        guess = self.zero_motion_ids(batch) if guess is None else guess[:, : n - 1]  # positions 0 .. n-2
        if prefill_alone:  # the prefix's pass is the loop's prefill; the guess then goes on from its cache
            first = self._decoder_pass(embeds, mask, positions, None, True)
            head = self._action_ids(first.last_hidden_state[:, -1:])  # position 0, settled
            guess = torch.cat([head, guess[:, 1:]], dim=1)
            out = self._decoder_pass(
                self.embed_tokens(guess),
                torch.cat([mask, torch.ones_like(guess)], dim=1),
                after + torch.arange(n - 1, device=after.device),
                output_cache(first),
                True,
            )
            chosen = torch.cat([head, self._action_ids(out.last_hidden_state)], dim=1)  # positions 0 .. n-1
        else:
            out = self._decoder_pass(
                torch.cat([embeds, self.embed_tokens(guess)], dim=1),
                torch.cat([mask, torch.ones_like(guess)], dim=1),
                torch.cat([positions, after + torch.arange(n - 1, device=after.device)], dim=1),
                None,
                True,
            )
            chosen = self._action_ids(out.last_hidden_state[:, prefix - 1 :])  # positions 0 .. n-1
        settled = chosen.new_empty((batch, 0))
        while True:
            agree = int((chosen[:, :-1] == guess).all(dim=0).long().cumprod(dim=0).sum())
            settled = torch.cat([settled, chosen[:, : agree + 1]], dim=1)
            done = settled.shape[1]
            if done >= n:
                return settled[:, :n]
            guess = chosen[:, agree + 1 : -1]  # positions done .. n-2
            feed = torch.cat([settled[:, -1:], guess], dim=1)  # from position done - 1
            out = self._decoder_pass(
                self.embed_tokens(feed),
                torch.cat([mask, torch.ones(batch, done + guess.shape[1], dtype=mask.dtype, device=mask.device)], 1),
                after + (done - 1) + torch.arange(feed.shape[1], device=after.device),
                crop_cache(output_cache(out), prefix + done - 1),
                True,
            )
            chosen = self._action_ids(out.last_hidden_state)  # positions done .. n-1

    def zero_motion_ids(self, batch: int) -> torch.Tensor:
        """The action tokens of standing still (all but the last dimension), as the Jacobi guess."""
        still = self.action_to_ids(np.zeros((1, self.config.action_dim)))[:, :-1]
        return torch.as_tensor(still, dtype=torch.long, device=self.device).expand(batch, -1)

    def _decoder_pass(
        self, embeds: torch.Tensor, mask: torch.Tensor, positions: torch.Tensor, cache: Any, use_cache: bool
    ) -> Any:
        """One pass through ``LlamaModel.forward``; its output (``last_hidden_state`` and the cache).

        It goes through the decoder module itself (never around it), so hooks on the decoder see
        every pass: the hook tracker tells prefill from decode steps that way. Without padding no
        mask is passed (causality is implied), which spares the per-call mask construction. The
        keywords go through :mod:`interp.hf_compat`, which names the cache as the installed
        transformers does (a misnamed cache is silently dropped by ``**kwargs``); each step goes on
        from the cache the previous pass returned (4.40 returns a new one, in the legacy form)."""
        attention_mask = None if bool(mask.all()) else mask
        return call_forward(
            self.language_model.model,
            inputs_embeds=embeds,
            attention_mask=attention_mask,
            position_ids=positions,
            cache=cache,
            use_cache=use_cache,
        )

    @torch.inference_mode()
    def predict_actions(
        self,
        observations: Sequence[Mapping[str, Any]],
        instructions: Sequence[str],
        use_cache: bool = True,
        speculate: bool = True,
        guess: torch.Tensor | None = None,
    ) -> np.ndarray:
        """Batched: one raw 7-D action per (observation, instruction); (B, 7) float64."""
        embeds, mask, _, _ = self._prefix_for(observations, instructions)
        ids = self.decode_action_ids(embeds, mask, use_cache=use_cache, speculate=speculate, guess=guess)
        return self.ids_to_action(ids.cpu().numpy())

    def predict_action(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        """One raw 7-D LIBERO action for an env observation and an instruction."""
        return self.predict_actions([observation], [instruction])[0]

    # ---- persistence -------------------------------------------------------------------------
    def save_pretrained(
        self,
        directory: str | Path,
        provenance: Mapping[str, Any] | None = None,
        golden_observations: Sequence[Mapping[str, Any]] | None = None,
        golden_instructions: Sequence[str] | None = None,
    ) -> Path:
        """config.json, model.safetensors, tokenizer files, action_bins.json, norm_stats.json, the
        golden outputs (golden.json + golden.safetensors, see :mod:`interp.models.tiny_vla.golden`: the
        action ids this model gives a few stored observations, which loading recomputes) and the marker
        (written last, so a directory with a marker is complete).

        ``golden_observations`` / ``golden_instructions``: the candidate inputs of the golden samples
        (default: seeded synthetic observations and four task instructions). Nothing is written when
        this environment's KV-cached decoding disagrees with a full forward (ModelError)."""
        return save_policy(self, directory, provenance, golden_observations, golden_instructions)

    @classmethod
    def from_pretrained(cls, directory: str | Path, verify: bool = True) -> TinyVLA:
        """Load a saved tiny VLA; ModelError naming the file that is missing or inconsistent.

        With ``verify`` (the default; a fraction of a second) the golden samples are recomputed and a
        ModelError names the first whose action ids differ from those stored at save time."""
        return load_policy(directory, cls, verify)


def hooked(module: nn.Module, past_prefill: bool = False) -> bool:
    """Whether any forward hook (or a wrapped ``forward``: :mod:`interp.hooks`' pass tracker) is on
    ``module`` or below it, or a global module hook is registered. ``past_prefill``: only hooks that
    need decode passes of one token count (not those marked ``prefill_only`` or ``position_wise``,
    as :func:`interp.hooks.hook_sites` marks its hooks of ``phase="prefill"``, its position-wise
    interventions and its pass tracker)."""
    from torch.nn.modules import module as torch_module

    if torch_module._global_forward_hooks or torch_module._global_forward_pre_hooks:
        return True

    def counts(hook: Any) -> bool:
        marked = getattr(hook, "prefill_only", False) or getattr(hook, "position_wise", False)
        return not (past_prefill and marked)

    return any(
        any(map(counts, (*m._forward_hooks.values(), *m._forward_pre_hooks.values()))) or "forward" in vars(m)
        for m in module.modules()
    )


def images_to_tensor(frames: np.ndarray, size: int) -> torch.Tensor:
    """(B,H,W,3) uint8 -> (B,3,size,size) float in [0,1], area-resized when the size differs."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255.0)
    if x.shape[-1] != size or x.shape[-2] != size:
        x = F.interpolate(x, size=(size, size), mode="area")
    return x
