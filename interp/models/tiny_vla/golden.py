"""The golden check of the tiny VLA and of its base LM (the shared format: :mod:`interp.models.golden`).

Tiny VLA: each sample is (observation, instruction) -> the 7 action token ids of greedy KV-cached
decoding (what ``act()`` runs), cross-checked against a full teacher-forced forward. Base LM: each
sample is a prompt -> its greedy next token ids, KV-cached, cross-checked the same way.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from interp.hf_compat import call_forward, output_cache
from interp.models.golden import (
    N_OBSERVATIONS,
    N_SAMPLES,
    blocky_image,
    compare_passes,
    default_instructions,
    evaluating,
    margin,
    observation_record,
    observation_tensors,
    raise_first,
    read_record,
    sample_observation,
    select_by_margin,
    stored_observations,
    text_record,
)
from interp.models.io import CAMERA_OBS_KEYS, STATE_KEY

LM_NEW_TOKENS = 6
DEFAULT_PROMPTS = (
    "open the top drawer",
    "turn on the",
    "put the bowl on the",
    "close the top drawer of the",
    "turn off the stove",
    "the gripper moves",
    "lift the bowl",
    "the drawer is",
)


# ---- the tiny VLA ---------------------------------------------------------------------------
def synthetic_observations(model: Any, n: int = N_OBSERVATIONS, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Seeded observations at the model's image size: blocky random images, plausible states."""

    cfg, stats = model.config, model.norm_stats
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        obs = {CAMERA_OBS_KEYS[cam]: blocky_image(rng, cfg.image_size) for cam in cfg.cameras}
        obs[STATE_KEY] = stats.state_mean + 0.5 * stats.state_std * rng.standard_normal(cfg.state_dim)
        out.append(obs)
    return out


def _policy_pass(model: Any, obs: Mapping[str, Any], instruction: str) -> tuple[list[int], list[int], torch.Tensor]:
    """(KV-cached action ids, argmax ids of the full teacher-forced forward, its action logits)."""
    images, states = model.prepare_images([obs]), model.prepare_states([obs])
    ids, mask = model.prepare_instructions([instruction])
    embeds, attn = model.prefix(images, ids, mask, states)
    cached = model.decode_action_ids(embeds, attn)
    logits = model.action_logits(images, ids, mask, states, cached)[0, :, model.bins.first_id :]
    full = (logits.argmax(dim=-1) + model.bins.first_id).tolist()
    return cached[0].tolist(), full, logits


def make_policy_golden(
    model: Any,
    observations: Sequence[Mapping[str, Any]] | None = None,
    instructions: Sequence[str] | None = None,
    n_samples: int = N_SAMPLES,
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """golden.json content and golden.safetensors tensors of a tiny VLA: ``n_samples`` of the
    observation x instruction candidates (default: seeded synthetic observations, four task
    instructions), chosen by logit margin."""

    observations = list(observations) if observations is not None else synthetic_observations(model)
    instructions = list(instructions) if instructions is not None else default_instructions()
    keys = [CAMERA_OBS_KEYS[cam] for cam in model.config.cameras] + [STATE_KEY]
    candidates, margins = [], []
    with evaluating(model):
        for j, obs in enumerate(observations):
            for text in instructions:
                cached, _, logits = _policy_pass(model, obs, text)
                candidates.append((j, text, cached))
                margins.append(margin(logits, cached, model.bins.first_id))
    chosen = select_by_margin(margins, min(n_samples, len(candidates)), "tiny VLA")
    used = sorted({candidates[i][0] for i in chosen})
    tensors = observation_tensors(observations, used, keys, STATE_KEY)
    samples = []
    for index, i in enumerate(chosen):
        j, text, ids = candidates[i]
        samples.append(
            {
                "index": index,
                "observation": used.index(j),
                "instruction": text,
                "instruction_ids": [int(t) for t in model.encode_instruction(text)],
                "action_ids": [int(t) for t in ids],
                "action": [round(float(a), 6) for a in model.ids_to_action(np.array([ids]))[0]],
                "margin": round(margins[i], 6),
            }
        )
    return observation_record("tiny_vla", keys, samples), tensors


def verify_policy(model: Any, directory: str | Path) -> dict[str, Any]:
    """Recompute a tiny VLA's golden samples; ModelError naming the first that differs. Returns the record."""
    directory = Path(directory)
    record, observations = stored_observations(directory, "tiny_vla")
    samples = record["samples"]
    failures = []
    with evaluating(model):
        for sample in samples:
            text, expected = sample["instruction"], [int(t) for t in sample["action_ids"]]
            encoded = [int(t) for t in model.encode_instruction(text)]
            if encoded != [int(t) for t in sample["instruction_ids"]]:
                failures.append(
                    (
                        sample,
                        f"the tokenizer now encodes its instruction as {encoded}, not the "
                        f"{sample['instruction_ids']} stored at save time",
                        None,
                    )
                )
                continue
            cached, full, _ = _policy_pass(model, sample_observation(observations, sample, directory), text)
            compare_passes(
                failures, sample, expected, "action ids", (("KV-cached decoding", cached), ("a full forward", full))
            )
    raise_first(directory, record, failures, "instruction")
    return record


# ---- the base LM ----------------------------------------------------------------------------
def _lm_pass(model: nn.Module, prompt_ids: list[int], n_new: int) -> tuple[list[int], list[int], torch.Tensor]:
    """(KV-cached greedy ids, argmax ids of one full forward over prompt + them, its logits)."""
    out = call_forward(model, input_ids=torch.tensor([prompt_ids]), use_cache=True)
    tokens: list[int] = []
    for step in range(n_new):
        tokens.append(int(out.logits[0, -1].argmax()))
        if step + 1 < n_new:
            out = call_forward(model, input_ids=torch.tensor([tokens[-1:]]), cache=output_cache(out), use_cache=True)
    full_ids = torch.tensor([prompt_ids + tokens[:-1]])
    logits = call_forward(model, input_ids=full_ids, use_cache=False).logits[0, len(prompt_ids) - 1 :]
    return tokens, logits.argmax(dim=-1).tolist(), logits


def _prompt_ids(tokenizer: Any, prompt: str) -> list[int]:
    return [int(t) for t in tokenizer(prompt)["input_ids"]]


def make_lm_golden(
    model: nn.Module,
    tokenizer: Any,
    prompts: Sequence[str] | None = None,
    n_samples: int = N_SAMPLES - 2,
    n_new: int = LM_NEW_TOKENS,
) -> dict[str, Any]:
    """golden.json content of a base LM: ``n_samples`` prompts and their greedy next-token ids."""
    prompts = list(prompts) if prompts is not None else list(DEFAULT_PROMPTS)
    candidates, margins = [], []
    with evaluating(model):
        for prompt in prompts:
            ids = _prompt_ids(tokenizer, prompt)
            tokens, _, logits = _lm_pass(model, ids, n_new)
            candidates.append((prompt, ids, tokens))
            margins.append(margin(logits, tokens))
    chosen = select_by_margin(margins, min(n_samples, len(candidates)), "base LM")
    samples = [
        {
            "index": index,
            "prompt": candidates[i][0],
            "prompt_ids": candidates[i][1],
            "next_ids": candidates[i][2],
            "next_text": tokenizer.decode(candidates[i][2]),
            "margin": round(margins[i], 6),
        }
        for index, i in enumerate(chosen)
    ]
    return text_record("base_lm", samples, new_tokens=n_new)


def verify_lm(model: nn.Module, tokenizer: Any, directory: str | Path) -> dict[str, Any]:
    """Recompute a base LM's golden samples; ModelError naming the first that differs. Returns the record."""
    directory = Path(directory)
    record = read_record(directory, "base_lm")
    failures = []
    with evaluating(model):
        for sample in record["samples"]:
            expected, stored_ids = [int(t) for t in sample["next_ids"]], [int(t) for t in sample["prompt_ids"]]
            encoded = _prompt_ids(tokenizer, sample["prompt"])
            if encoded != stored_ids:
                failures.append(
                    (
                        sample,
                        f"the tokenizer now encodes its prompt as {encoded}, not the {stored_ids} stored at save time",
                        None,
                    )
                )
                continue
            cached, full, _ = _lm_pass(model, stored_ids, len(expected))
            compare_passes(
                failures,
                sample,
                expected,
                "next ids",
                (("KV-cached greedy decoding", cached), ("a full forward", full)),
            )
    raise_first(directory, record, failures, "prompt")
    return record
