"""Under the lerobot 0.6.1 profile: lerobot's own LeRobotDataset loads what `vla-steer collect
--format lerobot` writes (counts, tasks, frames equal to the HDF5 of the same seeds), and this
toolkit's reader reads a dataset that lerobot itself wrote (its default AV1 videos)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from interp.adapters import lerobot_compat
from rollouts.datasets import open_demos

pytest.importorskip("lerobot", reason="the lerobot profile (make test-profile-lerobot-0.6.1)")
lerobot_compat.install()

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

CLI = [sys.executable, "-m", "steering.cli"]


def collect(out: Path, fmt: str) -> Path:
    args = ["collect", "--task", "stove_on", "--episodes", "2", "--seed", "3", "--image-size", "32", "--quiet"]
    proc = subprocess.run(
        [*CLI, *args, "--format", fmt, "--out", str(out)], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def both(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("collect")
    return collect(root / "stove_on.hdf5", "hdf5"), collect(root / "stove_on_v3", "lerobot")


def test_lerobots_class_loads_what_collect_writes(both):
    hdf5, v3 = both
    dataset = LeRobotDataset("local/stove_on", root=v3, video_backend="pyav")
    with open_demos(hdf5) as demos:
        lengths = [len(d) for d in demos]
        first, second = demos.demo(0), demos.demo(1)
        assert dataset.num_episodes == 2 and dataset.num_frames == sum(lengths)
        assert list(dataset.meta.tasks.index) == [demos.instruction]
        frame = dataset[lengths[0] + 3]  # episode 1, frame 3
        assert int(frame["episode_index"]) == 1 and int(frame["frame_index"]) == 3
        assert frame["task"] == second.instruction
        image = (frame["observation.images.agentview"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        np.testing.assert_array_equal(image, second.images("agentview_rgb")[3])  # lossless H.264
        wrist = (frame["observation.images.eye_in_hand"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        np.testing.assert_array_equal(wrist, second.images("eye_in_hand_rgb")[3])
        np.testing.assert_allclose(frame["observation.state"].numpy(), second.robot_states[3], rtol=1e-6)
        np.testing.assert_allclose(frame["action"].numpy(), second.actions[3], rtol=1e-6)
        np.testing.assert_allclose(dataset[0]["observation.environment_state"].numpy(), first.states[0], rtol=1e-6)


def test_the_reader_reads_a_dataset_lerobot_wrote(tmp_path):
    rng = np.random.default_rng(0)
    features = {
        "observation.images.front": {"dtype": "video", "shape": (64, 64, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "grip"]},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
    }
    made = LeRobotDataset.create("local/made", fps=10, features=features, root=tmp_path / "made")
    y, x = np.mgrid[0:64, 0:64] / 64
    written = []
    for episode in range(2):
        for t in range(4):
            image = (np.stack([(x + 0.1 * t) % 1, y, x * y], -1) * 255).astype(np.uint8)
            frame = {"observation.images.front": image, "task": f"task {episode}"}
            frame |= {"observation.state": rng.random(4).astype(np.float32), "action": rng.random(7).astype(np.float32)}
            made.add_frame(frame)
            written.append(frame)
        made.save_episode()
    made.finalize()
    with open_demos(f"{tmp_path / 'made'}:1") as demos:
        (episode,) = demos
        assert episode.instruction == "task 1" and episode.state_names == ["x", "y", "z", "grip"]
        np.testing.assert_array_equal(episode.robot_states, np.stack([f["observation.state"] for f in written[4:]]))
        decoded = episode.images().astype(int)
        error = np.abs(decoded - np.stack([f["observation.images.front"] for f in written[4:]]).astype(int))
        assert decoded.shape == (4, 64, 64, 3) and error.mean() < 4.0  # lerobot's default AV1 (crf 30)
