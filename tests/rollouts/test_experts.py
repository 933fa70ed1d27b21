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


def _episodes_with_a_miss(miss, seeds):
    """(handle position at reset, expert episode) per seed, with ``miss`` and no random pushes."""
    from rollouts.experts import Perturbation

    env = TabletopEnv("open_drawer", render_images=False)
    for seed in seeds:
        env.reset(seed=seed)
        handle = env.site_pos("handle_site").copy()
        yield handle, run_expert(env, seed, perturbation=Perturbation(start_probability=0.0, handle_miss=miss))


def test_handle_miss_acts_out_a_policy_mistake_and_the_expert_recovers():
    """Perturbed open_drawer episodes may steer beside / under the handle (marked perturbed); the
    expert then corrects and grasps at handle height within the widened region, and the drawer opens."""
    from rollouts.experts import HANDLE_GRASP_HEIGHT, HANDLE_GRASP_LATERAL, HandleMiss

    miss = HandleMiss(probability=1.0, behind_share=0.0)
    for handle, result in _episodes_with_a_miss(miss, range(3)):
        assert result.success
        marked = np.flatnonzero(result.perturbed)
        assert len(marked) and np.all(np.diff(marked) == 1), "one contiguous miss"
        end = result.eef_positions[marked[-1] + 1] - handle                 # where the miss left the gripper
        assert 0.0 <= np.linalg.norm(end[:2]) <= miss.lateral[1] + 0.006
        assert miss.below[0] - 0.006 <= end[2] <= 0.03
        close = int(np.flatnonzero(result.actions[:, 6] > 0.5)[0])
        assert close > marked[-1], "the grasp is the expert's, after the miss"
        at_close = result.eef_positions[close] - handle
        assert abs(at_close[2]) < HANDLE_GRASP_HEIGHT + 0.001 or np.linalg.norm(at_close) < 0.006
        assert np.linalg.norm(at_close[:2]) < HANDLE_GRASP_LATERAL + 0.001
    unperturbed = run_expert(TabletopEnv("open_drawer", render_images=False), 0)
    assert not unperturbed.perturbed.any() and unperturbed.success


def test_a_miss_from_behind_stalls_on_the_bar_and_the_expert_lifts_off_and_starts_over():
    """A miss from behind comes down onto the bar (a finger on top: the gripper stops well above the
    handle, behind it); the expert then climbs back to its approach height before it grasps."""
    from rollouts.experts import HANDLE_ABOVE, HandleMiss

    stalled = 0
    for handle, result in _episodes_with_a_miss(HandleMiss(probability=1.0, behind_share=1.0), range(4)):
        assert result.success
        marked = np.flatnonzero(result.perturbed)
        end = result.eef_positions[marked[-1] + 1] - handle
        assert end[0] > 0.012, "the miss comes down behind the handle (+x)"
        if end[2] < 0.02:
            continue                                # it slipped past the bar: no stall to recover from
        stalled += 1
        close = int(np.flatnonzero(result.actions[:, 6] > 0.5)[0])
        climb = result.eef_positions[marked[-1] + 1:close + 1, 2] - handle[2]
        assert climb.max() > HANDLE_ABOVE - 0.015, "started over from the approach point"
    assert stalled >= 2, "most misses from behind end with a finger on the bar"
