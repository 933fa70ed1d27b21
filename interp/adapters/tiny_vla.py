"""The embedded tiny VLA (and its base LM) behind the adapter protocol.

The tiny VLA keeps OpenVLA's layout on purpose: `language_model.model.layers[i].mlp.down_proj`,
`language_model.model.norm`, `language_model.lm_head`, action-bin tokens as the last 256 ids.
Its inputs are built by the model itself (image tokens, `<s>` + instruction, a state token), so
this adapter hands them over with their position masks and records them as `last_inputs` before
every prefill, which is what `interp.hooks` needs to resolve named positions inside `act()`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from interp.adapters.hf_causal_lm import HFCausalLMAdapter
from interp.adapters.lerobot import PI05Adapter
from interp.adapters.openvla import OpenVLAAdapter
from interp.models.io import CAMERA_OBS_KEYS, STATE_KEY, read_marker
from interp.models.tiny_pi05 import TinyPI05Policy, load_pi05
from interp.models.tiny_vla import TinyVLA, load_base_lm
from interp.protocol import ModelInputs, Segment, VLAAdapter
from vla_steer.errors import ModelError


class TinyVLAAdapter(VLAAdapter):
    name = "tiny_vla"
    places_inputs_on_device = True  # the model puts observations on its weights' device (model.to(...))
    # the tiny VLA is built under OpenVLA's module paths, so both resolve the same layout
    LAYOUTS = OpenVLAAdapter.LAYOUTS
    DECODER = OpenVLAAdapter.DECODER
    INPUT_EMBEDDING = OpenVLAAdapter.INPUT_EMBEDDING
    UNEMBEDDING = OpenVLAAdapter.UNEMBEDDING

    def __init__(self, model: Any):
        super().__init__(model, model.tokenizer)
        self.model = model
        self.image_size = int(model.config.image_size)  # the runner renders cameras at this size
        self.norm_stats = model.norm_stats
        self._episode = TinyVLAEpisode(self)  # what act() guesses from: this adapter's own episode

    # ---- tokens ------------------------------------------------------------------------------
    def action_token_ids(self) -> list[int]:
        return list(self.model.bins.token_ids)

    def describe_token(self, token_id: int) -> str:
        token_id = int(token_id)
        bins = self.model.bins
        if bins.is_action_id(token_id):
            value = float(bins.decode(np.array([[token_id]]))[0, 0])
            # The token's own bin (id V-1-b, the tokenizer's <act_b>); re-binning the decoded value
            # would call the top bin 254, since bins 254 and 255 decode to the same centre.
            return f"<act bin {int(bins.id_to_bin(np.array([token_id]))[0])} = {value:+.3f}>"
        return super().describe_token(token_id)

    def action_tokens(self, actions: np.ndarray) -> np.ndarray:
        """Raw 7-D actions -> the action-bin ids the model would emit for them (probe histograms)."""
        return self.model.action_to_ids(np.asarray(actions, dtype=np.float64).reshape(-1, 7))

    # ---- positions ---------------------------------------------------------------------------
    def _segments(self, instruction: str, observation: Mapping[str, Any] | None) -> list[Segment]:
        raise ModelError("the tiny VLA builds its own inputs; use build_inputs(instruction, observation)")

    def build_inputs(self, instruction: str, observation: Mapping[str, Any] | None = None) -> ModelInputs:
        if observation is None:
            raise ModelError("the tiny VLA needs an observation (agentview_image, robot_states) with the instruction")
        vla = self.model.build_inputs(observation, instruction)
        self.last_inputs = _model_inputs(vla)
        return self.last_inputs

    # ---- acting ------------------------------------------------------------------------------
    def act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        """One prefill over [image][<s> instruction][state], then 7 KV-cached action-token steps
        (with no hook on the decoder, the same tokens in fewer passes, guessed from this episode's
        previous action: :meth:`TinyVLA.decode_action_ids`)."""
        return self.act_batch([observation], [instruction], [self._episode])[0]

    def seed_episode(self, seed: int) -> None:
        """At every episode's start (``rollouts.episode.begin_episode``): forget the last episode's
        action, so an episode's guesses, like its tokens, depend on that episode alone."""
        self._episode.seed_episode(seed)

    def episode_actor(self) -> TinyVLAEpisode:
        """One episode's decoding guess over this adapter, for episodes run side by side
        (``rollouts.batched`` hands them back to :meth:`act_batch`)."""
        return TinyVLAEpisode(self)

    def blank_observation(self, level: int) -> dict[str, np.ndarray]:
        size, state_dim = self.image_size, int(self.model.config.state_dim)
        frames = {
            CAMERA_OBS_KEYS[c]: np.full((size, size, 3), level, dtype=np.uint8) for c in self.model.config.cameras
        }
        return {**frames, STATE_KEY: np.zeros(state_dim)}

    @torch.no_grad()
    def act_inputs(self, inputs: ModelInputs) -> np.ndarray:
        """``(B, 7)`` actions from inputs already built (:meth:`build_inputs` or
        :meth:`build_batch_inputs`): the prefill and 7 KV-cached steps, without re-encoding the
        images (what activation patching reruns many times). Records ``inputs`` as ``last_inputs``."""
        self.last_inputs = inputs
        ids = self.model.decode_action_ids(inputs.inputs_embeds, inputs.attention_mask)
        return self.model.ids_to_action(ids.cpu().numpy())

    def build_batch_inputs(self, instructions: Sequence[str], observations: Sequence[Mapping[str, Any]]) -> ModelInputs:
        """One prefill over a batch of rows, recorded as ``last_inputs`` with ``[B, T]`` masks
        (rows right-padded inside the instruction segment; pads are in no mask)."""
        if len(instructions) != len(observations):
            raise ModelError(f"{len(observations)} observations but {len(instructions)} instructions")
        vla = self.model.build_batch_inputs(observations, instructions)
        self.last_inputs = _model_inputs(vla)
        return self.last_inputs

    @torch.no_grad()
    def act_batch(
        self,
        observations: Sequence[Mapping[str, Any]],
        instructions: Sequence[str],
        episodes: Sequence[TinyVLAEpisode] | None = None,
    ) -> np.ndarray:
        """``(B, 7)`` actions, one per row, from one batched prefill and the action tokens of all rows
        decoded together (hooks see per-row positions, see :mod:`interp.hooks`). ``episodes`` (one
        :meth:`episode_actor` per row) supply each row's guess of its tokens, its previous action, and
        keep this action as the next guess. One row is :meth:`act` exactly. Rows agree with their own
        :meth:`act` up to float summation order: the image encoders' convolutions sum in another
        order at another batch size (about 1e-7), which can flip an action bin where two bins'
        logits all but tie."""
        if len(observations) == 1:
            inputs = self.build_inputs(instructions[0], observations[0])
        else:
            inputs = self.build_batch_inputs(list(instructions), list(observations))
        guess = None if episodes is None else self._guesses(episodes)
        ids = self.model.decode_action_ids(inputs.inputs_embeds, inputs.attention_mask, guess=guess)
        for row, episode in enumerate(episodes or ()):
            episode.previous_ids = ids[row : row + 1]
        return self.model.ids_to_action(ids.cpu().numpy())

    def _guesses(self, episodes: Sequence[TinyVLAEpisode]) -> torch.Tensor | None:
        """(B, 7) token guesses: each row's previous action, standing still where it has none."""
        if all(e.previous_ids is None for e in episodes):
            return None
        still = self.model.zero_motion_ids(1)
        return torch.cat([e.previous_ids[:, :-1] if e.previous_ids is not None else still for e in episodes])


class TinyVLAEpisode:
    """One episode's decoding guess (its last action's tokens) over a shared :class:`TinyVLAAdapter`."""

    def __init__(self, adapter: TinyVLAAdapter) -> None:
        self.adapter = adapter
        self.previous_ids: torch.Tensor | None = None

    def seed_episode(self, seed: int) -> None:
        self.previous_ids = None  # an episode's guesses depend on that episode alone

    def act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        return self.adapter.act_batch([observation], [instruction], [self])[0]


def load(path: str | Path) -> VLAAdapter:
    """The loader `interp.adapters.inspect.load_adapter` dispatches to for marked directories."""
    path = Path(path)
    kind = read_marker(path)["kind"]
    if kind == "tiny_pi05":
        return pi05_adapter(load_pi05(path))
    if kind == "base_lm":
        model, tokenizer = load_base_lm(path)
        return HFCausalLMAdapter(model, tokenizer)
    return TinyVLAAdapter(TinyVLA.from_pretrained(path).eval())


def pi05_adapter(policy: TinyPI05Policy):
    """lerobot's layout adapter on the tiny pi0.5, with its preprocessor and observation conversion."""
    adapter = PI05Adapter(policy, policy.tokenizer, preprocessor=policy.preprocess, observation_fn=policy.observation)
    adapter.image_size = policy.config.image_size  # what rollouts render the cameras at
    return adapter


def _model_inputs(vla: Any) -> ModelInputs:
    """The protocol's inputs of a tiny-VLA pass; position kinds with no tokens are left out (the
    action mask always stays: decoding appends to it)."""
    masks = {k: v for k, v in vla.masks.items() if bool(v.any()) or k == "action"}
    return ModelInputs(vla.inputs_embeds, vla.attention_mask, vla.input_ids, masks)
