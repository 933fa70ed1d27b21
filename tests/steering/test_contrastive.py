"""Contrastive segmentation: the separating dim, its joint name, progress bands, fallbacks, errors."""

import json
import subprocess
import sys

import h5py
import mujoco
import numpy as np
import pytest

from rollouts.collect import CollectJob, collect
from rollouts.env import scene_path
from steering.contrastive import (
    DemoStates,
    SegmentationError,
    SegmentConfig,
    joints_in_qpos_order,
    progress_band,
    segment,
    segment_files,
)


@pytest.fixture(scope="module")
def scene_demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("contrast")
    files = {}
    for task in ("open_drawer", "close_drawer", "stove_on", "stove_off"):
        files[task] = collect(CollectJob(task, "", 3, 50, root / f"{task}.hdf5", image_size=16))
    return files


def test_qpos_order_from_xml_text_matches_mujoco():
    xml = scene_path().read_text()
    model = mujoco.MjModel.from_xml_path(str(scene_path()))
    parsed = joints_in_qpos_order(xml)
    assert [name for name, _ in parsed] == [model.joint(j).name for j in range(model.njnt)]
    widths = {"free": 7, "slide": 1, "hinge": 1}
    addresses = np.cumsum([0] + [widths[t] for _, t in parsed])[:-1]
    np.testing.assert_array_equal(addresses, model.jnt_qposadr)


@pytest.mark.parametrize(
    "a, b, joint", [("open_drawer", "close_drawer", "top_drawer_slide"), ("stove_on", "stove_off", "stove_knob_hinge")]
)
def test_finds_the_articulated_joint_in_our_scene(scene_demos, tmp_path, a, b, joint):
    manifest = segment_files([scene_demos[a]], [scene_demos[b]], tmp_path / "m.json")
    model = mujoco.MjModel.from_xml_path(str(scene_path()))
    expected_column = 1 + model.jnt_qposadr[model.joint(joint).id]  # +1 for the time column
    assert manifest["dim"] == expected_column and manifest["dim_name"].startswith(joint)
    assert np.sign(manifest["mean_delta_a"]) != np.sign(manifest["mean_delta_b"])
    on_disk = json.loads((tmp_path / "m.json").read_text())
    assert len(on_disk["segments"]) == 6 and (tmp_path / "m.png").exists()
    for seg in on_disk["segments"]:
        axis = np.array(seg["axis"])
        assert seg["rule"] == "progress_band" and 0 <= seg["start"] < seg["end"] < len(axis)
        assert abs(axis[seg["end"]] - axis[0]) >= 0.9 * abs(axis[-1] - axis[0]) or seg["end"] == len(axis) - 1


def _libero_like_file(path, axes: list[np.ndarray], width: int = 12, dim: int = 5, instruction="task"):
    """A LIBERO-schema file with no model XML, whose dim `dim` follows the given trajectories."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": instruction})
        data.attrs["env_args"] = "{}"
        for i, axis in enumerate(axes):
            states = rng.normal(0, 1e-4, size=(len(axis), width))
            states[:, dim] = axis
            demo = data.create_group(f"demo_{i}")
            demo["actions"] = np.zeros((len(axis), 7))
            demo["states"] = states
    return path


def test_known_dim_and_band_on_a_hand_built_libero_file(tmp_path):
    ramp_up = np.concatenate([np.zeros(10), np.linspace(0, 1.0, 21), np.ones(9)])  # moves in steps 10..30
    a = _libero_like_file(tmp_path / "a.hdf5", [ramp_up, ramp_up * 0.9])
    b = _libero_like_file(tmp_path / "b.hdf5", [-ramp_up, -ramp_up * 1.1])
    manifest = segment_files([a], [b], tmp_path / "m.json", config=SegmentConfig(buffer=2), figure=False)
    assert manifest["dim"] == 5
    seg = manifest["segments"][0]
    # 5 % of the move is first passed at step 11 (0.05 of 20 increments) and 95 % at step 29.
    assert (seg["start"], seg["end"]) == (11 - 2, 29 + 2)


def test_velocity_fallback_when_the_terminal_displacement_is_negligible():
    there_and_back = np.concatenate([np.zeros(20), np.linspace(0, 0.5, 6), np.linspace(0.5, 0, 6), np.zeros(20)])
    start, end, rule = progress_band(there_and_back, SegmentConfig(fallback_window=11, buffer=0))
    assert rule == "max_velocity" and (start, end) == (20, 31)  # the whole excursion, nothing else


def test_no_separating_dim_shows_the_candidates():
    same = [DemoStates("x", "f", f"demo_{i}", "i", np.linspace(0, 1, 20)[:, None] * np.ones((1, 4))) for i in range(2)]
    with pytest.raises(SegmentationError, match="top candidates") as err:
        segment(same, same, SegmentConfig(all_dims=True))
    assert "mean A +1.0000" in str(err.value)


def test_mismatched_state_widths_are_refused():
    a = [DemoStates("a", "fa", "demo_0", "i", np.zeros((5, 10)))]
    b = [DemoStates("b", "fb", "demo_0", "i", np.zeros((5, 12)))]
    with pytest.raises(SegmentationError, match="state widths differ"):
        segment(a, b)


def test_segment_cli_with_task_filters_and_errors(scene_demos, tmp_path):
    cli = [sys.executable, "-m", "steering.cli", "segment"]
    ok = subprocess.run(
        [
            *cli,
            "--a",
            str(scene_demos["stove_on"]),
            "--b",
            str(scene_demos["stove_off"]),
            "--a-task",
            "stove_on",
            "--out",
            str(tmp_path / "s.json"),
        ],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0 and "stove_knob_hinge" in ok.stdout
    bad = subprocess.run(
        [
            *cli,
            "--a",
            str(scene_demos["stove_on"]),
            "--b",
            str(scene_demos["stove_off"]),
            "--a-task",
            "open_drawer",
            "--out",
            str(tmp_path / "t.json"),
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "no demo of task 'open_drawer'" in bad.stderr
    assert not (tmp_path / "t.json").exists()
