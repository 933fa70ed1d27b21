"""Is the tiny pi0.5's perception what limits it? The perceiving policy with the true scene in its prompt.

A tiny pi0.5 trained with the perception path (``train-pi05 --preset perceive`` or
``perceive-keypoints``) carries its scene estimate in the prompt's ``State:`` bins. Here the same
episodes run twice on the same seeds: as trained (``perceived``), and with the bins holding the
object state MuJoCo reports (``oracle``: the quantity the estimate was trained to regress, read with
``SceneReader`` from the env's state as the training targets were, standardised with the policy's
saved ``scene_mean`` / ``scene_std``). If the oracle lifts success, the estimate's error is what
limits the policy; if not, the channel (bins -> action expert) or the policy itself is. With
``--scene mean`` the bins hold the training mean instead (no scene information at all): if that
changes nothing either, the policy does not read its scene bins. ``--robot-constant`` holds the
robot's own 9 bins at the middle of their range (0, between the q01 and q99 of the demos), with the
scene bins as ``--scene`` says (``perceived``: the policy's own estimate).

Episodes run one at a time through the rollout runner's ``run_episode`` at one thread; pass the
directory of ``benchmarks/policy_table/pi05.sh`` with ``--table`` to check that the perceived runs
reproduce that table's episodes seed for seed (they must: batched episodes equal single ones).

Run: ``python benchmarks/oracle_scene.py MODEL --tasks stove_off,stove_on --episodes 20 --seed 720000
[--table WORK/LABEL] [--scene truth|mean|perceived] [--robot-constant]``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from interp.adapters.tiny_vla import pi05_adapter
from interp.models.tiny_pi05 import load_pi05, scene_to_state
from interp.models.train import SceneReader
from rollouts.episode import make_env, run_episode


class OracleScene:
    """The adapter with the perception path's estimate replaced by the env's true object state."""

    def __init__(self, adapter, policy, scene: str = "truth", robot_constant: bool = False):
        self.adapter, self.policy, self.reader, self.env = adapter, policy, SceneReader(), None
        self.scene, self.robot_constant = scene, robot_constant
        self.mean, self.std = (np.asarray(policy.norm[k]) for k in ("scene_mean", "scene_std"))

    def reset(self) -> None:
        self.adapter.reset()

    def seed_episode(self, seed: int) -> None:
        self.adapter.seed_episode(seed)

    def bind_env(self, env, seed: int) -> None:
        self.env = env

    def act(self, observation, instruction: str) -> np.ndarray:
        converted = self.policy.observation(observation)
        robot = self.policy.config.state_dim
        own = np.zeros(robot) if self.robot_constant else converted["state"][:robot]
        state = np.concatenate([own, self._scene_bins(observation, converted["state"][robot:])])
        return self.adapter.act({**converted, "state": state}, instruction)

    def _scene_bins(self, observation, perceived: np.ndarray) -> np.ndarray:
        """The scene part of the prompt's state in [-1, 1]: the estimate, the training mean (0) or the truth."""
        if self.scene == "perceived":
            return perceived
        if self.scene == "mean":
            return np.zeros_like(perceived)
        truth = self.reader.read(
            self.env.model_xml, self.env.get_sim_state()[None], np.asarray(observation["robot_states"])[None, 2:5]
        )[0]
        standardised = torch.as_tensor((truth - self.mean) / self.std, dtype=torch.float32)
        return scene_to_state(standardised).double().numpy()


def run_cell(
    policy, task: str, episodes: int, seed: int, scene: str | None, robot_constant: bool = False
) -> list[bool]:
    adapter = pi05_adapter(policy)
    actor = OracleScene(adapter, policy, scene, robot_constant) if scene else adapter
    env = make_env("tabletop", task, "", policy.config.image_size, 400)
    try:
        return [bool(run_episode(actor, env, seed + i, env.instruction)["success"]) for i in range(episodes)]
    finally:
        env.close()


def table_successes(table: Path, task: str) -> dict[int, bool]:
    rows = [json.loads(line) for line in (table / f"{task}_default" / "episodes.jsonl").read_text().splitlines()]
    return {int(r["seed"]): bool(r["success"]) for r in rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", help="a tiny pi0.5 trained with the perception path")
    parser.add_argument("--tasks", default="stove_off,stove_on,bowl_on_plate,open_drawer")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=720000)
    parser.add_argument("--table", type=Path, default=None, help="pi05.sh's WORK/LABEL, to check the perceived runs")
    parser.add_argument(
        "--scene",
        choices=("truth", "mean", "perceived"),
        default="truth",
        help="what the scene bins hold: the true object state, the training mean, or the estimate",
    )
    parser.add_argument("--robot-constant", action="store_true", help="hold the robot's own state bins at 0")
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy = load_pi05(args.model)
    if not policy.config.scene_in_state or "scene_std" not in policy.norm:
        raise SystemExit(f"{args.model}: not a perceiving tiny pi0.5 with its scene standardisation in norm_stats.json")
    label = args.scene + ("+robot0" if args.robot_constant else "")
    print(f"{'task':16s} {'perceived':>10s} {label:>8s} {'both':>5s} {'only ' + label:>12s} {'only perceived':>15s}")
    for task in args.tasks.split(","):
        started = time.time()
        perceived = run_cell(policy, task, args.episodes, args.seed, None)
        oracle = run_cell(policy, task, args.episodes, args.seed, args.scene, args.robot_constant)
        if args.table is not None:
            recorded = table_successes(args.table, task)
            mismatched = [args.seed + i for i, ok in enumerate(perceived) if recorded.get(args.seed + i) != ok]
            if mismatched:
                raise SystemExit(f"{task}: perceived episodes {mismatched} differ from {args.table}'s")
        pairs = list(zip(perceived, oracle))
        print(
            f"{task:16s} {sum(perceived):>7d}/{args.episodes} {sum(oracle):>5d}/{args.episodes} "
            f"{sum(a and b for a, b in pairs):>5d} {sum(b and not a for a, b in pairs):>12d} "
            f"{sum(a and not b for a, b in pairs):>15d}   ({time.time() - started:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
