"""A flow-matching policy's chunk, denoised as a rollout would: which adapters plan chunks with an
action expert (:func:`plans_chunks`, :func:`expert_groups`), the flow noise of an episode's plan
(:func:`frame_noise`), and one frame's chunk from that noise (:func:`denoise_frame`), what
patching, probes, steering directions and activation stores of the action expert read."""

from __future__ import annotations

from typing import Any

import torch

from interp.protocol import VLAAdapter


def plans_chunks(adapter: VLAAdapter) -> bool:
    """Whether ``adapter`` samples whole chunks from given noise with a second (action) expert."""
    return callable(getattr(adapter, "chunk_rows", None)) and len(adapter.layer_groups) >= 2


def expert_groups(adapter: VLAAdapter) -> tuple[str, str]:
    """(the knowledge expert's layer group, the action expert's): the adapter's first two groups."""
    names = list(adapter.layer_groups)
    return names[0], names[1]


def is_action_expert(adapter: VLAAdapter, expert: str | None) -> bool:
    """Whether the layer group ``expert`` is ``adapter``'s action expert (a residual that exists only
    while a chunk is denoised)."""
    return expert is not None and plans_chunks(adapter) and expert == expert_groups(adapter)[1]


def frame_noise(adapter: VLAAdapter, episode_seed: int, step: int) -> torch.Tensor:
    """The initial flow noise ``[1, chunk, dim]`` of the plan that acts at ``step`` of an episode
    seeded ``episode_seed`` (what its rollout draws: the plan count is step // n_action_steps)."""
    actor = adapter.episode_actor()
    actor.seed_episode(int(episode_seed))
    actor.plans = int(step) // max(int(adapter.n_action_steps), 1)
    return actor.draw_noise()


def denoise_frame(adapter: VLAAdapter, instruction: str, observation: Any, episode_seed: int, step: int) -> Any:
    """One chunk of ``observation`` denoised from the noise of the plan that acts at ``step`` of an
    episode seeded ``episode_seed`` (:func:`frame_noise`): what hooks on the action expert see of that frame."""
    noise = frame_noise(adapter, episode_seed, step)
    return adapter.chunk_rows([converted_observation(adapter, observation)], [instruction], noise)


def converted_observation(adapter: VLAAdapter, observation: Any) -> Any:
    """An env observation as the policy reads it (the adapter's ``observation_fn``), converted once."""
    convert = getattr(adapter, "observation_fn", None)
    return convert(observation) if callable(convert) and observation is not None else observation
