"""Both training stages on the micro preset: the loss falls, outputs load, resuming is exact."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys
import time
from contextlib import contextmanager

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from interp.models.tiny_vla import TinyVLA, load_base_lm
from interp.models.train import PRESETS, get_preset, train_policy
from vla_steer.errors import UnknownNameError


@pytest.fixture(scope="module")
def micro_run(tiny_demos, tmp_path_factory):
    out = tmp_path_factory.mktemp("micro") / "policy"
    return train_policy(tiny_demos, out, "micro", seed=0, quiet=True)


def test_micro_preset_learns_from_scratch(micro_run):
    losses = micro_run.losses
    assert len(losses) == PRESETS["micro"].steps
    assert np.mean(losses[-20:]) < 0.6 * np.mean(losses[:10])


def test_outputs_load_and_carry_provenance(micro_run, tiny_demos):
    model = TinyVLA.from_pretrained(micro_run.out)
    marker = json.loads((micro_run.out / "vla_steer_tiny_vla.json").read_text())
    prov = marker["provenance"]
    assert marker["kind"] == "tiny_vla" and prov["seed"] == 0 and prov["preset"]["name"] == "micro"
    from vla_steer.threads import auto_threads

    base_prov = json.loads((micro_run.out / "base_lm" / "vla_steer_tiny_vla.json").read_text())["provenance"]
    assert prov["threads"] == base_prov["threads"] == micro_run.threads == auto_threads()  # 'auto', resolved
    for entry in prov["data_files"]:
        digest = hashlib.sha256((tiny_demos / entry["file"]).read_bytes()).hexdigest()
        assert entry["sha256"] == digest
    base = micro_run.out / "base_lm"
    assert json.loads((base / "vla_steer_tiny_vla.json").read_text())["kind"] == "base_lm"
    lm, _ = load_base_lm(base)
    assert lm.config.hidden_size == model.config.d_model
    assert model.config.image_size == 32
    # q01/q99 come from the demos' actions; the gripper dimension is not normalised.
    stats = json.loads((micro_run.out / "norm_stats.json").read_text())
    assert stats["action"]["mask"] == [True] * 6 + [False]
    action = model.predict_action(_obs_from_demo(tiny_demos), "turn on the stove")
    assert action.shape == (7,) and np.all(np.abs(action) <= 1)


def _obs_from_demo(demos_dir):
    from rollouts.datasets import open_demos

    with open_demos(sorted(demos_dir.glob("*.hdf5"))[0]) as f:
        demo = next(iter(f))
        return {
            "agentview_image": demo.images("agentview_rgb")[0],
            "robot0_eye_in_hand_image": demo.images("eye_in_hand_rgb")[0],
            "robot_states": demo.robot_states[0],
        }


@contextmanager
def busy_cores(n: int):
    """``n`` processes spinning at full speed beside the test: a loaded machine."""
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        time.sleep(0.5)  # let them get going
        yield
    finally:
        for proc in spinners:
            proc.kill()
            proc.wait()


def test_resumed_training_equals_uninterrupted_on_a_loaded_machine(micro_run, tiny_demos, tmp_path):
    """With every core busy, an uninterrupted run, a run resumed from its step-15 checkpoint and
    one resumed asking for another thread count give the same weights bit for bit. (Before the
    thread count was fixed and recorded, a timing-driven tuner re-picked it mid-run and again on
    resume, and 1- and 2-thread steps round differently: the weights differed.)"""
    import shutil

    from interp.models.train import ThreadCountWarning
    from vla_steer.threads import auto_threads

    preset = dataclasses.replace(get_preset("micro"), steps=30, checkpoint_every=15, lm_every=4)
    base = micro_run.out / "base_lm"
    with busy_cores(max(2, auto_threads())):
        first = train_policy(tiny_demos, tmp_path / "a", preset, seed=1, base_lm=base, quiet=True)
        ckpt = tmp_path / "a" / "checkpoint"
        state = json.loads((ckpt / "trainer_state.json").read_text())
        assert state["step"] == 15 and state["threads"] == auto_threads() == first.threads
        assert "rng_state" in load_file(str(ckpt / "optimizer.safetensors"))
        # "Interrupt" after the checkpoint: other output dirs that hold only the step-15 checkpoint.
        shutil.copytree(ckpt, tmp_path / "b" / "checkpoint")
        shutil.copytree(ckpt, tmp_path / "c" / "checkpoint")
        resumed = train_policy(tiny_demos, tmp_path / "b", preset, seed=1, base_lm=base, quiet=True)
        other = dataclasses.replace(preset, threads=first.threads + 1)
        with pytest.warns(
            ThreadCountWarning, match=f"recorded {first.threads} torch threads, not the {first.threads + 1} asked for"
        ):
            kept = train_policy(tiny_demos, tmp_path / "c", other, seed=1, base_lm=base, quiet=True)
    assert resumed.losses == first.losses == kept.losses  # steps 16..30 recomputed after the resume
    assert resumed.threads == kept.threads == first.threads
    a = load_file(str(tmp_path / "a" / "model.safetensors"))
    for run in ("b", "c"):
        b = load_file(str(tmp_path / run / "model.safetensors"))
        assert a.keys() == b.keys()
        assert [k for k in a if not torch.equal(a[k], b[k])] == [], run
    prov = json.loads((tmp_path / "c" / "vla_steer_tiny_vla.json").read_text())["provenance"]
    assert prov["threads"] == first.threads and prov["preset"]["threads"] == first.threads + 1


def test_unknown_preset_lists_the_valid_ones():
    with pytest.raises(UnknownNameError, match="default, micro"):
        get_preset("huge")


def test_noop_mask_drops_idle_repeats_only():
    from interp.models.train import noop_mask

    a = np.zeros((6, 7))
    a[0, :3] = 0.5  # move, gripper half open
    a[1, 6] = 1.0  # still, but the gripper command changes: kept
    a[2, 6] = a[3, 6] = 1.0  # still, same command: no-ops
    a[4, :3], a[4, 6] = (-0.5, 0, 0), 1.0
    a[5, 6] = -1.0  # gripper opens: kept
    assert noop_mask(a).tolist() == [True, True, False, False, True, True]


def test_demo_frames_match_the_files_read_with_h5py(tiny_demos):
    import h5py

    from interp.models.train import load_demo_frames

    frames = load_demo_frames(tiny_demos, ("agentview",))
    kept = switches = 0
    for path in sorted(tiny_demos.glob("*.hdf5")):
        with h5py.File(path, "r") as f:
            for name in f["data"]:
                acts = f["data"][name]["actions"][()]
                idle = (np.abs(acts[1:, :6]).max(1) < 1e-6) & (acts[1:, 6] == acts[:-1, 6])
                kept += len(acts) - int(idle.sum())
                grip = acts[np.concatenate([[True], ~idle]), 6]
                switches += int((grip[1:] != grip[:-1]).sum())
    assert len(frames) == kept and int(frames.gripper_switch.sum()) == switches
    assert frames.images["agentview"].shape[1:] == (32, 32, 3)
    assert sorted(frames.instructions) == ["open the top drawer of the cabinet quickly", "turn on the stove"]


def test_scene_targets_match_the_env(tiny_demos):
    """The scene head's targets, computed from demo states through the stored MJCF, equal the
    env's own accessors after restoring the same state."""
    from interp.models.train import SceneReader
    from rollouts.datasets import open_demos
    from rollouts.env import TabletopEnv

    reader = SceneReader()
    with open_demos(sorted(tiny_demos.glob("*.hdf5"))[0]) as f:
        demo = next(iter(f))
        names = reader.names(demo.model_file)
        values = reader.read(demo.model_file, demo.states[3:4], demo.robot_states[3:4, 2:5])[0]
        state = demo.states[3]
    scene = dict(zip(names, values))
    env = TabletopEnv("stove_on", render_images=False)
    env.reset(seed=0)
    env.set_sim_state(state)
    assert scene["top_drawer_slide"] == pytest.approx(env.drawer_qpos())
    assert scene["stove_knob_hinge"] == pytest.approx(env.knob_qpos())
    for body in ("bowl", "plate", "knob"):
        rel = [scene[f"{body}.rel_{a}"] for a in "xyz"]
        np.testing.assert_allclose(rel, env.body_pos(body) - env.eef_pos(), atol=1e-9)
    env.close()


def _approach(act, task: str, seed: int, steps: int = 60) -> float:
    """How much closer (metres) the gripper got to the task's first target than it started."""
    from rollouts.env import TabletopEnv

    env = TabletopEnv(task, "", image_size=32, max_steps=steps)
    try:
        obs, _ = env.reset(seed=seed)
        target = env.knob_center() if task.startswith("stove") else env.site_pos("handle_site")
        start = closest = float(np.linalg.norm(env.eef_pos() - target))
        for _ in range(steps):
            obs, _, done, truncated, _ = env.step(act(obs, env.instruction))
            closest = min(closest, float(np.linalg.norm(env.eef_pos() - target)))
            if done or truncated:
                break
        return start - closest
    finally:
        env.close()


def test_micro_policy_beats_random_in_closed_loop(micro_run):
    """Trained for seconds on 8 demos, the micro policy still heads for the knob or the handle
    that its instruction names, on initial states it never saw; uniform random actions do not."""
    from rollouts.episode import RandomPolicy

    model = TinyVLA.from_pretrained(micro_run.out)
    random_policy = RandomPolicy(0)
    pairs = []
    for task in ("stove_on", "open_drawer"):
        for seed in range(900, 903):
            random_policy.bind_env(None, seed)
            pairs.append((_approach(model.predict_action, task, seed), _approach(random_policy.act, task, seed)))
    trained, random_ = np.array(pairs).T
    assert trained.mean() > 0.05 and trained.mean() > random_.mean() + 0.03, (trained, random_)


def test_cli_overrides_steps_and_pins_threads(micro_run, tiny_demos, tmp_path):
    from typer.testing import CliRunner

    from steering.cli import app

    out = tmp_path / "pinned"
    result = CliRunner().invoke(
        app,
        [
            "train-policy",
            "--demos",
            str(tiny_demos),
            "--out",
            str(out),
            "--preset",
            "micro",
            "--steps",
            "3",
            "--threads",
            "1",
            "--base-lm",
            str(micro_run.out / "base_lm"),
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    preset = json.loads((out / "vla_steer_tiny_vla.json").read_text())["provenance"]["preset"]
    assert preset["steps"] == 3 and preset["threads"] == 1 and preset["name"] == "micro"
    assert json.loads((out / "vla_steer_tiny_vla.json").read_text())["provenance"]["threads"] == 1
    assert "1 threads" in result.output
