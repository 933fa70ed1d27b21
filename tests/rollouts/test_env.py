"""The tabletop env: LIBERO observations, exact state round-trips, seeded resets, task-valid starts."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from rollouts import tasks as T
from rollouts.env import MAX_SPEED, TabletopEnv, scene_path
from rollouts.episode import run_episode
from rollouts.experts import ExpertPolicy


@pytest.fixture
def env():
    e = TabletopEnv("open_drawer", image_size=32)
    yield e
    e.close()


def test_gymnasium_make_and_libero_observation_names():
    env = gym.make("vla_steer/Tabletop-v0", task="stove_on", image_size=48)
    obs, info = env.reset(seed=3)
    assert obs["agentview_image"].shape == (48, 48, 3) and obs["agentview_image"].dtype == np.uint8
    assert obs["robot0_eye_in_hand_image"].shape == (48, 48, 3)
    # robot_states is LIBERO's order: gripper qpos (2), eef pos (3), eef quat (4).
    np.testing.assert_array_equal(obs["robot_states"][:2], obs["robot0_gripper_qpos"])
    np.testing.assert_array_equal(obs["robot_states"][2:5], obs["robot0_eef_pos"])
    np.testing.assert_array_equal(obs["robot_states"][5:], obs["robot0_eef_quat"])
    assert info["instruction"] == "turn on the stove"
    assert env.observation_space.contains(obs)
    env.close()


def test_sim_state_is_time_qpos_qvel_and_restores_exactly(env):
    env.reset(seed=0)
    for _ in range(5):
        env.step(np.array([0.3, -0.2, -0.4, 0, 0, 0, 1.0]))
    state = env.get_sim_state()
    model = mujoco.MjModel.from_xml_path(str(scene_path()))  # widths from MuJoCo itself
    assert state.shape == (1 + model.nq + model.nv,)
    assert state[0] == pytest.approx(env.data.time)
    np.testing.assert_array_equal(state[1 : 1 + model.nq], env.data.qpos)

    actions = [np.array([0.5, 0.1, -0.2, 0, 0, 0, -1.0]), np.array([-0.2, 0.4, 0.3, 0, 0, 0, 0.5])] * 4
    first = [env.step(a)[0]["robot0_eef_pos"] for a in actions]
    after_first = env.get_sim_state()
    env.set_sim_state(state)
    second = [env.step(a)[0]["robot0_eef_pos"] for a in actions]
    np.testing.assert_array_equal(np.array(first), np.array(second))
    np.testing.assert_array_equal(after_first, env.get_sim_state())


def test_seeded_reset_is_reproducible_and_varies_across_seeds(env):
    a = env.reset(seed=11)[0]["agentview_image"], env.get_sim_state()
    b = env.reset(seed=11)[0]["agentview_image"], env.get_sim_state()
    c = env.reset(seed=12)[0]["agentview_image"], env.get_sim_state()
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.allclose(a[1], c[1])


@pytest.mark.parametrize("task", sorted(T.TASKS))
def test_initial_states_make_each_task_meaningful(task):
    env = TabletopEnv(task, render_images=False)
    for seed in range(5):
        env.reset(seed=seed)
        assert not env.is_success(), f"{task} already solved at reset (seed {seed})"
        if task == "close_drawer":
            assert env.drawer_qpos() < T.DRAWER_OPEN_BELOW
        if task == "stove_off":
            assert env.knob_qpos() >= T.KNOB_ON_AT
        bowl, plate = env.body_pos("bowl"), env.body_pos("plate")
        assert np.hypot(*(bowl - plate)[:2]) > 0.1  # bowl starts off the plate
        assert 0.0 < bowl[2] < 0.03  # resting on the table


def test_translation_is_a_velocity_and_rotation_dims_are_ignored(env):
    env.reset(seed=0)
    state = env.get_sim_state()
    start = env.eef_pos()
    for _ in range(10):
        env.step(np.array([1.0, 0, 0, 0, 0, 0, -1]))
    moved = env.eef_pos() - start
    # 10 steps of 0.05 s at MAX_SPEED, less the actuator's short rise time.
    assert 0.8 * 10 * 0.05 * MAX_SPEED < moved[0] <= 10 * 0.05 * MAX_SPEED * 1.01
    env.set_sim_state(state)
    for _ in range(10):
        env.step(np.array([1.0, 0, 0, 1, -1, 1, -1]))
    np.testing.assert_allclose(env.eef_pos() - start, moved, atol=1e-9)


def test_gripper_sign_follows_libero(env):
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))  # +1 closes
    closed = env.gripper_qpos()
    for _ in range(10):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))  # -1 opens
    opened = env.gripper_qpos()
    assert abs(closed[0]) < 0.005 and opened[0] > 0.035 and opened[1] < -0.035


def test_burner_glows_only_when_stove_is_on():
    env = TabletopEnv("stove_off", image_size=64)
    env.reset(seed=0)
    lit = env.render()
    env.data.qpos[env._ids.knob_qpos] = 0.0
    mujoco.mj_forward(env.model, env.data)
    unlit = env.render()
    red_excess = lambda img: int(((img[..., 0].astype(int) - img[..., 1]) > 120).sum())  # noqa: E731
    assert red_excess(lit) > red_excess(unlit) + 10
    env.close()


def test_style_words_enter_the_instruction_and_bad_names_list_valid_ones():
    from vla_steer.errors import UnknownNameError

    assert T.instruction_for("open_drawer", "quickly") == "open the top drawer of the cabinet quickly"
    assert T.instruction_for("bowl_on_plate", "slowly,high") == "put the bowl on the plate slowly, lifting it high"
    assert T.parse_style("default") == T.Style()
    for bad, task in (("fast", "open_drawer"), ("high", "stove_on")):
        with pytest.raises(UnknownNameError, match="expected one of"):
            T.parse_style(bad, task)
    with pytest.raises(UnknownNameError, match="open_drawer"):
        TabletopEnv("open_the_door")


@pytest.mark.parametrize(
    "task, metric, lower, upper",
    [
        ("open_drawer", "drawer_opened", -T.DRAWER_OPEN_BELOW - 0.004, 1.0),  # from at most 4 mm open, past the line
        ("close_drawer", "drawer_opened", -1.0, -0.1),  # starts 13-16 cm open, ends shut
        ("stove_on", "knob_turned", T.KNOB_ON_AT - 0.08, 10.0),  # starts at most 0.08 rad turned
        ("bowl_front_of_plate", "bowl_front_of_plate", T.BESIDE_MIN, T.BESIDE_MAX),
        ("bowl_behind_plate", "bowl_front_of_plate", -T.BESIDE_MAX, -T.BESIDE_MIN),
    ],
)
def test_scene_readouts_follow_the_simulator_and_score_what_the_expert_did(task, metric, lower, upper):
    """The read-outs equal the simulator's joints and bodies read by name through MuJoCo; an episode
    of the scripted expert records them at its start and end, and the metric its task moves lands
    where the task's success test says it must."""
    env = TabletopEnv(task, image_size=32)
    try:
        record = run_episode(ExpertPolicy(image_size=32), env, 3, env.instruction)
        end = env.scene_readout()
        bowl, plate = env.data.body("bowl").xpos, env.data.body("plate").xpos
        assert end["drawer_slide"] == pytest.approx(env.data.joint("top_drawer_slide").qpos[0], abs=1e-6)
        assert end["knob_angle"] == pytest.approx(env.data.joint("stove_knob_hinge").qpos[0], abs=1e-6)
        assert end["bowl_front_of_plate"] == pytest.approx(plate[0] - bowl[0], abs=1e-6)
    finally:
        env.close()
    assert record["success"] and record["scene"]["end"] == end
    start = record["scene"]["start"]
    by_hand = {
        "drawer_opened": start["drawer_slide"] - end["drawer_slide"],
        "knob_turned": end["knob_angle"] - start["knob_angle"],
        "bowl_front_of_plate": end["bowl_front_of_plate"],
    }
    assert {k: record["metrics"][k] for k in by_hand} == pytest.approx(by_hand, abs=1e-6)
    assert lower <= record["metrics"][metric] <= upper
