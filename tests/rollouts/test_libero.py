"""Real LIBERO-90 scene through the optional extra: official init states, no-op warm-up, metrics."""

import numpy as np
import pytest

pytest.importorskip("libero.libero", reason="the [libero] extra is installed by make test")

from rollouts.episode import RandomPolicy, run_episode
from rollouts.libero import NO_OP_STEPS, LiberoEnv, parse_env_name  # noqa: E402
from vla_steer.errors import UnknownNameError  # noqa: E402

DRAWER_TASK = "KITCHEN_SCENE1_open_the_top_drawer_of_the_cabinet"


@pytest.fixture(scope="module")
def env():
    e = LiberoEnv("libero_90", DRAWER_TASK, image_size=64, max_steps=20)
    yield e
    e.close()


def test_reset_uses_the_official_init_states(env):
    assert env.instruction == "open the top drawer of the cabinet" and env.init_states.shape[0] == 50
    obs, _ = env.reset(seed=3)
    first = env.get_sim_state()
    env.reset(seed=3)
    np.testing.assert_array_equal(first, env.get_sim_state())
    env.reset(seed=4)
    assert not np.allclose(first, env.get_sim_state())
    # After the warm-up the robot still stands where init state 3 put it (no-ops hold it).
    env.env.set_init_state(env.init_states[3])
    np.testing.assert_allclose(env.env.sim.data.qpos[:7], first[1:8], atol=0.02)
    assert obs["agentview_image"].shape == (64, 64, 3) and obs["robot_states"].shape == (9,)
    assert NO_OP_STEPS == 10


def test_twenty_steps_of_a_policy_record_metrics(env):
    record = run_episode(RandomPolicy(0), env, seed=0, instruction=env.instruction)
    assert record["error"] is None and record["length"] == 20 and record["success"] is False
    assert record["metrics"]["displacement_per_step"] > 0
    assert len(record["eef_positions"]) == 21


def test_tiny_vla_with_a_neuron_override_drives_the_libero_scene(env):
    """The issue's smoke test: the shipped tiny VLA through the adapter protocol, a Häon-style
    override hook attached, 20 steps of a real LIBERO-90 drawer task, metrics recorded."""
    from interp.adapters.inspect import load_adapter
    from interp.interventions import NeuronOverride
    from interp.models import checkpoint_path

    adapter = load_adapter(checkpoint_path())
    d_ffn = adapter.group(None).d_ffn
    neurons = tuple(layer * d_ffn + k for layer in range(adapter.n_layers) for k in (3, 70, 200))
    plain = run_episode(adapter, env, seed=1, instruction=env.instruction)
    with NeuronOverride(neurons, 10.0).apply(adapter):
        steered = run_episode(adapter, env, seed=1, instruction=env.instruction)
    for record in (plain, steered):
        assert record["error"] is None and record["length"] == 20
        assert record["metrics"]["displacement_per_step"] > 0 and len(record["eef_positions"]) == 21
    assert not np.allclose(plain["actions"], steered["actions"])  # the hook acted


def test_env_names_and_unknown_tasks():
    assert parse_env_name("libero:libero_90:" + DRAWER_TASK, None) == ("libero_90", DRAWER_TASK)
    assert parse_env_name("libero:libero_10", "3") == ("libero_10", "3")
    with pytest.raises(UnknownNameError, match="expected one of"):
        LiberoEnv("libero_90", "open_the_fridge")
