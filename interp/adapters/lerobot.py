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

``build_inputs`` makes the prefix lerobot's ``embed_prefix`` makes (pi0.5: the whole prompt
tokenized at once, state positions found by character offsets; SmolVLA: image and text
embeddings scaled by sqrt(width) as lerobot scales them). ``forward`` runs it through the
knowledge expert alone with causal attention (lerobot's prefix attends bidirectionally): enough
to capture and steer the VLM's residual stream at known positions. ``act`` plans as the policy's
own ``select_action`` does (a chunk from ``predict_action_chunk``, its first ``n_action_steps``
executed in turn, from a queue each episode keeps: :class:`PlannedActions`); while a plan is made,
``last_inputs`` is the prefix lerobot embedded (recorded from
its ``embed_prefix``), so named positions resolve in its prefix pass, and the joint expert model
is a :attr:`direct_pass_modules` pass: the prefix pass is the prefill, denoising step k is decode
step k, whose positions are the action chunk (``"action"``).

On the real classes (lerobot 0.6.1, tested at tiny sizes): pi0.5's prefix pass and denoising
steps call whole decoder layers, so every site fires; SmolVLA's ``SmolVLMWithExpertModel``
runs each layer's parts (norms, projections, MLP) itself, so inside ``act`` only ``ffn`` sites
fire (``resid`` / ``attn`` fire in ``forward`` only). lerobot 0.6.1 declares Python >= 3.12; on
this Python 3.11 toolkit it imports through :mod:`interp.adapters.lerobot_compat`.
"""

from __future__ import annotations

import inspect
import math
from abc import abstractmethod
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any, Callable, ClassVar

import numpy as np
import torch
from torch import nn

from interp.hf_compat import call_forward
from interp.models.pi05_prompt import (
    PI05_STATE_CLOSE,
    PI05_STATE_OPEN,
    pi05_prompt,
)
from interp.protocol import (
    POSITION_KINDS,
    GroupLayout,
    ModelInputs,
    Segment,
    VLAAdapter,
    get_path,
    module_dtype,
)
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
    #: lerobot's joint model of both experts; it calls it as ``.forward(...)`` once per pass.
    JOINT_MODEL: ClassVar[str] = ""

    def __init__(
        self,
        module: nn.Module,
        tokenizer: Any = None,
        *,
        preprocessor: Processor | None = None,
        postprocessor: Processor | None = None,
        observation_fn: Processor | None = None,
    ) -> None:
        super().__init__(module, tokenizer)
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor
        #: Maps a caller's observation (an env's camera images and robot_states) to the keys above,
        #: for inputs built outside ``act`` (capture from demos); ``act`` leaves it to ``preprocessor``.
        self.observation_fn = observation_fn
        #: Actions executed per planned chunk; None: the policy config's ``n_action_steps`` (else 1).
        self.n_action_steps_override: int | None = None
        self._episode = PlannedActions(self)

    def build_inputs(self, instruction: str, observation: Mapping[str, Any] | None = None) -> ModelInputs:
        if observation is not None and self.observation_fn is not None:
            observation = self.observation_fn(observation)
        return super().build_inputs(instruction, observation)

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

    @property
    def direct_pass_modules(self) -> tuple[nn.Module, ...]:
        joint = get_path(self.module, self.JOINT_MODEL)
        return (joint,) if isinstance(joint, nn.Module) else ()

    # ---- the prefix lerobot embeds inside select_action -------------------------------------
    @abstractmethod
    def _text_kinds(self, token_ids: list[int], prompt: str | None) -> list[str | None]:
        """The kind of each (unpadded) language token of lerobot's prefix."""

    #: Positions after the language tokens in lerobot's prefix (SmolVLA: one state token).
    TRAILING_STATE = 0

    def _prefix_inputs(
        self, embeds: torch.Tensor, pad_mask: torch.Tensor, tokens: torch.Tensor, prompts: list[str | None]
    ) -> ModelInputs:
        """ModelInputs for lerobot's prefix ``embeds`` ``[B, T, d]``, one prompt per row (pad positions
        belong to no kind); masks ``[T]`` for one row, ``[B, T]`` for several (rows may differ)."""
        rows, length, n_text = int(embeds.shape[0]), int(embeds.shape[1]), int(tokens.shape[1])
        text_start = length - n_text - self.TRAILING_STATE
        input_ids = torch.full((rows, length), -1, dtype=torch.long)
        input_ids[:, text_start : text_start + n_text] = tokens.cpu()
        per_row = [
            self._row_kinds(pad_mask[row].bool().cpu(), tokens[row].cpu(), text_start, prompt)
            for row, prompt in zip(range(rows), prompts)
        ]
        masks = {}
        for kind in POSITION_KINDS:
            if any(kind in kinds for kinds, _ in per_row):
                stacked = torch.stack(
                    [torch.tensor([k == kind and bool(v) for k, v in zip(kinds, valid)]) for kinds, valid in per_row]
                )
                masks[kind] = stacked[0] if rows == 1 else stacked
        return ModelInputs(embeds, pad_mask.long(), input_ids, masks)

    def _row_kinds(
        self, valid: torch.Tensor, tokens: torch.Tensor, text_start: int, prompt: str | None
    ) -> tuple[list[str | None], torch.Tensor]:
        """One row of the prefix: the kind at each position (pads: None) and its valid mask ``[T]``."""
        n_text = int(tokens.shape[0])
        text_valid = valid[text_start : text_start + n_text]
        kinds: list[str | None] = ["image"] * text_start + [None] * n_text + ["state"] * self.TRAILING_STATE
        text_ids = tokens[text_valid].tolist()
        for index, kind in zip(torch.nonzero(text_valid).flatten().tolist(), self._text_kinds(text_ids, prompt)):
            kinds[text_start + index] = kind
        return kinds, valid

    @contextmanager
    def _recording_prefix(self, batch: Mapping[str, Any]) -> Iterator[None]:
        """While open, each call of lerobot's ``model.embed_prefix`` sets ``last_inputs`` (its rows are
        the batch's, each named by its own prompt in ``task``)."""
        core = get_path(self.module, "model")
        embed = getattr(core, "embed_prefix", None)
        if not callable(embed):
            yield
            return
        signature = inspect.signature(embed)
        prompts = batch.get("task") if isinstance(batch, Mapping) else None
        prompts = list(prompts) if isinstance(prompts, (list, tuple)) else []

        def recording(*args: Any, **kwargs: Any) -> Any:
            out = embed(*args, **kwargs)
            tokens = list(signature.bind(*args, **kwargs).arguments.values())[2]  # images, masks, tokens
            rows = int(tokens.shape[0])
            named = prompts if len(prompts) == rows else [None] * rows
            self.last_inputs = self._prefix_inputs(out[0], out[1], tokens, named)
            return out

        core.embed_prefix = recording
        try:
            yield
        finally:
            del core.embed_prefix

    # ---- acting -----------------------------------------------------------------------------
    @property
    def n_action_steps(self) -> int:
        if self.n_action_steps_override is not None:
            return int(self.n_action_steps_override)
        return int(getattr(getattr(self.module, "config", None), "n_action_steps", 1) or 1)

    def act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        """The next action of this episode's plan (:class:`PlannedActions`); :meth:`reset` starts one."""
        return self._episode.act(observation, instruction)

    def reset(self) -> None:
        """A new episode: the planned actions are dropped (and the policy's own state reset)."""
        self._episode.reset()
        reset = getattr(self.module, "reset", None)
        if callable(reset):
            reset()

    def seed_episode(self, seed: int) -> None:
        """Make this episode's flow noise a function of ``seed`` (see :class:`PlannedActions`)."""
        self._episode.seed_episode(seed)

    def episode_actor(self) -> PlannedActions:
        """A queue of planned actions of its own over this adapter, for one of several episodes run
        side by side on one policy (``rollouts.batched``): lerobot's queue sits on the shared policy."""
        return PlannedActions(self)

    def plan(self, observation: Mapping[str, Any], instruction: str) -> list[np.ndarray]:
        """The actions one policy call plans: the first ``n_action_steps`` of the chunk lerobot's
        ``predict_action_chunk`` samples (what its ``select_action`` queues), each through the
        postprocessor; one ``select_action`` where the policy has no chunk method or executes one step."""
        return self.plan_rows([observation], [instruction])[0]

    def plan_rows(
        self, observations: Sequence[Mapping[str, Any]], instructions: Sequence[str], noise: torch.Tensor | None = None
    ) -> list[list[np.ndarray]]:
        """:meth:`plan` for several rows in one policy call (each row preprocessed alone, then
        concatenated: :func:`collate_rows`), from the initial flow ``noise`` ``[B, chunk, action dim]``
        (lerobot's ``noise`` keyword) or, where None, the noise the policy draws itself."""
        select = getattr(self.module, "select_action", None)
        if not callable(select):
            raise ModelError(
                f"{self.name} act() delegates to {self.policy_class}.select_action(batch), and "
                f"{type(self.module).__name__} has none: build the policy with lerobot (it declares "
                "Python >= 3.12; on 3.11 call interp.adapters.lerobot_compat.install() before importing it) "
                "and pass it, with its pre/postprocessors, to this adapter"
            )
        batch = self._policy_batch(observations, instructions)
        steps, chunk_fn = self.n_action_steps, getattr(self.module, "predict_action_chunk", None)
        with torch.no_grad(), self._recording_prefix(batch):
            if steps > 1 and callable(chunk_fn):
                chunk = (chunk_fn(batch) if noise is None else chunk_fn(batch, noise=noise))[:, :steps]
                return [
                    [self._action_out(chunk[row : row + 1, k]) for k in range(chunk.shape[1])]
                    for row in range(len(observations))
                ]
            if len(observations) > 1 or noise is not None:
                raise ModelError(
                    f"{self.name}: planning rows together needs the policy's predict_action_chunk "
                    f"and n_action_steps > 1 (it has {steps}); plan each row alone"
                )
            return [[self._action_out(select(batch))]]

    def _policy_batch(self, observations: Sequence[Mapping[str, Any]], instructions: Sequence[str]) -> Any:
        """The rows as the policy's batch: each row preprocessed alone, then :func:`collate_rows`."""
        rows = [{**observation, "task": [instruction]} for observation, instruction in zip(observations, instructions)]
        if self.preprocessor is not None:
            rows = [self.preprocessor(row) for row in rows]
        return rows[0] if len(rows) == 1 else collate_rows(rows)

    def chunk_rows(
        self, observations: Sequence[Mapping[str, Any]], instructions: Sequence[str], noise: torch.Tensor
    ) -> torch.Tensor:
        """The whole denoised chunk ``[B, chunk_size, action dim]`` of each row, from the initial flow
        ``noise`` given (so two runs that differ only in their hooks or prompts share it), in the
        policy's own action space (before any postprocessor). Hooks see the passes of :meth:`plan`:
        the prefix pass, then one decode step per denoising step."""
        chunk_fn = getattr(self.module, "predict_action_chunk", None)
        if not callable(chunk_fn):
            raise ModelError(
                f"{self.name}: the denoised chunk needs {self.policy_class}.predict_action_chunk(batch, noise=...); "
                f"{type(self.module).__name__} has none"
            )
        batch = self._policy_batch(observations, instructions)
        with torch.no_grad(), self._recording_prefix(batch):
            return chunk_fn(batch, noise=noise).detach().float().cpu()

    @property
    def denoise_steps(self) -> int | None:
        """Denoising steps per plan: the config's ``num_inference_steps`` (lerobot's; the tiny pi0.5's
        ``denoise_steps``; SmolVLA's ``num_steps``), None where it names none."""
        config = getattr(self.module, "config", None)
        for name in ("num_inference_steps", "denoise_steps", "num_steps"):
            if isinstance(getattr(config, name, None), int):
                return int(getattr(config, name))
        return None

    @property
    def chunk_size(self) -> int | None:
        """Actions per planned chunk (the config's ``chunk_size``), None where it names none."""
        size = getattr(getattr(self.module, "config", None), "chunk_size", None)
        return int(size) if isinstance(size, int) else None

    @property
    def can_plan_together(self) -> bool:
        """Whether episodes side by side can plan in one call (:meth:`plan_together`): the policy samples
        chunks (``predict_action_chunk``), executes several actions of each, and draws its flow noise
        through ``model.sample_noise``, so each row's noise can be drawn as alone and passed in."""
        model = get_path(self.module, "model")
        return (
            self.n_action_steps > 1
            and callable(getattr(self.module, "predict_action_chunk", None))
            and callable(getattr(model, "sample_noise", None))
        )

    def flow_noise(self) -> torch.Tensor:
        """One row's initial flow noise ``[1, chunk_size, max_action_dim]``, drawn from torch's global
        stream as the policy's ``sample_actions`` draws it when given none."""
        config, model = self.module.config, get_path(self.module, "model")
        device = next(self.module.parameters()).device
        return model.sample_noise((1, int(config.chunk_size), int(config.max_action_dim)), device)

    def plan_together(
        self, episodes: Sequence[PlannedActions], observations: Sequence[Mapping[str, Any]], instructions: Sequence[str]
    ) -> None:
        """Refill the queues of several episodes (:meth:`episode_actor`) in one policy call: each row's
        noise is drawn as its episode alone would draw it (its seed and plan count), so each plans what
        it plans alone, up to float summation order in the batched pass. Nothing changes if it raises."""
        noise = torch.cat([episode.draw_noise() for episode in episodes])
        planned = self.plan_rows(observations, instructions, noise)
        for episode, actions in zip(episodes, planned):
            episode.queue.extend(actions)
            episode.plans += 1

    def _action_out(self, action: Any) -> np.ndarray:
        if self.postprocessor is not None:
            action = self.postprocessor(action)
        return torch.as_tensor(action).detach().float().cpu().numpy().reshape(-1).astype(np.float64)


class PlannedActions:
    """One episode's queue of planned actions (lerobot's ``n_action_steps``): when it is empty the
    policy plans a chunk (:meth:`LeRobotAdapter.plan`) and its actions are executed in turn. Steering
    and capture act on the planning calls; the steps between run no model.

    Flow-matching policies sample noise from torch's global generator. After ``seed_episode(seed)``
    the k-th plan of the episode runs with that generator seeded from (seed, k) and restored after,
    so an episode's noise does not depend on what ran before it or beside it (alone = in a batch),
    and conditions that share an episode seed share their noise (paired comparisons)."""

    def __init__(self, adapter: LeRobotAdapter) -> None:
        self.adapter, self.queue = adapter, deque()
        self.seed: int | None = None
        self.plans = 0

    def reset(self) -> None:
        self.queue.clear()
        self.seed, self.plans = None, 0

    def seed_episode(self, seed: int) -> None:
        self.seed, self.plans = int(seed), 0

    @property
    def needs_plan(self) -> bool:
        """Whether the next :meth:`act` plans (its queue is empty)."""
        return not self.queue

    def act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        if not self.queue:
            with self._noise():
                self.queue.extend(self.adapter.plan(observation, instruction))
            self.plans += 1
        return self.queue.popleft()

    def draw_noise(self) -> torch.Tensor:
        """The flow noise this episode's next plan would draw (:meth:`LeRobotAdapter.flow_noise`)."""
        with self._noise():
            return self.adapter.flow_noise()

    @contextmanager
    def _noise(self) -> Iterator[None]:
        if self.seed is None:
            yield
            return
        devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(int(np.random.SeedSequence([self.seed, self.plans]).generate_state(1)[0]))
            yield


def collate_rows(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Preprocessed batches of one row each -> one batch: tensors and arrays concatenated along their
    leading (batch) dimension, lists joined, other values kept where every row agrees. ``[1, L]``
    tensors of different lengths (token ids and their attention masks, where a tokenizer step pads to
    the longest row, as SmolVLA's does) are right-padded with zeros first: pad positions are masked,
    so a pad's id never reaches a real position."""
    keys = list(rows[0])
    for index, row in enumerate(rows[1:], start=1):
        if list(row) != keys:
            raise ModelError(f"preprocessed row {index} has keys {sorted(row)}; row 0 has {sorted(keys)}")
    batch: dict[str, Any] = {}
    for key in keys:
        values = [row[key] for row in rows]
        first = values[0]
        if isinstance(first, (torch.Tensor, np.ndarray)):
            values = _right_padded(values) if isinstance(first, torch.Tensor) and first.ndim == 2 else values
            shapes = {tuple(v.shape[1:]) for v in values}
            if first.ndim == 0 or len(shapes) > 1:
                raise ModelError(
                    f"preprocessed key {key!r}: rows of shapes {[tuple(v.shape) for v in values]} do "
                    "not concatenate along a leading batch dimension"
                )
            batch[key] = torch.cat(values) if isinstance(first, torch.Tensor) else np.concatenate(values)
        elif isinstance(first, (list, tuple)):
            batch[key] = [item for value in values for item in value]
        elif all(value == first for value in values):
            batch[key] = first
        else:
            raise ModelError(f"preprocessed key {key!r} differs between rows and is neither a tensor nor a list")
    return batch


def _right_padded(values: list[torch.Tensor]) -> list[torch.Tensor]:
    length = max(int(v.shape[1]) for v in values)
    return [nn.functional.pad(v, (0, length - int(v.shape[1]))) for v in values]


# ---- pi0.5 ----------------------------------------------------------------------------------
_PG = "model.paligemma_with_expert.paligemma"
_GEMMA_EXPERT = "model.paligemma_with_expert.gemma_expert.model"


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
    JOINT_MODEL = "model.paligemma_with_expert"
    STATE_OPEN, STATE_CLOSE = PI05_STATE_OPEN, PI05_STATE_CLOSE

    def _image_embeds(self, pixels: torch.Tensor) -> torch.Tensor:
        features = get_path(self.module, f"{_PG}.model").get_image_features(pixels)
        return getattr(features, "pooler_output", features)  # transformers 5 wraps the projection

    def prompt(self, instruction: str, state: Any = None) -> str:
        return pi05_prompt(instruction, state)

    def _prompt_tokens(self, prompt: str) -> tuple[list[int], list[str]]:
        """The prompt tokenized whole, as lerobot's tokenizer step does, and each token's kind: the
        tokens inside the state's characters are ``state``, the others ``instruction``."""
        encoded = self._require_tokenizer()(prompt, return_offsets_mapping=True)
        start = prompt.find(self.STATE_OPEN)
        first = start + len(self.STATE_OPEN) if start >= 0 else len(prompt)
        last = prompt.rfind(self.STATE_CLOSE) if start >= 0 else len(prompt)
        kinds = ["state" if first <= a and b <= last and b > a else "instruction" for a, b in encoded["offset_mapping"]]
        return [int(i) for i in encoded["input_ids"]], kinds

    def _segments(self, instruction: str, observation: Mapping[str, Any] | None) -> list[Segment]:
        state = None if observation is None else observation.get("state")
        ids, kinds = self._prompt_tokens(self.prompt(instruction, state))
        segments = self._image_segments(observation)
        for token_id, kind in zip(ids, kinds):
            if segments and segments[-1].kind == kind and segments[-1].token_ids is not None:
                segments[-1].token_ids.append(token_id)
            else:
                segments.append(Segment(kind, token_ids=[token_id]))
        return segments

    def _text_kinds(self, token_ids: list[int], prompt: str | None) -> list[str | None]:
        if self.tokenizer is None or prompt is None:
            return [None] * len(token_ids)  # without the tokenizer only image positions are named
        ids, kinds = self._prompt_tokens(prompt)
        if ids != token_ids:
            raise ModelError(
                f"{self.name}: this adapter's tokenizer gives {len(ids)} tokens {ids[:8]}... for the "
                f"prompt {prompt!r:.60}, the policy's preprocessor {len(token_ids)} tokens "
                f"{token_ids[:8]}...; pass the preprocessor's tokenizer as tokenizer="
            )
        return kinds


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
    JOINT_MODEL = "model.vlm_with_expert"
    TRAILING_STATE = 1

    def _image_embeds(self, pixels: torch.Tensor) -> torch.Tensor:
        """Connector output scaled by sqrt(width), as lerobot's ``VLAFlowMatching.embed_prefix``."""
        vlm = get_path(self.module, f"{_VLM}.model")
        features = vlm.connector(call_forward(vlm.vision_model, pixel_values=pixels).last_hidden_state)
        return features * math.sqrt(features.shape[-1])

    def embed_tokens(self, token_ids: torch.Tensor) -> torch.Tensor:
        """Token embeddings scaled by sqrt(width), as lerobot scales the language tokens."""
        return super().embed_tokens(token_ids) * math.sqrt(self._embedding.weight.shape[-1])

    def _text_kinds(self, token_ids: list[int], prompt: str | None) -> list[str | None]:
        return ["instruction"] * len(token_ids)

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
