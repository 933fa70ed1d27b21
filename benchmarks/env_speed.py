"""Environment steps per second on ONE core: with both 128x128 cameras rendered, and physics only.

Baseline (named): the physics-only step of the same env in the same run; the ratio says what
rendering two cameras costs. Run: `python benchmarks/env_speed.py [--steps 2000] [--size 128]`.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa llvmpipe: render on this one core too
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

import time  # noqa: E402

import numpy as np  # noqa: E402

from rollouts.env import TabletopEnv  # noqa: E402


def steps_per_second(render: bool, steps: int, size: int, seed: int = 0) -> float:
    env = TabletopEnv("bowl_on_plate", image_size=size, render_images=render)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, size=(steps, 7))
    env.reset(seed=seed)
    for a in actions[:20]:  # warm up (renderer context, caches)
        env.step(a)
    start = time.perf_counter()
    for i, a in enumerate(actions):
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset(seed=seed + i)
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    physics = max(steps_per_second(False, args.steps, args.size) for _ in range(args.repeats))
    rendered = max(steps_per_second(True, args.steps, args.size) for _ in range(args.repeats))
    print(f"one core, {args.steps} steps, best of {args.repeats}")
    print(f"physics only (baseline):            {physics:8.1f} steps/s")
    print(f"physics + 2 cameras {args.size}x{args.size}:      {rendered:8.1f} steps/s")
    print(f"ratio rendered / physics-only:      {rendered / physics:8.3f}")
    print(f"target >= 200 steps/s rendered:     {'PASS' if rendered >= 200 else 'FAIL'}")


if __name__ == "__main__":
    main()
