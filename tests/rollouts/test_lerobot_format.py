"""LeRobotDataset v3 in and out: every written frame decodes as it went in (lossless), or within
the codec's loss (AV1); episode ranges and key overrides; HDF5 <-> v3 round trips; activations of
the v3 copy of collected demos equal the HDF5's, each row keyed to its source frame."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

from rollouts.collect import CollectJob, collect
from rollouts.convert import convert
from rollouts.datasets import demo_files, open_demos, source_format
from rollouts.demo_schema import EpisodeRecord
from rollouts.lerobot_format import parse_source, with_keys, write_lerobot
from vla_steer.errors import DatasetError

CHECKPOINT = Path(__file__).resolve().parents[2] / "interp" / "models" / "checkpoints" / "tiny-vla-default"


def smooth_frames(rng: np.random.Generator, steps: int, size: int) -> np.ndarray:
    """Frames a video codec meets in practice: smooth gradients that move, plus a little noise."""
    y, x = np.mgrid[0:size, 0:size] / size
    frames = []
    for t in range(steps):
        base = np.stack([x + 0.05 * t, y, (x + y) / 2], axis=-1) % 1.0
        frames.append(np.clip(base * 255 + rng.normal(0, 2, base.shape), 0, 255).astype(np.uint8))
    return np.stack(frames)


def record(seed: int, steps: int, size: int = 32, noise: bool = True) -> EpisodeRecord:
    rng = np.random.default_rng(seed)
    image = (lambda: rng.integers(0, 256, (steps, size, size, 3), dtype=np.uint8)) if noise else None
    agent = image() if noise else smooth_frames(rng, steps, size)
    wrist = image() if noise else smooth_frames(rng, steps, size)[:, ::-1]
    states = rng.random((steps, 12))
    obs = {
        "agentview_rgb": agent,
        "eye_in_hand_rgb": np.ascontiguousarray(wrist),
        "ee_pos": rng.random((steps, 3)),
        "ee_ori": rng.random((steps, 3)),
        "ee_states": rng.random((steps, 6)),
        "gripper_states": rng.random((steps, 2)),
        "joint_states": rng.random((steps, 7)),
    }
    dones = np.zeros(steps, np.uint8)
    dones[-1] = 1
    return EpisodeRecord(
        "task_a" if seed % 2 else "task_b",
        "",
        f"instruction {seed % 2}",
        seed,
        bool(seed % 2),
        rng.random((steps, 7)),
        states,
        rng.random((steps, 9)),
        rng.random(steps),
        dones,
        states[0],
        "<mujoco/>",
        obs,
        rng.random(steps) < 0.3,
    )


def write(root: Path, records: list[EpisodeRecord], codec: str = "lossless") -> Path:
    return write_lerobot(
        root, iter(records), fps=20, env_args={"type": 1}, problem_info={"language_instruction": "x"}, codec=codec
    )


@pytest.fixture(scope="module")
def records() -> list[EpisodeRecord]:
    return [record(seed, steps) for seed, steps in ((0, 5), (1, 7), (2, 4))]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, records) -> Path:
    return write(tmp_path_factory.mktemp("v3") / "ds", records)


def test_lossless_videos_decode_every_frame_exactly(dataset, records):
    with open_demos(dataset) as demos:
        assert demos.demo_names == ["episode_0", "episode_1", "episode_2"]
        for episode, rec in zip(demos, records, strict=True):
            np.testing.assert_array_equal(episode.images("agentview_rgb"), rec.obs["agentview_rgb"])
            np.testing.assert_array_equal(episode.images("eye_in_hand_rgb"), rec.obs["eye_in_hand_rgb"])
            np.testing.assert_array_equal(episode.images(frames=slice(1, 3)), rec.obs["agentview_rgb"][1:3])
            np.testing.assert_array_equal(episode.obs("agentview_rgb"), rec.obs["agentview_rgb"][:, ::-1, ::-1])
            for name in ("actions", "states", "robot_states", "perturbed"):
                np.testing.assert_array_equal(getattr(episode, name), getattr(rec, name))
            assert (episode.instruction, episode.task, episode.seed) == (rec.instruction, rec.task, rec.seed)
            obs = episode.observations(slice(0, None, 2))
            np.testing.assert_array_equal(obs[1]["agentview_image"], rec.obs["agentview_rgb"][2])
            np.testing.assert_array_equal(obs[1]["robot_states"], rec.robot_states[2])


def test_the_files_follow_lerobots_v3_layout(dataset, records):
    info = json.loads((dataset / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 16, 2)
    frames = pq.read_table(dataset / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert frames["episode_index"] == [0] * 5 + [1] * 7 + [2] * 4
    assert frames["index"] == list(range(16))
    episodes = pq.read_table(dataset / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    assert episodes["dataset_from_index"] == [0, 5, 12] and episodes["length"] == [5, 7, 4]
    assert episodes["videos/observation.images.agentview/from_timestamp"] == [0.0, 0.25, 0.6]
    tasks = pq.read_table(dataset / "meta" / "tasks.parquet").to_pydict()
    assert dict(zip(tasks["task"], tasks["task_index"])) == {"instruction 0": 0, "instruction 1": 1}
    stats = json.loads((dataset / "meta" / "stats.json").read_text())
    all_actions = np.concatenate([r.actions for r in records])
    np.testing.assert_allclose(stats["action"]["mean"], all_actions.mean(0))


def test_av1_decodes_within_the_codecs_loss(tmp_path):
    rec = record(5, 6, size=64, noise=False)
    with open_demos(write(tmp_path / "av1", [rec], codec="av1")) as demos:
        decoded = demos.demo(0).images().astype(int)
    error = np.abs(decoded - rec.obs["agentview_rgb"].astype(int))
    assert decoded.shape == rec.obs["agentview_rgb"].shape
    assert error.mean() < 4.0  # SVT-AV1 crf 30 on 64 px gradients; lossless settings give 0


def test_an_episode_range_and_key_overrides(dataset, records):
    source = f"{dataset}:1-2"
    assert demo_files(source) == [Path(source)] and source_format(source) == "lerobot-v3"
    with open_demos(source) as demos:
        assert demos.demo_names == ["episode_1", "episode_2"]
        np.testing.assert_array_equal(demos.demo("episode_2").actions, records[2].actions)
    swapped = with_keys(
        f"{dataset}:1", {"camera": "observation.images.eye_in_hand", "state": "observation.libero.ee_pos"}
    )
    with open_demos(swapped) as demos:
        (episode,) = demos
        np.testing.assert_array_equal(episode.images(), records[1].obs["eye_in_hand_rgb"])
        np.testing.assert_array_equal(episode.robot_states, records[1].obs["ee_pos"])
    assert parse_source(swapped).keys["camera"] == "observation.images.eye_in_hand"


@pytest.mark.parametrize(
    ("suffix", "message"),
    [
        (":5-9", "do not exist"),
        (":2-1", "FIRST <= LAST"),
        ("#camera=nope", "no camera feature"),
        ("#lens=x", "unknown key"),
    ],
)
def test_bad_sources_name_the_problem(dataset, suffix, message):
    with pytest.raises(DatasetError, match=message):
        open_demos(f"{dataset}{suffix}")


def test_hdf5_to_v3_and_back_gives_the_same_arrays(tmp_path, dataset, records):
    back = convert(dataset, tmp_path / "back.hdf5")
    again = convert(back, tmp_path / "again")
    with h5py.File(back, "r") as f:
        for i, rec in enumerate(records):
            demo = f[f"data/demo_{i}"]
            np.testing.assert_array_equal(demo["actions"][()], rec.actions)
            np.testing.assert_array_equal(demo["states"][()], rec.states)
            np.testing.assert_array_equal(demo["obs/agentview_rgb"][()][:, ::-1, ::-1], rec.obs["agentview_rgb"])
            np.testing.assert_array_equal(demo["obs/joint_states"][()], rec.obs["joint_states"])
            assert demo.attrs["vla_steer_seed"] == rec.seed
    with open_demos(again) as demos:
        for episode, rec in zip(demos, records, strict=True):
            np.testing.assert_array_equal(episode.images("eye_in_hand_rgb"), rec.obs["eye_in_hand_rgb"])
            np.testing.assert_array_equal(episode.init_state, rec.init_state)


def test_segmentation_names_a_foreign_datasets_state_columns(tmp_path, records):
    """No scene XML and no simulator state: the state feature's names name the dimension."""
    from steering.contrastive import load_demo_states, segment

    root = write(tmp_path / "foreign", records)
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    del info["features"]["observation.environment_state"]
    info_path.write_text(json.dumps(info))
    (root / "meta" / "vla_steer.json").unlink()
    a, b = load_demo_states([f"{root}:0"]), load_demo_states([f"{root}:1"])
    assert a[0].model_file is None
    manifest = segment(a, b)
    delta = (records[0].robot_states[-1] - records[0].robot_states[0]) - (
        records[1].robot_states[-1] - records[1].robot_states[0]
    )
    assert manifest["dim"] == int(np.argmax(np.abs(delta)))
    assert (
        manifest["dim_name"]
        == ["gripper_qpos_0", "gripper_qpos_1", "eef_x", "eef_y", "eef_z", "eef_qx", "eef_qy", "eef_qz", "eef_qw"][
            manifest["dim"]
        ]
    )


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> tuple[Path, Path]:
    """Expert demos of the embedded scene as HDF5, and their v3 copy made by convert."""
    root = tmp_path_factory.mktemp("collected")
    job = CollectJob("stove_on", "", 2, 0, root / "stove_on.hdf5", image_size=64)
    hdf5 = collect(job)
    return hdf5, convert(hdf5, root / "stove_on_v3")


def test_activations_of_the_v3_copy_equal_the_hdf5s_and_name_their_frames(tmp_path, collected):
    from interp.activations import ActivationStore, collect_activations, demo_frames
    from interp.adapters.inspect import load_adapter

    adapter = load_adapter(CHECKPOINT)
    rows = {}
    for name, source in zip(("hdf5", "v3"), collected, strict=True):
        out = tmp_path / f"{name}.h5"
        frames = demo_frames(source, stride=7)
        collect_activations(adapter, frames, 1, "instruction", out, dtype="float32", sources=demo_files(source))
        with ActivationStore(out) as store:
            rows[name] = store.read(0, store.n_rows)
            last = store.n_rows - 1
            refs = store.frame_ref(0), store.frame_ref(last)
            step, episode = int(store.index("step")[last]), int(store.index("source_episode")[last])
        if name == "hdf5":
            assert refs[0] == {"source": str(source), "format": "libero-hdf5", "demo": "demo_0", "step": 0}
            assert refs[1]["demo"] == f"demo_{episode}" and refs[1]["step"] == step
        else:
            assert refs[0] == {"source": str(source), "format": "lerobot-v3", "episode_index": 0, "frame_index": 0}
            assert (refs[1]["episode_index"], refs[1]["frame_index"]) == (episode, step)
    assert rows["hdf5"].shape == rows["v3"].shape and len(rows["hdf5"]) > 0
    np.testing.assert_array_equal(rows["hdf5"], rows["v3"])  # lossless videos: the same inputs


def test_a_store_without_source_columns_still_loads(tmp_path):
    from interp.activations import ActivationStore, ActivationWriter, StoreSpec

    path = tmp_path / "old.h5"
    with ActivationWriter(path, StoreSpec(4, "float32"), overwrite=True) as writer:
        writer.append(
            np.ones((3, 4)), episode=0, step=np.arange(3), source=writer.source_id("a.hdf5"), source_episode=2
        )
    with ActivationStore(path) as store:
        assert store.frame_ref(1) == {"source": "a.hdf5", "format": "libero-hdf5", "demo": "demo_2", "step": 1}
    with h5py.File(path, "r+") as f:  # as written before the source columns existed
        del f["index/source"], f["index/source_episode"], f.attrs["sources"]
    with ActivationStore(path) as store:
        assert store.n_rows == 3 and not store.has_frame_refs and store.frame_ref(1) is None
        np.testing.assert_array_equal(store.index("step"), [0, 1, 2])
    with ActivationWriter(path, StoreSpec(4, "float32")) as writer:  # resuming adds them, -1 for old rows
        writer.append(np.ones((1, 4)), episode=1, step=0)
    with ActivationStore(path) as store:
        np.testing.assert_array_equal(store.index("source"), [-1, -1, -1, -1])
