"""A quick closed-loop check of a policy in the tabletop env (success and speed per step).

The full evaluation runner lives in ``rollouts.runner``; this is the small, dependency-free loop
used while training the tiny VLA and to record the shipped checkpoint's numbers.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np


@dataclass
class ClosedLoopStats:
    task: str
    style: str
    episodes: int
    success_rate: float
    mean_length: float
    displacement_per_step: float      # mean |eef(t+1) - eef(t)| in metres
    seconds_per_action: float


def run_closed_loop(policy: Callable[[dict[str, Any], str], np.ndarray], task: str, style: str = "",
                    episodes: int = 10, seed: int = 100_000, image_size: int = 64,
                    max_steps: int = 400) -> ClosedLoopStats:
    """Roll out ``policy(obs, instruction)`` for seeded episodes (seeds ``seed + i``)."""
    from rollouts.env import TabletopEnv

    env = TabletopEnv(task, style, image_size=image_size, max_steps=max_steps)
    successes, lengths, steps_moved, policy_time, n_actions = [], [], [], 0.0, 0
    try:
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            prev, success = env.eef_pos(), False
            for t in range(max_steps):
                start = time.perf_counter()
                action = policy(obs, env.instruction)
                policy_time += time.perf_counter() - start
                n_actions += 1
                obs, _, success, truncated, _ = env.step(action)
                pos = env.eef_pos()
                steps_moved.append(float(np.linalg.norm(pos - prev)))
                prev = pos
                if success or truncated:
                    break
            successes.append(bool(success))
            lengths.append(t + 1)
    finally:
        env.close()
    return ClosedLoopStats(task, style, episodes, float(np.mean(successes)), float(np.mean(lengths)),
                           float(np.mean(steps_moved)), policy_time / max(1, n_actions))
