"""The golden check of the tiny pi0.5 (the shared format: :mod:`interp.models.golden`).

Each sample is (observation, instruction, noise seed) -> the action chunk its flow denoises from
that seed's noise. Actions are continuous, so they must agree within ``PI05_TOLERANCE`` (the float
noise of another thread count is far below it; a dropped cache or mask changes them by tenths).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from interp.models.golden import (
    N_OBSERVATIONS,
    N_SAMPLES,
    blocky_image,
    default_instructions,
    evaluating,
    observation_record,
    observation_tensors,
    raise_first,
    sample_observation,
    stored_observations,
)
from interp.models.io import CAMERA_OBS_KEYS, STATE_KEY

PI05_TOLERANCE = 1e-4  # largest |action difference| a tiny pi0.5 golden sample may show


def _pi05_chunk(policy: Any, obs: Mapping[str, Any], instruction: str, seed: int) -> tuple[list[int], torch.Tensor]:
    """(the prompt's ids, the chunk ``[chunk, 7]`` denoised from the noise of ``seed``)."""
    prompt = policy.prompt(instruction, policy.observation(obs)["state"])
    ids = [int(t) for t in policy.tokenizer(prompt)["input_ids"]]
    chunk = policy.actions([obs], [prompt], torch.Generator().manual_seed(seed))[0]
    return ids, chunk


def pi05_observations(policy: Any, n: int = N_OBSERVATIONS, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Seeded observations at a tiny pi0.5's image size: blocky random images, states inside q01..q99."""

    cfg, rng = policy.config, np.random.default_rng(seed)
    low, high = np.asarray(policy.norm["state_q01"]), np.asarray(policy.norm["state_q99"])
    out = []
    for _ in range(n):
        obs = {CAMERA_OBS_KEYS[cam]: blocky_image(rng, cfg.image_size) for cam in cfg.cameras}
        obs[STATE_KEY] = low + (high - low) * rng.uniform(0.2, 0.8, len(low))
        out.append(obs)
    return out


def make_pi05_golden(
    policy: Any,
    observations: Sequence[Mapping[str, Any]] | None = None,
    instructions: Sequence[str] | None = None,
    n_samples: int = N_SAMPLES,
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """golden.json content and golden.safetensors tensors of a tiny pi0.5: ``n_samples`` pairs of the
    observations (default :func:`pi05_observations`) and instructions, each with its own noise seed."""

    observations = list(observations) if observations is not None else pi05_observations(policy)
    instructions = list(instructions) if instructions is not None else default_instructions()
    keys = [CAMERA_OBS_KEYS[cam] for cam in policy.config.cameras] + [STATE_KEY]
    pairs = [(j, text) for j in range(len(observations)) for text in instructions]
    pairs = [pairs[round(k * (len(pairs) - 1) / max(1, n_samples - 1))] for k in range(min(n_samples, len(pairs)))]
    used = sorted({j for j, _ in pairs})
    tensors = observation_tensors(observations, used, keys, STATE_KEY)
    samples = []
    with evaluating(policy):
        for index, (j, text) in enumerate(pairs):
            ids, chunk = _pi05_chunk(policy, observations[j], text, seed=index)
            samples.append(
                {
                    "index": index,
                    "observation": used.index(j),
                    "instruction": text,
                    "prompt_ids": ids,
                    "noise_seed": index,
                    "chunk": [[float(a) for a in row] for row in chunk.tolist()],
                }
            )
    return observation_record("tiny_pi05", keys, samples, tolerance=PI05_TOLERANCE), tensors


def verify_pi05(policy: Any, directory: str | Path) -> dict[str, Any]:
    """Recompute a tiny pi0.5's golden chunks; ModelError naming the first that differs. Returns the record."""
    directory = Path(directory)
    record, observations = stored_observations(directory, "tiny_pi05")
    failures = []
    with evaluating(policy):
        for sample in record["samples"]:
            obs = sample_observation(observations, sample, directory)
            ids, chunk = _pi05_chunk(policy, obs, sample["instruction"], int(sample["noise_seed"]))
            if ids != [int(t) for t in sample["prompt_ids"]]:
                failures.append(
                    (
                        sample,
                        f"the tokenizer now encodes its prompt as {ids[:12]}..., not the "
                        f"{sample['prompt_ids'][:12]}... stored at save time",
                        None,
                    )
                )
                continue
            worst = float((chunk - torch.tensor(sample["chunk"], dtype=chunk.dtype)).abs().max())
            if not worst <= PI05_TOLERANCE:
                failures.append(
                    (
                        sample,
                        f"its action chunk differs from the stored one by up to {worst:.3g} "
                        f"(tolerance {PI05_TOLERANCE:g})",
                        None,
                    )
                )
    raise_first(directory, record, failures, "instruction")
    return record
