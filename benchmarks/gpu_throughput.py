"""Episodes per second on a GPU box: the policy batched on the device, the envs on CPU threads.

Baseline (named): B = 1 on the same device in the same run. Measured: ``rollouts.batched.LockstepRunner``
(two lanes; the envs step on ``rollouts.batched.env_threads()`` threads beside the policy's calls) at
B = 1, 16, 64, 256 over ``max(2 B, --episodes)`` episodes cycling four tasks with a step limit of
``--max-steps``, after a warm-up; per B: episodes and observations (row steps) per second and the
ratio to B = 1. The tiny VLA places its inputs on its weights' device (``--device``); the tiny
pi0.5 builds its inputs on the CPU, so it is measured on the CPU only, and says so.

Without CUDA it prints that and exits (``--device cpu`` measures the same on the CPU, with ``--batches``
kept small on a laptop). Run: ``python benchmarks/gpu_throughput.py [--device cuda] [--batches 1 16 64 256]
[--episodes 32] [--max-steps 60] [--models tiny-vla-default tiny-pi05-default]``.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from interp.adapters.inspect import LoadOptions
from interp.adapters.loader import load_policy
from interp.models import resolve_model
from rollouts.batched import EpisodeRequest, LockstepRunner, env_threads
from rollouts.episode import make_env

TASKS = ("open_drawer", "stove_on", "bowl_on_plate", "close_drawer")


def measure(policy, batch: int, episodes: int, max_steps: int) -> tuple[float, int]:
    """Wall seconds and row steps of ``episodes`` episodes at ``batch``."""
    size = getattr(policy, "image_size", 128)
    requests = [EpisodeRequest(9000 + i, TASKS[i % len(TASKS)], tag=i) for i in range(episodes)]
    runner = LockstepRunner(policy, lambda task: make_env("tabletop", task, "", size, max_steps), batch)
    with runner:
        start = time.perf_counter()
        for _ in runner.run(requests):
            pass
        return time.perf_counter() - start, runner.stats.steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--max-steps", type=int, default=60)
    parser.add_argument("--models", nargs="+", default=["tiny-vla-default", "tiny-pi05-default"])
    args = parser.parse_args()
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("no CUDA device here: nothing measured (--device cpu measures the CPU path)")
        return
    print(f"device {args.device}, env threads {env_threads()}, torch threads {torch.get_num_threads()}")
    for name in args.models:
        path = str(resolve_model(name))
        policy = load_policy(path, 0, LoadOptions())
        device = args.device if getattr(policy, "places_inputs_on_device", False) else "cpu"
        if device != "cpu":
            policy = load_policy(path, 0, LoadOptions(device=device))
        measure(policy, 2, 2, 3)  # warm-up: kernels, allocator, envs' first renders
        base = None
        for batch in args.batches:
            seconds, steps = measure(policy, batch, max(2 * batch, args.episodes), args.max_steps)
            rate = max(2 * batch, args.episodes) / seconds
            base = base or rate
            print(
                f"{name:<18} on {device:<6} B={batch:<4} {rate:7.2f} episodes/s  {steps / seconds:8.1f} obs/s"
                f"  {rate / base:5.2f}x B=1",
                flush=True,
            )


if __name__ == "__main__":
    sys.exit(main())
