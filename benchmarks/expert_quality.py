"""Scripted-expert success rates and style ratios (not a timing: a quality table for RESULTS.md).

For every task: success over N seeded episodes (default style), with a 95 % Wilson interval; for
every task: fast/slow mean end-effector displacement per step (same seeds, paired); for the bowl
tasks: peak bowl height high vs low. Run: `python benchmarks/expert_quality.py [--episodes 100]`.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from rollouts import tasks as T  # noqa: E402
from rollouts.env import TabletopEnv  # noqa: E402
from rollouts.experts import run_expert  # noqa: E402
from rollouts.metrics import wilson_interval  # noqa: E402


def displacement_per_step(result) -> float:
    return float(np.linalg.norm(np.diff(result.eef_positions, axis=0), axis=1).mean())


def peak_bowl_height(task: str, style: str, seed: int) -> float:
    env = TabletopEnv(task, style, render_images=False)
    heights: list[float] = []
    run_expert(env, seed, on_step=lambda obs, action: heights.append(env.body_pos("bowl")[2]))
    return max(heights)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--style-episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args()
    seeds = range(args.seed, args.seed + args.episodes)
    style_seeds = range(args.seed, args.seed + args.style_episodes)
    print(
        f"| task | success ({args.episodes} eps) | 95% Wilson | mean length | fast/slow disp per step "
        f"({args.style_episodes} paired seeds) | high/low peak bowl height (m) | success slowly / quickly |"
    )
    print("|---|---|---|---|---|---|---|")
    for task in T.TASKS:
        env = TabletopEnv(task, render_images=False)
        results = [run_expert(env, s) for s in seeds]
        k = sum(r.success for r in results)
        lo, hi = wilson_interval(k, len(results))
        length = np.mean([r.length for r in results])
        styled = {
            st: [run_expert(TabletopEnv(task, st, render_images=False), s) for s in style_seeds] for st in T.SPEEDS
        }
        speed = {st: [displacement_per_step(r) for r in runs] for st, runs in styled.items()}
        ratio = np.mean(speed["quickly"]) / np.mean(speed["slowly"])
        styled_success = " / ".join(f"{sum(r.success for r in runs)}/{len(runs)}" for runs in styled.values())
        heights = "-"
        if T.get_task(task).has_height_style:
            high = np.mean([peak_bowl_height(task, "high", s) for s in style_seeds])
            low = np.mean([peak_bowl_height(task, "low", s) for s in style_seeds])
            heights = f"{high:.3f} / {low:.3f}"
        print(
            f"| {task} | {k}/{len(results)} = {k / len(results):.0%} | [{lo:.2f}, {hi:.2f}] | {length:.1f} "
            f"| {ratio:.2f} ({np.mean(speed['quickly']) * 1000:.1f} / {np.mean(speed['slowly']) * 1000:.1f} mm) "
            f"| {heights} | {styled_success} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
