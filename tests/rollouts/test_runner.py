"""Closed-loop evaluation: episodes.jsonl, metrics recomputed independently, crashes, resume."""

import json

import numpy as np
import pytest

from rollouts.episode import RandomPolicy
from rollouts.experts import ExpertPolicy
from rollouts.runner import EvalConfig, evaluate, read_episodes
from vla_steer.errors import VlaSteerError


class CrashingPolicy(RandomPolicy):
    def act(self, observation, instruction):
        if observation["robot0_eef_pos"][2] < 10 and self.rng.random() < 0.5:
            raise RuntimeError("policy exploded")
        return super().act(observation, instruction)


def test_random_policy_episodes_and_metrics_recomputed(tmp_path):
    config = EvalConfig("open_drawer", "quickly", episodes=2, seed=3, max_steps=25, image_size=32, gifs=1)
    summary = evaluate(RandomPolicy(0), config, tmp_path, quiet=True)
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2
    for i, line in enumerate(lines):
        ep = json.loads(line)
        assert ep["episode"] == i and ep["seed"] == 3 + i and ep["error"] is None
        assert ep["instruction"] == "open the top drawer of the cabinet quickly"
        pos = np.array(ep["eef_positions"])
        assert ep["length"] == len(ep["actions"]) == len(pos) - 1 == 25  # random never opens it
        steps = [np.sqrt(((b - a) ** 2).sum()) for a, b in zip(pos[:-1], pos[1:])]
        assert ep["metrics"]["displacement_per_step"] == pytest.approx(np.mean(steps), abs=1e-5)
        assert ep["metrics"]["peak_height"] == pytest.approx(pos[:, 2].max(), abs=1e-5)
    assert summary["success_rate"] == 0.0 and summary["errors"] == 0
    assert (tmp_path / "gifs" / "episode_000.gif").exists() and not (tmp_path / "gifs" / "episode_001.gif").exists()
    assert json.loads((tmp_path / "summary.json").read_text())["episodes"] == 2


def test_successful_policy_is_scored_as_success(tmp_path):
    summary = evaluate(ExpertPolicy(image_size=32), EvalConfig("stove_on", episodes=3, seed=0), tmp_path, quiet=True)
    assert summary["successes"] == 3 and summary["success_rate"] == 1.0
    low, high = summary["success_ci95"]
    assert 0.3 < low < 0.5 and high == 1.0  # Wilson, not a degenerate [1, 1]


def test_crashed_episodes_are_recorded_and_counted_apart(tmp_path):
    summary = evaluate(CrashingPolicy(1), EvalConfig("stove_off", episodes=4, max_steps=10), tmp_path, quiet=True)
    episodes = list(read_episodes(tmp_path))
    crashed = [e for e in episodes if e["error"]]
    assert crashed and all("policy exploded" in e["error"] and e["success"] is None for e in crashed)
    assert summary["errors"] == len(crashed)
    assert summary["episodes"] == 4 and summary["successes"] == 0


def test_resume_adds_only_missing_episodes_and_refuses_a_different_config(tmp_path):
    evaluate(RandomPolicy(0), EvalConfig("stove_on", episodes=2, max_steps=5), tmp_path, quiet=True)
    first = (tmp_path / "episodes.jsonl").read_text().splitlines()
    with open(tmp_path / "episodes.jsonl", "a") as f:
        f.write('{"episode": 2, "tor')  # killed mid-write
    evaluate(RandomPolicy(0), EvalConfig("stove_on", episodes=4, max_steps=5), tmp_path, quiet=True)
    episodes = list(read_episodes(tmp_path))
    assert sorted(e["episode"] for e in episodes) == [0, 1, 2, 3]
    assert (tmp_path / "episodes.jsonl").read_text().splitlines()[:2] == first
    with pytest.raises(VlaSteerError, match="config.json.*seed"):
        evaluate(RandomPolicy(0), EvalConfig("stove_on", episodes=4, seed=9, max_steps=5), tmp_path, quiet=True)
