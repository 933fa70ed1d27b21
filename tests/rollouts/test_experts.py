"""Scripted experts succeed from randomised starts, and their styles change how they move."""
import numpy as np
import pytest

from rollouts import tasks as T
from rollouts.env import TabletopEnv
from rollouts.experts import run_expert


def displacement_per_step(result) -> float:
    return float(np.linalg.norm(np.diff(result.eef_positions, axis=0), axis=1).mean())


@pytest.mark.parametrize("task", sorted(T.TASKS))
def test_expert_succeeds_on_a_handful_of_seeds(task):
    env = TabletopEnv(task, render_images=False)
    results = [run_expert(env, seed) for seed in range(100, 106)]
    assert all(r.success for r in results), [r.length for r in results]
    # Success is the env's own predicate; check the world agrees for the articulated tasks.
    if task == "open_drawer":
        assert env.drawer_qpos() < T.DRAWER_OPEN_BELOW


def test_fast_style_moves_much_more_per_step_than_slow():
    ratios = []
    for task in ("open_drawer", "bowl_on_plate"):
        fast = [displacement_per_step(run_expert(TabletopEnv(task, "quickly", render_images=False), s)) for s in range(3)]
        slow = [displacement_per_step(run_expert(TabletopEnv(task, "slowly", render_images=False), s)) for s in range(3)]
        ratios.append(np.mean(fast) / np.mean(slow))
    assert min(ratios) >= 1.8, ratios


def test_high_style_carries_the_bowl_higher_than_low():
    def peak_bowl_height(style):
        env = TabletopEnv("bowl_behind_plate", style, render_images=False)
        heights = []
        run_expert(env, 5, on_step=lambda obs, action: heights.append(env.body_pos("bowl")[2]))
        return max(heights)

    assert peak_bowl_height("high") > peak_bowl_height("low") + 0.15


def test_same_seed_gives_the_same_demonstration_and_noise_varies_it():
    env = TabletopEnv("stove_on", render_images=False)
    a, b, c = run_expert(env, 4), run_expert(env, 4), run_expert(env, 5)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert a.actions.shape != c.actions.shape or not np.allclose(a.actions, c.actions)
