"""Scripted experts succeed from randomised starts, and their styles change how they move."""

from pathlib import Path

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
        fast = [
            displacement_per_step(run_expert(TabletopEnv(task, "quickly", render_images=False), s)) for s in range(3)
        ]
        slow = [
            displacement_per_step(run_expert(TabletopEnv(task, "slowly", render_images=False), s)) for s in range(3)
        ]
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


def _episodes_with_a_miss(miss, seeds, task="open_drawer", where=lambda env: env.site_pos("handle_site")):
    """(``where`` at reset, expert episode) per seed, with ``miss`` and no random pushes."""
    from rollouts.experts import Perturbation

    env = TabletopEnv(task, render_images=False)
    for seed in seeds:
        env.reset(seed=seed)
        point = where(env).copy()
        yield point, run_expert(env, seed, perturbation=Perturbation(start_probability=0.0, misses=(miss,)))


def test_handle_miss_acts_out_a_policy_mistake_and_the_expert_recovers():
    """Perturbed open_drawer episodes may steer beside / under the handle (marked perturbed); the
    expert then corrects and grasps at handle height within the widened region, and the drawer opens."""
    from rollouts.experts import HANDLE_GRASP_HEIGHT, HANDLE_GRASP_LATERAL, HandleMiss

    miss = HandleMiss(probability=1.0, behind_share=0.0)
    for handle, result in _episodes_with_a_miss(miss, range(3)):
        assert result.success
        marked = np.flatnonzero(result.perturbed)
        assert len(marked) and np.all(np.diff(marked) == 1), "one contiguous miss"
        end = result.eef_positions[marked[-1] + 1] - handle  # where the miss left the gripper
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
            continue  # it slipped past the bar: no stall to recover from
        stalled += 1
        close = int(np.flatnonzero(result.actions[:, 6] > 0.5)[0])
        climb = result.eef_positions[marked[-1] + 1 : close + 1, 2] - handle[2]
        assert climb.max() > HANDLE_ABOVE - 0.015, "started over from the approach point"
    assert stalled >= 2, "most misses from behind end with a finger on the bar"


def _one_marked_run(result) -> np.ndarray:
    marked = np.flatnonzero(result.perturbed)
    assert len(marked) and np.all(np.diff(marked) == 1), "one contiguous miss"
    return marked


@pytest.mark.parametrize("task", ["stove_on", "stove_off"])
def test_a_knob_miss_lands_on_the_cap_and_the_expert_lifts_off_and_starts_over(task):
    """A knob miss comes down near the knob's centre; most stall with the fingers on the cap, far
    above lever height (the policy failure it acts out). The expert then climbs back to its approach
    height before it pushes the lever, and the stove still ends up switched."""
    from rollouts.experts import KNOB_LEVER_Z, KnobMiss

    on_cap = 0
    for centre, result in _episodes_with_a_miss(
        KnobMiss(probability=1.0), range(6), task, lambda env: env.knob_center()
    ):
        assert result.success
        marked = _one_marked_run(result)
        end = result.eef_positions[marked[-1] + 1]
        assert np.linalg.norm(end[:2] - centre[:2]) < KnobMiss().distance[1] + 0.008
        on_cap += end[2] > KNOB_LEVER_Z + 0.025
        after = result.eef_positions[marked[-1] + 1 :, 2]
        lowest_after_climb = after[int(np.argmax(after)) :].min()
        assert after.max() > KNOB_LEVER_Z + 0.055, "started over from the approach point"
        assert lowest_after_climb < KNOB_LEVER_Z + 0.01, "then came down to the lever"
    assert on_cap >= 4, "most knob misses end with the fingers on the cap"


def test_a_bowl_miss_closes_beside_the_bowl_and_the_expert_opens_climbs_and_grasps():
    """A bowl miss comes down to grasp height beside the bowl and closes on nothing (marked); the
    expert opens, climbs back to its approach height and grasps the bowl, which reaches the plate."""
    from rollouts.experts import BOWL_GRASP_Z, OPEN, BowlMiss

    miss = BowlMiss(probability=1.0)
    succeeded = 0
    for bowl, result in _episodes_with_a_miss(miss, range(4), "bowl_on_plate", lambda env: env.body_pos("bowl")):
        marked = _one_marked_run(result)
        end = result.eef_positions[marked[-1] + 1]
        assert miss.distance[0] - 0.012 < np.linalg.norm(end[:2] - bowl[:2]) < miss.distance[1] + 0.012
        assert np.all(result.actions[marked[-miss.close_steps :], 6] > 0.5), "closes where the miss ended"
        assert result.actions[marked[-1] + 1, 6] == OPEN, "the expert opens first"
        if not result.success:
            continue
        succeeded += 1
        grasp = marked[-1] + 1 + int(np.flatnonzero(result.actions[marked[-1] + 1 :, 6] > 0.5)[0])
        assert result.eef_positions[marked[-1] + 1 : grasp, 2].max() > 0.11, "climbed back to its approach"
        assert abs(result.eef_positions[grasp, 2] - BOWL_GRASP_Z) < 0.01
    assert succeeded >= 3


def test_expert_version_3_still_collects_its_episodes_and_4_adds_only_the_knob_and_bowl_misses():
    """The shipped tiny VLA's suite (version 3) stays reproducible: its perturbed episodes carry
    handle misses only; version 4's drawer episodes are the same, its stove episodes are not."""
    from rollouts.collect import CollectJob
    from rollouts.experts import BowlMiss, HandleMiss, KnobMiss

    def job(task, version):
        return CollectJob(task, "", 1, 0, Path("unused.hdf5"), perturb_fraction=1.0, expert_version=version)

    def episode(task, version, seed):
        return run_expert(
            TabletopEnv(task, render_images=False), seed, perturbation=job(task, version).perturbation_for(seed)
        )

    np.testing.assert_array_equal(episode("open_drawer", 3, 2).actions, episode("open_drawer", 4, 2).actions)
    assert [type(m) for m in job("stove_off", 3).perturbation_for(0).misses] == [HandleMiss]
    assert [type(m) for m in job("stove_off", 4).perturbation_for(0).misses] == [HandleMiss, KnobMiss, BowlMiss]
    with pytest.raises(ValueError, match="expert_version must be one of"):
        CollectJob("stove_off", "", 1, 0, Path("x.hdf5"), expert_version=2)
