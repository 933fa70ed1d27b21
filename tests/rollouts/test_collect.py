"""`vla-steer collect` writes LIBERO's schema; stored states replay to the stored images."""

import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from rollouts.datasets import LIBERO_OBS_KEYS, open_demos
from rollouts.demo_schema import LIBERO_DEMO_ATTRS, LIBERO_DEMO_KEYS
from rollouts.env import TabletopEnv

CLI = [sys.executable, "-m", "steering.cli"]


def run_cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=300)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demos") / "stove_on_quickly.hdf5"
    run_cli(
        "collect",
        "--task",
        "stove_on",
        "--style",
        "quickly",
        "--episodes",
        "3",
        "--seed",
        "0",
        "--image-size",
        "48",
        "--out",
        str(out),
        "--quiet",
    )
    return out


def test_collect_writes_exactly_libero_keys(collected):
    with h5py.File(collected, "r") as f:
        data = f["data"]
        assert set(data.keys()) == {"demo_0", "demo_1", "demo_2"}
        assert data.attrs["num_demos"] == 3
        assert '"language_instruction": "turn on the stove quickly"' in data.attrs["problem_info"]
        total = 0
        for name in data:
            demo = data[name]
            assert set(demo.keys()) == set(LIBERO_DEMO_KEYS)
            assert set(demo["obs"].keys()) == set(LIBERO_OBS_KEYS)
            assert set(LIBERO_DEMO_ATTRS) <= set(demo.attrs.keys())
            assert all(k in LIBERO_DEMO_ATTRS or k.startswith("vla_steer_") for k in demo.attrs)
            n = demo["actions"].shape[0]
            total += n
            assert demo["actions"].shape == (n, 7) and demo.attrs["num_samples"] == n
            assert demo["obs"]["agentview_rgb"].shape == (n, 48, 48, 3)
            assert demo["obs"]["agentview_rgb"].dtype == np.uint8
            assert demo["dones"][-1] == 1 and demo["rewards"][-1] == 1.0
            assert "<mujoco" in demo.attrs["model_file"]
        assert data.attrs["total"] == total


def test_replaying_stored_states_reproduces_stored_images(collected):
    env = TabletopEnv("stove_on", image_size=48)
    with open_demos(collected) as demos:
        demo = demos.demo(1)
        states, images = demo.states, demo.images("agentview_rgb", upright=True)
        wrist = demo.images("eye_in_hand_rgb", upright=True)
        for t in (0, len(demo) // 2, len(demo) - 1):
            env.set_sim_state(states[t])
            np.testing.assert_array_equal(env.render_camera("agentview"), images[t])
            np.testing.assert_array_equal(env.render_camera("robot0_eye_in_hand"), wrist[t])
        # And the raw file holds them turned 180 degrees, as LIBERO's robosuite renders do.
        with h5py.File(collected, "r") as f:
            raw = f["data/demo_1/obs/agentview_rgb"][0]
        np.testing.assert_array_equal(raw[::-1, ::-1], images[0])
    env.close()


def test_replaying_actions_from_init_state_reproduces_the_episode(collected):
    env = TabletopEnv("stove_on", render_images=False)
    with open_demos(collected) as demos:
        demo = demos.demo(0)
        env.reset(options={"init_state": demo.init_state})
        states = demo.states
        for t, action in enumerate(demo.actions):
            *_, success, _, _ = env.step(action)
            if t + 1 < len(states):  # states[t] is the state before action t
                np.testing.assert_allclose(env.get_sim_state(), states[t + 1], atol=1e-9)
        assert success and demo.success


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--task", "fly_away"], "unknown task 'fly_away'"),
        (["--task", "open_drawer", "--style", "fast"], "unknown style 'fast'"),
        (["--task", "open_drawer", "--style", "high"], "unknown style for task 'open_drawer' 'high'"),
        (["--suite", "huge"], "unknown suite 'huge'"),
        (["--suite", "default", "--expert-version", "2"], "unknown expert version '2'"),
    ],
)
def test_bad_names_exit_2_with_the_valid_names(tmp_path, args, expected):
    proc = run_cli("collect", *args, "--out", str(tmp_path / "x.hdf5"), check=False)
    assert proc.returncode == 2
    assert expected in proc.stderr and "Traceback" not in proc.stderr
    assert "expected one of" in proc.stderr
    assert not (tmp_path / "x.hdf5").exists()


def test_interrupted_collection_leaves_no_file_that_reads_as_complete(tmp_path):
    out = tmp_path / "open.hdf5"
    proc = subprocess.Popen(
        [
            *CLI,
            "collect",
            "--task",
            "open_drawer",
            "--style",
            "slowly",
            "--episodes",
            "200",
            "--image-size",
            "32",
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # A shell may start us with SIGINT ignored; the child must see Ctrl-C.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not any(p.name.startswith(".open.hdf5.tmp") for p in tmp_path.iterdir()):
        time.sleep(0.2)
    time.sleep(1.0)  # a few episodes into the temporary file
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode != 0
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [], "temporary file left behind"


def test_render_demo_writes_a_gif_of_the_episode(collected, tmp_path):
    from PIL import Image

    gif = tmp_path / "demo.gif"
    run_cli("render-demo", str(collected), "--demo", "0", "--out", str(gif), "--scale", "2")
    with Image.open(gif) as im, open_demos(collected) as demos:
        assert im.size == (96, 96)
        assert 1 < im.n_frames <= len(demos.demo(0))


def test_render_demo_on_a_file_that_is_not_hdf5(tmp_path):
    bad = tmp_path / "notes.hdf5"
    bad.write_text("not hdf5")
    proc = run_cli("render-demo", str(bad), "--out", str(tmp_path / "x.gif"), check=False)
    assert proc.returncode == 2 and "notes.hdf5" in proc.stderr and "Traceback" not in proc.stderr


def test_recovery_pushes_are_marked_replay_exactly_and_stay_out_of_training(tmp_path):
    from interp.models.train import load_demo_frames, noop_mask
    from rollouts.experts import Perturbation, run_expert

    out = tmp_path / "open_drawer_default.hdf5"
    run_cli(
        "collect",
        "--task",
        "open_drawer",
        "--episodes",
        "2",
        "--seed",
        "3",
        "--image-size",
        "32",
        "--perturb",
        "1",
        "--out",
        str(out),
        "--quiet",
    )
    env = TabletopEnv("open_drawer", render_images=False)
    kept = 0
    with h5py.File(out, "r") as f:
        for k in range(2):
            demo = f[f"data/demo_{k}"]
            mask = demo.attrs["vla_steer_perturbed"].astype(bool)
            actions, states = demo["actions"][()], demo["states"][()]
            assert mask.shape == (len(actions),) and 0 < mask.sum() < len(mask)
            # The mark is the expert's own record of which steps it did not choose.
            expected = run_expert(env, int(demo.attrs["vla_steer_seed"]), perturbation=Perturbation())
            np.testing.assert_array_equal(expected.perturbed, mask)
            np.testing.assert_array_equal(expected.actions, actions)
            # The stored actions are the executed ones: replaying them reproduces every state.
            env.reset(options={"init_state": demo.attrs["init_state"]})
            for t, action in enumerate(actions[:-1]):
                env.step(action)
                np.testing.assert_allclose(env.get_sim_state(), states[t + 1], atol=1e-9)
            kept += int((noop_mask(actions) & ~mask).sum())
    env.close()
    assert len(load_demo_frames(tmp_path, ("agentview",)).actions) == kept
