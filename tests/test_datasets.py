"""LIBERO-format HDF5 read/write: files checked with plain h5py and PIL, not only our own reader."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image

from rollouts.datasets import (
    LIBERO_IMAGE_KEYS,
    LIBERO_OBS_KEYS,
    EpisodeRecord,
    demo_files,
    open_demos,
    render_demo_gif,
    validate_demos,
    write_demos,
)
from rollouts.demo_schema import (
    LIBERO_DATA_ATTRS,
    LIBERO_DEMO_ATTRS,
    LIBERO_DEMO_KEYS,
    VLA_STEER_DATA_ATTRS,
    VLA_STEER_DEMO_ATTRS,
)
from vla_steer.errors import DatasetError

H = W = 16
STATE_DIM = 1 + 9 + 8  # time + nq + nv of a small scene
PROBLEM_INFO = {"language_instruction": "open the drawer", "problem_name": "tabletop"}
ENV_ARGS = {"env_name": "Tabletop", "control_freq": 20}
ROBOSUITE_XML = '<mujoco model="base"><compiler angle="radian" meshdir="robosuite/models/assets/"/></mujoco>'
LOW_DIM_OBS = {"ee_pos": 3, "ee_ori": 3, "ee_states": 6, "gripper_states": 2, "joint_states": 7}


def make_episode(steps: int, seed: int, style: str = "quickly") -> EpisodeRecord:
    rng = np.random.default_rng(seed)
    obs = {cam: rng.integers(0, 256, (steps, H, W, 3), dtype=np.uint8) for cam in LIBERO_IMAGE_KEYS}
    obs |= {key: rng.normal(size=(steps, width)) for key, width in LOW_DIM_OBS.items()}
    states = rng.normal(size=(steps, STATE_DIM))
    return EpisodeRecord(
        task="open_drawer",
        style=style,
        instruction=f"open the drawer {style}".strip(),
        seed=seed,
        success=bool(seed % 2),
        actions=rng.uniform(-1, 1, (steps, 7)),
        states=states,
        robot_states=rng.normal(size=(steps, 9)),
        rewards=np.zeros(steps),
        dones=np.arange(steps) == steps - 1,
        init_state=states[0].copy(),
        model_file="<mujoco model='tabletop'/>",
        obs=obs,
    )


def write(path: Path, episodes, **kw) -> Path:
    return write_demos(path, episodes, env_args=ENV_ARGS, problem_info=PROBLEM_INFO, **kw)


@pytest.fixture()
def episodes() -> list[EpisodeRecord]:
    return [make_episode(5, 0), make_episode(8, 1, "quickly,high"), make_episode(3, 2, "")]


@pytest.fixture()
def demo_path(tmp_path: Path, episodes: list[EpisodeRecord]) -> Path:
    return write(tmp_path / "demos.hdf5", episodes)


def write_libero_like(path: Path, n_demos: int = 11, state_dim: int = 77, **overrides) -> Path:
    """A file shaped like a real LIBERO-90 one, written with plain h5py: no vla_steer_* attrs."""
    rng = np.random.default_rng(7)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = overrides.get(
            "problem_info",
            json.dumps(
                {
                    "problem_name": "libero_kitchen_tabletop_manipulation",
                    "domain_name": "robosuite",
                    "language_instruction": "open the top drawer",
                }
            ),
        )
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Kitchen_Tabletop_Manipulation"})
        data.attrs["bddl_file_content"] = "(define (problem LIBERO_Kitchen_Tabletop_Manipulation))"
        for i in range(n_demos):
            steps = 4 + i
            demo = data.create_group(f"demo_{i}")
            demo.create_dataset("actions", data=rng.uniform(-1, 1, (steps, 7)))
            demo.create_dataset("states", data=rng.normal(size=(steps, state_dim)))
            demo.create_dataset("robot_states", data=rng.normal(size=(steps, 9)))
            demo.create_dataset("rewards", data=np.zeros(steps, np.uint8))
            demo.create_dataset("dones", data=np.zeros(steps, np.uint8))
            demo.attrs["num_samples"] = steps
            demo.attrs["model_file"] = ROBOSUITE_XML
            demo.attrs["init_state"] = rng.normal(size=state_dim)
            obs = demo.create_group("obs")
            for cam in LIBERO_IMAGE_KEYS:
                obs.create_dataset(cam, data=rng.integers(0, 256, (steps, 8, 8, 3), dtype=np.uint8))
            for key, width in LOW_DIM_OBS.items():
                obs.create_dataset(key, data=rng.normal(size=(steps, width)))
        data.attrs["num_demos"] = n_demos
        data.attrs["total"] = sum(4 + i for i in range(n_demos))
    return path


# --- round trip ------------------------------------------------------------------------------
def test_written_file_has_libero_schema_exactly(demo_path: Path, episodes: list[EpisodeRecord]) -> None:
    with h5py.File(demo_path, "r") as f:
        data = f["data"]
        assert set(data.attrs) == set(LIBERO_DATA_ATTRS) | set(VLA_STEER_DATA_ATTRS)
        assert json.loads(data.attrs["problem_info"]) == PROBLEM_INFO
        assert json.loads(data.attrs["env_args"]) == ENV_ARGS
        assert data.attrs["num_demos"] == 3 and data.attrs["total"] == 5 + 8 + 3
        assert json.loads(data.attrs["vla_steer_provenance"])["seeds"] == [0, 1, 2]
        assert sorted(data) == ["demo_0", "demo_1", "demo_2"]
        for i, rec in enumerate(episodes):
            demo = data[f"demo_{i}"]
            assert set(demo) == set(LIBERO_DEMO_KEYS)
            assert set(demo["obs"]) == set(LIBERO_OBS_KEYS)
            assert set(demo.attrs) == set(LIBERO_DEMO_ATTRS) | set(VLA_STEER_DEMO_ATTRS.values())
            assert demo.attrs["num_samples"] == len(rec.actions)
            assert demo.attrs["model_file"] == rec.model_file
            np.testing.assert_array_equal(demo.attrs["init_state"], rec.init_state)
            np.testing.assert_array_equal(demo["actions"][()], rec.actions)
            np.testing.assert_array_equal(demo["dones"][()], rec.dones.astype(np.uint8))
            assert demo.attrs["vla_steer_style"] == rec.style and demo.attrs["vla_steer_seed"] == rec.seed
            for cam in LIBERO_IMAGE_KEYS:
                stored = demo["obs"][cam]
                # LIBERO's convention: robosuite's raw render, the upright image turned 180 degrees.
                np.testing.assert_array_equal(stored[()], rec.obs[cam][:, ::-1, ::-1])
                assert stored.chunks == (1, H, W, 3) and stored.compression == "lzf"


def test_reader_round_trip(demo_path: Path, episodes: list[EpisodeRecord]) -> None:
    with open_demos(demo_path) as f:
        assert len(f) == 3 and f.instruction == "open the drawer"
        assert f.problem_info == PROBLEM_INFO and f.env_args == ENV_ARGS
        for demo, rec in zip(f, episodes, strict=True):
            assert (demo.task, demo.style, demo.seed, demo.success) == (rec.task, rec.style, rec.seed, rec.success)
            assert demo.instruction == rec.instruction and demo.model_file == rec.model_file
            assert len(demo) == demo.num_samples == len(rec.actions)
            for key in ("actions", "states", "robot_states", "rewards"):
                np.testing.assert_array_equal(getattr(demo, key), getattr(rec, key))
            np.testing.assert_array_equal(demo.init_state, rec.init_state)
            assert demo.obs_keys == sorted(LIBERO_OBS_KEYS)
            np.testing.assert_array_equal(demo.obs("ee_pos"), rec.obs["ee_pos"])
            for cam in LIBERO_IMAGE_KEYS:
                np.testing.assert_array_equal(demo.images(cam), rec.obs[cam])
                np.testing.assert_array_equal(demo.images(cam, upright=False), rec.obs[cam][:, ::-1, ::-1])
            np.testing.assert_array_equal(demo.images(frames=slice(1, 3)), rec.obs["agentview_rgb"][1:3])
        assert f.demo("data/demo_1").name == f.demo(-2).name == "demo_1"
    assert validate_demos(demo_path) == ["demo_0", "demo_1", "demo_2"]


def test_streams_from_generator_and_reports_progress(tmp_path: Path) -> None:
    calls: list[int] = []
    written: list[int] = []

    def gen() -> Iterator[EpisodeRecord]:
        for i in range(3):
            # The previous demo is already reported before the next episode is produced.
            assert len(calls) == i
            written.append(i)
            yield make_episode(2 + i, i)

    write(tmp_path / "g.hdf5", gen(), progress=lambda: calls.append(1))
    assert len(calls) == 3 and written == [0, 1, 2]


def test_observations_are_the_envs_for_the_stored_steps(demo_path: Path, episodes: list[EpisodeRecord]) -> None:
    """Every reader of demonstration steps gets what the env hands a policy, computed here from the record."""
    rec = episodes[1]
    with open_demos(demo_path) as f:
        steps = f.demo(1).observations(slice(1, None, 3))
    assert len(steps) == len(range(1, len(rec.actions), 3))
    for obs, t in zip(steps, range(1, len(rec.actions), 3), strict=True):
        np.testing.assert_array_equal(obs["agentview_image"], rec.obs["agentview_rgb"][t])
        np.testing.assert_array_equal(obs["robot0_eye_in_hand_image"], rec.obs["eye_in_hand_rgb"][t])
        np.testing.assert_array_equal(obs["robot_states"], rec.robot_states[t])
        np.testing.assert_array_equal(obs["robot0_gripper_qpos"], rec.robot_states[t][:2])
        np.testing.assert_array_equal(obs["robot0_eef_pos"], rec.robot_states[t][2:5])
        np.testing.assert_array_equal(obs["robot0_eef_quat"], rec.robot_states[t][5:9])


def test_observations_without_a_wrist_camera(tmp_path: Path) -> None:
    path = write_libero_like(tmp_path / "libero.hdf5", n_demos=1)
    with h5py.File(path, "a") as f:
        del f["data/demo_0/obs/eye_in_hand_rgb"]
    with open_demos(path) as f:
        (obs,) = f.demo(0).observations(slice(0, 1))
    assert "robot0_eye_in_hand_image" not in obs and obs["agentview_image"].shape == (8, 8, 3)


def test_demo_files_lists_a_file_or_a_directorys_files(tmp_path: Path, demo_path: Path) -> None:
    assert demo_files(demo_path) == [demo_path]
    (tmp_path / "b.h5").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("")
    assert demo_files(tmp_path) == [tmp_path / "b.h5", demo_path]
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="empty: directory holds no .hdf5/.h5"):
        demo_files(tmp_path / "empty")
    with pytest.raises(DatasetError, match="nowhere: not found"):
        demo_files(tmp_path / "nowhere")


def test_reads_libero90_like_file(tmp_path: Path) -> None:
    path = write_libero_like(tmp_path / "KITCHEN_SCENE3_open_the_top_drawer_demo.hdf5")
    with open_demos(path) as f:
        # Numeric, not lexicographic, order.
        assert f.demo_names == [f"demo_{i}" for i in range(11)]
        assert f.instruction == "open the top drawer" and f.env_args["type"] == 1
        demo = f.demo(10)
        assert demo.name == "demo_10" and demo.states.shape == (14, 77) and demo.init_state.shape == (77,)
        assert (demo.task, demo.style, demo.seed, demo.success) == (None, None, None, None)
        assert demo.instruction == "open the top drawer"
        assert "robosuite" in demo.model_file
        assert demo.images("eye_in_hand_rgb").shape == (14, 8, 8, 3)
    assert len(validate_demos(path)) == 11


# --- bad input -------------------------------------------------------------------------------
def assert_error(match: list[str], fn, *args) -> str:
    with pytest.raises(DatasetError) as info:
        fn(*args)
    for part in match:
        assert part in str(info.value), (part, str(info.value))
    return str(info.value)


def test_missing_and_non_hdf5_files(tmp_path: Path) -> None:
    assert_error(["nope.hdf5", "does not exist"], open_demos, tmp_path / "nope.hdf5")
    text = tmp_path / "notes.hdf5"
    text.write_text("not hdf5")
    assert_error(["notes.hdf5", "not an HDF5"], open_demos, text)


def test_missing_data_group(tmp_path: Path) -> None:
    path = tmp_path / "empty.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("mask")
    assert_error(["empty.hdf5", "'data'"], open_demos, path)


@pytest.mark.parametrize("problem_info", [None, "{not json", json.dumps({"problem_name": "x"}), "[1, 2]"])
def test_missing_or_invalid_problem_info(tmp_path: Path, problem_info: str | None) -> None:
    path = tmp_path / "pi.hdf5"
    write_libero_like(path, n_demos=1, problem_info=problem_info or "")
    if problem_info is None:
        with h5py.File(path, "a") as f:
            del f["data"].attrs["problem_info"]
    assert_error(["pi.hdf5", "'problem_info'"], open_demos, path)


@pytest.mark.parametrize("key", ["actions", "states"])
def test_demo_missing_required_dataset(tmp_path: Path, key: str) -> None:
    path = write_libero_like(tmp_path / "req.hdf5", n_demos=4)
    with h5py.File(path, "a") as f:
        del f[f"data/demo_3/{key}"]
    assert_error(["req.hdf5", "data/demo_3", f"'{key}'"], open_demos, path)


@pytest.mark.parametrize("key", ["states", "robot_states", "rewards", "dones", "obs/agentview_rgb", "obs/ee_pos"])
def test_per_step_length_mismatch(tmp_path: Path, key: str) -> None:
    path = write_libero_like(tmp_path / "len.hdf5", n_demos=3)
    with h5py.File(path, "a") as f:
        arr = f[f"data/demo_2/{key}"][()]
        del f[f"data/demo_2/{key}"]
        f[f"data/demo_2/{key}"] = arr[:-1]
    with open_demos(path) as dfile:
        dfile.demo(0)  # other demos stay readable
        assert_error(["len.hdf5", "data/demo_2", f"'{key}'", "(the length of 'actions')"], dfile.demo, "demo_2")
    assert_error(["len.hdf5", "data/demo_2", f"'{key}'"], validate_demos, path)


def test_unknown_demo_and_obs_key(tmp_path: Path) -> None:
    path = write_libero_like(tmp_path / "names.hdf5", n_demos=20)
    with open_demos(path) as f:
        msg = assert_error(["names.hdf5", "data/demo_99", "demo_0", "demo_19", "(20 in all)"], f.demo, "demo_99")
        assert "demo_10" not in msg  # abbreviated
        assert_error(["names.hdf5", "demo index 20"], f.demo, 20)
        demo = f.demo(0)
        assert_error(
            ["names.hdf5", "data/demo_0", "'obs/wrist_rgb'", "agentview_rgb", "joint_states"], demo.obs, "wrist_rgb"
        )
        assert_error(["'obs/wrist_rgb'"], demo.images, "wrist_rgb")
        assert_error(["'obs/ee_pos'", "uint8"], demo.images, "ee_pos")
    with h5py.File(path, "a") as h:
        del h["data/demo_0/robot_states"]
    with open_demos(path) as f:
        assert_error(["names.hdf5", "data/demo_0", "'robot_states'", "actions"], lambda: f.demo(0).robot_states)


def bad(field: str, value) -> EpisodeRecord:
    rec = make_episode(4, 0)
    if field.startswith("obs/"):
        obs = dict(rec.obs)
        if value is None:
            del obs[field[4:]]
        else:
            obs[field[4:]] = value
        rec.obs = obs
    else:
        setattr(rec, field, value)
    return rec


@pytest.mark.parametrize(
    ("field", "value", "key"),
    [
        ("actions", np.zeros((4, 6)), "'actions'"),
        ("rewards", np.zeros(3), "'rewards'"),
        ("obs/joint_states", np.zeros((5, 7)), "'obs/joint_states'"),
        ("obs/agentview_rgb", np.zeros((4, H, W, 3), np.float32), "'obs/agentview_rgb'"),
        ("obs/eye_in_hand_rgb", np.zeros((4, H, W), np.uint8), "'obs/eye_in_hand_rgb'"),
        ("obs/ee_pos", None, "'obs'"),
        ("obs/extra_rgb", np.zeros((4, H, W, 3), np.uint8), "'obs'"),
        ("init_state", np.zeros(3), "'init_state'"),
    ],
)
def test_write_rejects_invalid_records(tmp_path: Path, field: str, value, key: str) -> None:
    path = tmp_path / "bad.hdf5"
    assert_error(["bad.hdf5", "episode 1", "data/demo_1", key], write, path, [make_episode(3, 5), bad(field, value)])
    assert list(tmp_path.iterdir()) == []


# --- atomicity -------------------------------------------------------------------------------
@pytest.mark.parametrize("exc", [RuntimeError("rollout crashed"), KeyboardInterrupt()])
def test_interrupted_write_leaves_existing_file(tmp_path: Path, exc: BaseException) -> None:
    path = write(tmp_path / "demos.hdf5", [make_episode(3, 9)])
    before = path.read_bytes()

    def crashing() -> Iterator[EpisodeRecord]:
        yield make_episode(4, 0)
        raise exc

    with pytest.raises(type(exc)):
        write(path, crashing())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.hdf5"]
    assert path.read_bytes() == before
    with open_demos(path) as f:
        assert len(f) == 1 and f.demo(0).seed == 9

    fresh = tmp_path / "fresh.hdf5"
    with pytest.raises(type(exc)):
        write(fresh, crashing())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.hdf5"]


# --- GIF -------------------------------------------------------------------------------------
def test_render_demo_gif(tmp_path: Path, demo_path: Path, episodes: list[EpisodeRecord]) -> None:
    out = render_demo_gif(demo_path, "demo_1", tmp_path / "gifs" / "demo_1.gif", fps=10, scale=3)
    with Image.open(out) as gif:
        assert gif.format == "GIF" and gif.n_frames == len(episodes[1].actions)
        assert gif.size == (3 * W, 3 * H)
        assert gif.info["duration"] == 100
        # First frame upright: top-left pixel region matches the original's top-left, not its bottom.
        first = np.asarray(gif.convert("RGB"))
    orig = episodes[1].obs["agentview_rgb"][0]
    err_upright = np.abs(first[::3, ::3].astype(int) - orig).mean()
    err_flipped = np.abs(first[::3, ::3].astype(int) - orig[::-1, ::-1]).mean()
    assert err_upright < err_flipped
    assert [p.name for p in (tmp_path / "gifs").iterdir()] == ["demo_1.gif"]
