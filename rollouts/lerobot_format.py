"""LeRobotDataset v3 directories: read them as demonstrations, and write them.

A v3 dataset (lerobot 0.6.x) is a directory::

    meta/info.json                      codebase_version "v3.0", fps, features, totals, chunk and
                                        file-size caps, data_path / video_path templates
    meta/tasks.parquet                  task (the instruction text, pandas index) -> task_index
    meta/episodes/chunk-XXX/file-XXX.parquet   one row per episode: length, tasks, the data file
                                        (data/chunk_index, data/file_index), the global frame range
                                        (dataset_from_index, dataset_to_index), and per camera its
                                        video file and [from_timestamp, to_timestamp) in it
    meta/stats.json                     per feature min / max / mean / std / count (and quantiles)
    data/chunk-XXX/file-XXX.parquet     one row per frame: the features, timestamp, frame_index,
                                        episode_index, index, task_index
    videos/{key}/chunk-XXX/file-XXX.mp4 one stream per camera, episodes one after another

As a ``--demos`` source it is named ``DIR``, ``DIR:FIRST-LAST`` (episodes FIRST to LAST, both
included) or ``DIR:N`` (one episode), optionally followed by ``#camera=KEY,wrist=KEY,state=KEY,
action=KEY`` where the dataset's feature keys differ from those found by default (the first video
or image feature whose key names an agent / front / top / main view, else the first camera; a
camera whose key names a wrist or hand; ``observation.state``; ``action``). The keys travel with
the source, so a manifest or store that records the source reopens it the same way.

Episodes read as :class:`LeRobotEpisode`, which answers like :class:`rollouts.datasets.Demo`
(lazy arrays, upright images, :meth:`~LeRobotEpisode.observations`), so every command that reads
demonstrations takes either format. Video frames are decoded with PyAV; images stored in the
parquet files (``dtype: image``) are decoded with Pillow.

:func:`write_lerobot` writes the episodes of the embedded scene so that lerobot's own
``LeRobotDataset`` loads them. Cameras are encoded losslessly by default (H.264 in RGB, qp 0: the
frames decode exactly as they went in); ``codec="av1"`` is lerobot's own default (SVT-AV1,
yuv420p, crf 30), lossy. What LIBERO's schema holds beyond lerobot's features (the MuJoCo state,
the end-effector arrays, the recovery-push mark) are extra features, and the episode metadata
(task, style, seed, success, initial state, scene XML) is kept in ``meta/vla_steer.json``, which
lerobot ignores; so HDF5 -> v3 -> HDF5 gives back the same arrays.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from rollouts.demo_schema import LIBERO_OBS_KEYS, EpisodeRecord, abbreviate, dataset_error, env_observation
from vla_steer.errors import DatasetError
from vla_steer.files import atomic_dir, json_default, toolkit_version
from vla_steer.interrupts import raise_if_interrupted

CODEBASE_VERSION = "v3.0"
INFO_PATH = "meta/info.json"
TASKS_PATH = "meta/tasks.parquet"
STATS_PATH = "meta/stats.json"
SIDECAR_PATH = "meta/vla_steer.json"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
CHUNKS_SIZE = 1000  # files per chunk folder (lerobot's default)
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
#: Columns every v3 data file carries beside the features (lerobot's DEFAULT_FEATURES).
FRAME_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")

# The feature keys this toolkit writes.
AGENT_KEY = "observation.images.agentview"
WRIST_KEY = "observation.images.eye_in_hand"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
SIM_STATE_KEY = "observation.environment_state"
REWARD_KEY = "next.reward"
DONE_KEY = "next.done"
PERTURBED_KEY = "vla_steer.perturbed"
LIBERO_OBS_PREFIX = "observation.libero."
ROBOT_STATE_NAMES = (
    "gripper_qpos_0",
    "gripper_qpos_1",
    "eef_x",
    "eef_y",
    "eef_z",
    "eef_qx",
    "eef_qy",
    "eef_qz",
    "eef_qw",
)
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
MAPPABLE_KEYS = ("camera", "wrist", "state", "action")

_RANGE = re.compile(r"(?P<root>.+):(?P<first>\d+)(?:-(?P<last>\d+))?")
_KEYS = re.compile(r"[a-z]+=[^,#=]+(?:,[a-z]+=[^,#=]+)*")
_AGENT_WORDS = ("agent", "front", "top", "main", "base", "image", "cam_high", "scene")
_WRIST_WORDS = ("wrist", "hand", "gripper")


# --- the source string ---------------------------------------------------------------------------
@dataclass(frozen=True)
class LeRobotSource:
    """A v3 dataset directory, an optional episode range (both ends included) and key overrides."""

    root: Path
    first: int | None = None
    last: int | None = None
    keys: Mapping[str, str] = field(default_factory=dict)

    def __str__(self) -> str:
        text = str(self.root)
        if self.first is not None:
            text += f":{self.first}" if self.last == self.first else f":{self.first}-{self.last}"
        if self.keys:
            text += "#" + ",".join(f"{k}={v}" for k, v in sorted(self.keys.items()))
        return text


def is_dataset_dir(path: Path) -> bool:
    return path.is_dir() and (path / INFO_PATH).is_file()


def parse_source(path: Path | str) -> LeRobotSource | None:
    """The v3 source that ``path`` names, or None when it names no v3 dataset (e.g. an HDF5 file).

    A range or key suffix on something that is not a v3 dataset directory raises DatasetError."""
    text = str(path)
    if Path(text).exists() and not is_dataset_dir(Path(text)):
        return None
    keys: dict[str, str] = {}
    head, sep, tail = text.rpartition("#")
    if sep and _KEYS.fullmatch(tail):
        keys = dict(item.split("=", 1) for item in tail.split(","))
        unknown = sorted(set(keys) - set(MAPPABLE_KEYS))
        if unknown:
            raise dataset_error(
                head, None, None, f"unknown key name(s) {unknown} after '#'; expected {list(MAPPABLE_KEYS)}"
            )
        text = head
    first = last = None
    if not Path(text).exists() and (match := _RANGE.fullmatch(text)):
        text, first = match["root"], int(match["first"])
        last = int(match["last"]) if match["last"] is not None else first
        if last < first:
            raise dataset_error(text, None, None, f"episode range {first}-{last}: expected FIRST <= LAST")
    root = Path(text)
    if is_dataset_dir(root):
        return LeRobotSource(root, first, last, keys)
    if keys or first is not None:
        raise dataset_error(
            root, None, None, f"not a LeRobotDataset v3 directory (no {INFO_PATH}); expected DIR[:FIRST-LAST]"
        )
    return None


def with_keys(source: Path | str, keys: Mapping[str, str]) -> str:
    """``source`` with feature-key overrides added (those already given in it are replaced)."""
    parsed = parse_source(source)
    if parsed is None:
        raise dataset_error(source, None, None, "feature keys apply only to a LeRobotDataset v3 directory")
    return str(LeRobotSource(parsed.root, parsed.first, parsed.last, {**parsed.keys, **keys}))


# --- small parquet helpers ---------------------------------------------------------------------
def _read_table(path: Path, columns: list[str] | None = None, filters: Any = None):
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, columns=columns, filters=filters)
    except (OSError, ValueError, KeyError) as exc:
        raise dataset_error(path, None, None, f"cannot read as parquet ({exc})") from None


def _json_object(path: Path) -> dict[str, Any]:
    """The JSON object in the metadata file ``path``; DatasetError naming it when unreadable, not
    JSON text, or another JSON value."""
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise dataset_error(path, None, None, f"cannot read as JSON ({exc})") from None
    if not isinstance(value, dict):
        raise dataset_error(path, None, None, f"holds a JSON {type(value).__name__}; expected an object")
    return value


def _column_array(table: Any, key: str) -> np.ndarray:
    """A parquet column as a numpy array: (T,) for scalars, (T, n) for fixed-size or plain lists."""
    import pyarrow as pa

    col = table.column(key).combine_chunks()
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        values = col.flatten().to_numpy(zero_copy_only=False)
        return values.reshape(len(col), -1) if len(col) else values.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False)


# --- read side -----------------------------------------------------------------------------------
class LeRobotDemos:
    """An open v3 dataset (or an episode range of it), read lazily; answers like
    :class:`rollouts.datasets.DemoFile`."""

    def __init__(self, source: LeRobotSource):
        self.source = source
        self.root = source.root
        self.path = Path(str(source))
        self.info = self._read_info()
        self.fps = float(self.info["fps"])
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.keys = self._resolve_keys(dict(source.keys))
        self.tasks = self._read_tasks()
        self.sidecar = self._read_sidecar()
        self._episodes = self._read_episodes()
        self.demo_names = [f"episode_{i}" for i in self._episodes]

    # metadata --------------------------------------------------------------------------------
    def _read_info(self) -> dict[str, Any]:
        path = self.root / INFO_PATH
        info = _json_object(path)
        version = str(info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise dataset_error(
                path, None, "codebase_version", f"is {version!r}; expected a LeRobotDataset v3 ('v3.0')"
            )
        for key in ("fps", "features"):
            if key not in info:
                raise dataset_error(path, None, key, "missing; expected LeRobotDataset v3's info.json")
        return info

    def _cameras(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft.get("dtype") in ("video", "image")]

    def _resolve_keys(self, given: dict[str, str]) -> dict[str, str | None]:
        cameras = self._cameras()
        wrist = next((k for k in cameras if any(w in k.lower() for w in _WRIST_WORDS)), None)
        others = [k for k in cameras if k != wrist]
        agent = next((k for k in others if any(w in k.lower() for w in _AGENT_WORDS)), others[0] if others else None)
        keys: dict[str, str | None] = {"camera": agent, "wrist": wrist, "state": STATE_KEY, "action": ACTION_KEY}
        keys.update(given)
        if keys["wrist"] == keys["camera"]:
            keys["wrist"] = None
        info = self.root / INFO_PATH
        for role in ("camera", "state", "action"):
            key = keys[role]
            if key is None or key not in self.features:
                kind = cameras if role == "camera" else [k for k in self.features if k not in cameras]
                raise dataset_error(
                    info,
                    "features",
                    key,
                    f"no {role} feature; name it with '#{role}=KEY' after the dataset directory "
                    f"(features: {abbreviate(sorted(kind))})",
                )
        for role in ("camera", "wrist"):
            key = keys[role]
            if key is not None and key not in cameras:
                raise dataset_error(
                    info, "features", key, f"is not a video or image feature; cameras: {abbreviate(cameras)}"
                )
        return keys

    def _read_tasks(self) -> dict[int, str]:
        path = self.root / TASKS_PATH
        if not path.is_file():
            raise dataset_error(path, None, None, "missing; expected the v3 tasks table")
        table = _read_table(path)
        names = [n for n in ("task", "__index_level_0__") if n in table.column_names]
        if "task_index" not in table.column_names or not names:
            raise dataset_error(path, None, None, f"expected columns task and task_index, got {table.column_names}")
        return dict(zip(table.column("task_index").to_pylist(), table.column(names[0]).to_pylist(), strict=True))

    def _read_sidecar(self) -> dict[str, Any]:
        path = self.root / SIDECAR_PATH
        return _json_object(path) if path.is_file() else {}

    def _read_episodes(self) -> dict[int, dict[str, Any]]:
        files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise dataset_error(
                self.root / "meta" / "episodes", None, None, "holds no parquet files; expected v3 episode metadata"
            )
        rows: dict[int, dict[str, Any]] = {}
        for file in files:
            table = _read_table(file)
            keep = [c for c in table.column_names if not c.startswith("stats/")]
            for row in table.select(keep).to_pylist():
                rows[int(row["episode_index"])] = row
        episodes = dict(sorted(rows.items()))
        if self.source.first is not None:
            wanted = range(self.source.first, self.source.last + 1)
            missing = [i for i in wanted if i not in episodes]
            if missing:
                raise dataset_error(
                    self.root,
                    None,
                    None,
                    f"episodes {missing[0]}..{missing[-1]} of the range {self.source.first}-{self.source.last} "
                    f"do not exist; the dataset holds episodes {min(episodes)}-{max(episodes)}",
                )
            episodes = {i: episodes[i] for i in wanted}
        return episodes

    def episode_meta(self, index: int) -> dict[str, Any]:
        return self._episodes[index]

    def episode_extras(self, index: int) -> dict[str, Any]:
        """This toolkit's metadata of one episode (meta/vla_steer.json), {} for other datasets."""
        for record in self.sidecar.get("episodes", []):
            if record.get("episode_index") == index:
                return record
        return {}

    @property
    def problem_info(self) -> dict[str, Any]:
        return dict(self.sidecar.get("problem_info") or {"language_instruction": self.instruction})

    @property
    def env_args(self) -> dict[str, Any]:
        return dict(self.sidecar.get("env_args") or {})

    @property
    def instruction(self) -> str:
        first = next(iter(self._episodes.values()), None)
        tasks = (first or {}).get("tasks") or list(self.tasks.values())[:1]
        return str(tasks[0]) if tasks else ""

    def _json_attr(self, name: str, required: bool) -> dict[str, Any]:
        return dict(self.sidecar.get(name.removeprefix("vla_steer_")) or {})

    def data_file(self, meta: Mapping[str, Any]) -> Path:
        template = self.info.get("data_path", DATA_PATH)
        return self.root / template.format(chunk_index=meta["data/chunk_index"], file_index=meta["data/file_index"])

    def video_file(self, meta: Mapping[str, Any], key: str) -> Path:
        template = self.info.get("video_path") or VIDEO_PATH
        where = f"videos/{key}/"
        return self.root / template.format(
            video_key=key, chunk_index=meta[where + "chunk_index"], file_index=meta[where + "file_index"]
        )

    # the DemoFile protocol --------------------------------------------------------------------
    def __repr__(self) -> str:
        return f"LeRobotDemos({str(self.path)!r}, episodes={len(self)})"

    def __len__(self) -> int:
        return len(self._episodes)

    def __enter__(self) -> LeRobotDemos:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[LeRobotEpisode]:
        return (LeRobotEpisode(self, i) for i in self._episodes)

    def close(self) -> None:
        """Nothing stays open between reads."""

    def demo(self, name_or_index: str | int) -> LeRobotEpisode:
        """An episode by name (``episode_3``) or by position in ``demo_names``."""
        if isinstance(name_or_index, str) and name_or_index in self.demo_names:
            return LeRobotEpisode(self, int(name_or_index.split("_")[1]))
        if not isinstance(name_or_index, str) and -len(self) <= int(name_or_index) < len(self):
            return LeRobotEpisode(self, list(self._episodes)[int(name_or_index)])
        raise dataset_error(
            self.path, None, None, f"no episode {name_or_index!r}; episodes: {abbreviate(self.demo_names)}"
        )

    def validate(self) -> list[str]:
        for episode in self:
            episode.validate()
        return list(self.demo_names)


class LeRobotEpisode:
    """One episode of a v3 dataset, read lazily; answers like :class:`rollouts.datasets.Demo`.

    ``robot_states`` is the state column (what a policy reads); ``states`` is the simulator state
    ``observation.environment_state`` where the dataset has it (datasets this toolkit writes: the
    MuJoCo state, named by ``model_file``), else the state column too, whose dimensions
    ``state_names`` names from the feature's ``names`` (``state[i]`` where it has none)."""

    def __init__(self, dataset: LeRobotDemos, index: int):
        self.dataset = dataset
        self.episode_index = index
        self.name = f"episode_{index}"
        self._meta = dataset.episode_meta(index)
        self._extras = dataset.episode_extras(index)
        self._columns: dict[str, np.ndarray] = {}
        self._length = int(
            self._meta.get("length") or (self._meta["dataset_to_index"] - self._meta["dataset_from_index"])
        )

    def __repr__(self) -> str:
        return f"LeRobotEpisode({self.episode_index}, T={len(self)}, dataset={str(self.dataset.root)!r})"

    def __len__(self) -> int:
        return self._length

    def _fail(self, key: str | None, expected: str) -> DatasetError:
        return dataset_error(self.dataset.path, f"episode {self.episode_index}", key, expected)

    def step_key(self, step: int) -> dict[str, int]:
        """Where frame ``step`` lives in the dataset: its episode_index and frame_index."""
        return {"episode_index": self.episode_index, "frame_index": int(step)}

    # metadata --------------------------------------------------------------------------------
    @property
    def instruction(self) -> str:
        if self._extras.get("instruction"):
            return str(self._extras["instruction"])
        tasks = self._meta.get("tasks")
        if tasks:
            return str(tasks[0])
        return self.dataset.tasks.get(int(self.column("task_index")[0]), "")

    @property
    def task(self) -> str | None:
        return self._extras.get("task")

    @property
    def style(self) -> str | None:
        return self._extras.get("style")

    @property
    def seed(self) -> int | None:
        return self._extras.get("seed")

    @property
    def success(self) -> bool | None:
        return self._extras.get("success")

    @property
    def num_samples(self) -> int:
        return len(self)

    @property
    def model_file(self) -> str | None:
        index = self._extras.get("model_file")
        files = self.dataset.sidecar.get("model_files", [])
        return files[index] if index is not None and index < len(files) else None

    @property
    def init_state(self) -> np.ndarray:
        if "init_state" in self._extras:
            return np.asarray(self._extras["init_state"], dtype=np.float64)
        return self.states[0]

    @property
    def state_names(self) -> list[str]:
        key = self.dataset.keys["state"]
        names = _feature_names(self.dataset.features[key])
        width = int(np.prod(self.dataset.features[key].get("shape") or [1]))
        return names if names and len(names) == width else [f"state[{i}]" for i in range(width)]

    # per-step arrays -------------------------------------------------------------------------
    def column(self, key: str) -> np.ndarray:
        """One data column of this episode's frames, in frame order (read once, then kept)."""
        if key not in self._columns:
            if key not in self.dataset.features and key not in FRAME_COLUMNS:
                raise self._fail(key, f"no such feature; features: {abbreviate(sorted(self.dataset.features))}")
            self._columns.update(self._read_columns([key]))
        return self._columns[key]

    def _read_columns(self, keys: list[str]) -> dict[str, np.ndarray]:
        file = self.dataset.data_file(self._meta)
        columns = sorted({*keys, "frame_index", "episode_index"})
        table = _read_table(file, columns=columns, filters=[("episode_index", "=", self.episode_index)])
        if table.num_rows != len(self):
            raise dataset_error(
                file,
                f"episode {self.episode_index}",
                None,
                f"holds {table.num_rows} frames; its metadata says {len(self)}",
            )
        order = np.argsort(_column_array(table, "frame_index"), kind="stable")
        return {k: _column_array(table, k)[order] for k in keys}

    @property
    def actions(self) -> np.ndarray:
        return self.column(self.dataset.keys["action"])

    @property
    def robot_states(self) -> np.ndarray:
        return self.column(self.dataset.keys["state"])

    @property
    def states(self) -> np.ndarray:
        key = SIM_STATE_KEY if SIM_STATE_KEY in self.dataset.features else self.dataset.keys["state"]
        return self.column(key)

    @property
    def rewards(self) -> np.ndarray:
        return self._optional(REWARD_KEY, np.zeros(len(self)))

    @property
    def dones(self) -> np.ndarray:
        done = np.zeros(len(self), np.uint8)
        done[-1:] = 1
        return self._optional(DONE_KEY, done).astype(np.uint8)

    @property
    def perturbed(self) -> np.ndarray:
        return self._optional(PERTURBED_KEY, np.zeros(len(self), bool)).astype(bool)

    def _optional(self, key: str, default: np.ndarray) -> np.ndarray:
        return self.column(key).reshape(len(self)) if key in self.dataset.features else default

    @property
    def obs_keys(self) -> list[str]:
        """LIBERO's observation names this episode can give (its cameras under LIBERO's names)."""
        keys = ["agentview_rgb"] + (["eye_in_hand_rgb"] if self.dataset.keys["wrist"] else [])
        keys += [k for k in LIBERO_OBS_KEYS if LIBERO_OBS_PREFIX + k in self.dataset.features]
        return sorted(keys)

    def obs(self, key: str) -> np.ndarray:
        """An observation array under LIBERO's name (images turned 180 degrees, as LIBERO keeps them)."""
        if key in ("agentview_rgb", "eye_in_hand_rgb"):
            return self.images(key, upright=False)
        if LIBERO_OBS_PREFIX + key not in self.dataset.features:
            raise self._fail(key, f"missing; observation keys: {abbreviate(self.obs_keys)}")
        return self.column(LIBERO_OBS_PREFIX + key)

    def _camera_key(self, camera: str) -> str:
        key = {"agentview_rgb": self.dataset.keys["camera"], "eye_in_hand_rgb": self.dataset.keys["wrist"]}.get(
            camera, camera
        )
        if key is None or key not in self.dataset.features:
            raise self._fail(camera, f"no such camera; cameras: {abbreviate(self.dataset._cameras())}")
        return key

    def images(self, camera: str = "agentview_rgb", upright: bool = True, frames: slice | None = None) -> np.ndarray:
        """(T,H,W,3) uint8 frames of ``camera`` (LIBERO's name or the feature key); ``frames`` decodes
        only that slice. v3 keeps frames as the camera sees them (upright); ``upright=False`` turns
        them 180 degrees, as LIBERO's HDF5 keeps them."""
        key = self._camera_key(camera)
        wanted = range(len(self))[frames if frames is not None else slice(None)]
        if self.dataset.features[key].get("dtype") == "video":
            img = self._video_frames(key, wanted)
        else:
            img = self._parquet_images(key, wanted)
        return img if upright else np.ascontiguousarray(img[:, ::-1, ::-1])

    def _video_frames(self, key: str, wanted: range) -> np.ndarray:
        shape = tuple(self.dataset.features[key].get("shape") or (0, 0, 3))
        if len(wanted) == 0:
            return np.zeros((0, *shape), np.uint8)
        start = float(self._meta[f"videos/{key}/from_timestamp"])
        path = self.dataset.video_file(self._meta, key)
        decoded = decode_frames(path, [start + t / self.dataset.fps for t in wanted], self.dataset.fps)
        return decoded

    def _parquet_images(self, key: str, wanted: range) -> np.ndarray:
        from PIL import Image

        cells = self.column(key)
        out = [np.asarray(Image.open(io.BytesIO(cells[t]["bytes"])).convert("RGB")) for t in wanted]
        return np.stack(out) if out else np.zeros((0, *self.dataset.features[key]["shape"]), np.uint8)

    def observations(self, frames: slice | None = None) -> list[dict[str, np.ndarray]]:
        """The env's observations of the episode's frames (all, or the ``frames`` slice), as
        :meth:`rollouts.datasets.Demo.observations` gives them: upright images (the wrist camera
        where there is one) and the state column as ``robot_states``."""
        frames = frames if frames is not None else slice(None)
        agent = self.images("agentview_rgb", frames=frames)
        wrist = self.images("eye_in_hand_rgb", frames=frames) if self.dataset.keys["wrist"] else None
        states = self.robot_states[frames]
        return [env_observation(agent[i], None if wrist is None else wrist[i], states[i]) for i in range(len(agent))]

    def validate(self) -> None:
        """Metadata checks plus the episode's numeric columns (no video decoded)."""
        actions = self.actions
        if actions.ndim != 2 or len(actions) != len(self):
            raise self._fail(self.dataset.keys["action"], f"expected ({len(self)}, D) actions, got {actions.shape}")
        for role in ("camera", "wrist"):
            key = self.dataset.keys[role]
            if key is not None and self.dataset.features[key].get("dtype") == "video":
                path = self.dataset.video_file(self._meta, key)
                if not path.is_file():
                    raise self._fail(key, f"video file {path} is missing")


def _feature_names(feature: Mapping[str, Any]) -> list[str] | None:
    """A feature's dimension names: a list, or lerobot's ``{"motors": [...]}`` form."""
    names = feature.get("names")
    if isinstance(names, dict):
        names = next(iter(names.values()), None)
    return [str(n) for n in names] if isinstance(names, list) else None


def decode_frames(path: Path, times: list[float], fps: float) -> np.ndarray:
    """The RGB frames of ``path`` at ``times`` (seconds, ascending), each the decoded frame whose
    timestamp is within half a frame of it: a seek to the keyframe before the first, then a
    decode forward to the last."""
    import av

    tolerance = 0.5 / fps
    found: dict[int, np.ndarray] = {}
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            container.seek(max(0, int((times[0] - tolerance) / stream.time_base)), backward=True, stream=stream)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                if t > times[-1] + tolerance:
                    break
                slot = int(np.searchsorted(times, t - tolerance))
                if slot < len(times) and abs(times[slot] - t) < tolerance:
                    found[slot] = frame.to_ndarray(format="rgb24")
    except (av.error.FFmpegError, OSError) as exc:
        raise dataset_error(path, None, None, f"cannot decode as video ({exc})") from None
    missing = [times[i] for i in range(len(times)) if i not in found]
    if missing:
        raise dataset_error(path, None, None, f"no frame at {len(missing)} timestamp(s), first {missing[0]:.4f} s")
    return np.stack([found[i] for i in range(len(times))])


# --- write side ----------------------------------------------------------------------------------
#: codec name -> (encoder, pixel format, options): lossless H.264 in RGB, or lerobot's default AV1.
CODECS: dict[str, tuple[str, str, dict[str, str]]] = {
    "lossless": ("libx264rgb", "rgb24", {"qp": "0", "preset": "veryfast", "g": "2"}),
    "av1": ("libsvtav1", "yuv420p", {"crf": "30", "g": "2", "preset": "12"}),
}


class _VideoStream:
    """One camera's mp4 file, episodes appended one after another; frame pts = frame number."""

    def __init__(self, path: Path, fps: int, shape: tuple[int, ...], codec: str):
        import av

        encoder, pix_fmt, options = CODECS[codec]
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.frames = path, 0
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(encoder, rate=fps, options=dict(options))
        self.stream.height, self.stream.width = int(shape[0]), int(shape[1])
        self.stream.pix_fmt = pix_fmt
        self.stream.time_base = Fraction(1, fps)

    def add(self, frames: np.ndarray) -> int:
        import av

        start = self.frames
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = self.frames
            self.container.mux(self.stream.encode(frame))
            self.frames += 1
        return start

    def close(self) -> None:
        self.container.mux(self.stream.encode(None))
        self.container.close()

    def size_mb(self) -> float:
        return self.path.stat().st_size / 2**20 if self.path.exists() else 0.0


def _chunk_file(index: int) -> dict[str, int]:
    return {"chunk_index": index // CHUNKS_SIZE, "file_index": index % CHUNKS_SIZE}


def _episode_columns(rec: EpisodeRecord) -> dict[str, np.ndarray]:
    """The numeric per-frame features of one record, keyed by feature."""
    steps = len(rec.actions)
    perturbed = np.zeros(steps, bool) if rec.perturbed is None else np.asarray(rec.perturbed, bool)
    columns = {
        STATE_KEY: np.asarray(rec.robot_states, np.float64),
        ACTION_KEY: np.asarray(rec.actions, np.float64),
        SIM_STATE_KEY: np.asarray(rec.states, np.float64),
        REWARD_KEY: np.asarray(rec.rewards, np.float64).reshape(steps),
        DONE_KEY: np.asarray(rec.dones).reshape(steps).astype(bool),
        PERTURBED_KEY: perturbed,
    }
    for key in LIBERO_OBS_KEYS:
        if key not in ("agentview_rgb", "eye_in_hand_rgb"):
            columns[LIBERO_OBS_PREFIX + key] = np.asarray(rec.obs[key], np.float64)
    return columns


def _features(first: EpisodeRecord, columns: Mapping[str, np.ndarray], fps: int, codec: str) -> dict[str, Any]:
    encoder, pix_fmt, options = CODECS[codec]
    features: dict[str, Any] = {}
    for key, camera in ((AGENT_KEY, "agentview_rgb"), (WRIST_KEY, "eye_in_hand_rgb")):
        h, w, c = np.asarray(first.obs[camera]).shape[1:]
        features[key] = {
            "dtype": "video",
            "shape": [int(h), int(w), int(c)],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": int(h),
                "video.width": int(w),
                "video.codec": "h264" if encoder == "libx264rgb" else "av1",
                "video.pix_fmt": pix_fmt if encoder != "libx264rgb" else "gbrp",
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
                "video.g": int(options["g"]),
                "is_depth_map": False,
            },
        }
    names = {STATE_KEY: list(ROBOT_STATE_NAMES), ACTION_KEY: list(ACTION_NAMES)}
    for key, values in columns.items():
        dtype = "bool" if values.dtype == np.bool_ else "float64"
        shape = [1] if values.ndim == 1 else [int(values.shape[1])]
        features[key] = {"dtype": dtype, "shape": shape, "names": names.get(key)}
    for key in ("timestamp",):
        features[key] = {"dtype": "float32", "shape": [1], "names": None}
    for key in ("frame_index", "episode_index", "index", "task_index"):
        features[key] = {"dtype": "int64", "shape": [1], "names": None}
    return features


def _frame_table(columns: Mapping[str, np.ndarray], episode: int, start: int, task: int, fps: int):
    import pyarrow as pa

    steps = len(columns[ACTION_KEY])
    arrays, names = [], []
    for key, values in columns.items():
        if values.ndim == 1:
            arrays.append(pa.array(values))
        else:
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), int(values.shape[1])))
        names.append(key)
    frame = np.arange(steps, dtype=np.int64)
    extra = {
        "timestamp": pa.array((frame / fps).astype(np.float32)),
        "frame_index": pa.array(frame),
        "episode_index": pa.array(np.full(steps, episode, np.int64)),
        "index": pa.array(start + frame),
        "task_index": pa.array(np.full(steps, task, np.int64)),
    }
    return pa.Table.from_arrays(arrays + list(extra.values()), names=names + list(extra))


class _Stats:
    """Running per-feature statistics for meta/stats.json (numeric columns kept whole for the
    quantiles; images summed per channel, scaled to [0, 1] as lerobot reports them)."""

    QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}

    def __init__(self) -> None:
        self.numeric: dict[str, list[np.ndarray]] = {}
        self.images: dict[str, list[np.ndarray]] = {}

    def add_numeric(self, key: str, values: np.ndarray) -> None:
        self.numeric.setdefault(key, []).append(np.asarray(values, np.float64).reshape(len(values), -1))

    def add_images(self, key: str, frames: np.ndarray) -> None:
        x = frames.reshape(-1, 3).astype(np.float64) / 255.0
        row = np.concatenate([x.min(0), x.max(0), x.sum(0), (x**2).sum(0), [len(x), len(frames)]])
        self.images.setdefault(key, []).append(row)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, parts in self.numeric.items():
            x = np.concatenate(parts)
            out[key] = {
                "min": x.min(0).tolist(),
                "max": x.max(0).tolist(),
                "mean": x.mean(0).tolist(),
                "std": x.std(0).tolist(),
                "count": [len(x)],
                **{name: np.quantile(x, q, axis=0).tolist() for name, q in self.QUANTILES.items()},
            }
        for key, rows in self.images.items():
            r = np.stack(rows)
            n = r[:, 12].sum()
            mean = r[:, 6:9].sum(0) / n
            std = np.sqrt(np.maximum(r[:, 9:12].sum(0) / n - mean**2, 0.0))
            per_channel = lambda v: [[[float(c)]] for c in v]  # noqa: E731  (3, 1, 1), lerobot's shape
            out[key] = {
                "min": per_channel(r[:, 0:3].min(0)),
                "max": per_channel(r[:, 3:6].max(0)),
                "mean": per_channel(mean),
                "std": per_channel(std),
                "count": [int(r[:, 13].sum())],
            }
        return out


# pandas' metadata for a one-index table, so that lerobot's pd.read_parquet gets `task` as the index.
_TASKS_PANDAS_META = {
    "index_columns": ["task"],
    "column_indexes": [
        {
            "name": None,
            "field_name": None,
            "pandas_type": "unicode",
            "numpy_type": "object",
            "metadata": {"encoding": "UTF-8"},
        }
    ],
    "columns": [
        {
            "name": "task_index",
            "field_name": "task_index",
            "pandas_type": "int64",
            "numpy_type": "int64",
            "metadata": None,
        },
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
    ],
    "attributes": {},
    "creator": {"library": "pyarrow", "version": ""},
    "pandas_version": "2.0.0",
}


def _write_tasks(root: Path, tasks: dict[str, int]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()), "task": pa.array(list(tasks))})
    meta = {**_TASKS_PANDAS_META, "creator": {"library": "pyarrow", "version": pa.__version__}}
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(meta)}), root / TASKS_PATH)


class _Writer:
    """Streams episodes into a v3 directory (data and video files roll over at their size caps)."""

    def __init__(self, root: Path, fps: int, codec: str):
        self.root, self.fps, self.codec = root, fps, codec
        self.tasks: dict[str, int] = {}
        self.stats = _Stats()
        self.episode_rows: list[dict[str, Any]] = []
        self.extras: list[dict[str, Any]] = []
        self.model_files: list[str] = []
        self.frames = 0
        self.features: dict[str, Any] | None = None
        self._data_writer: Any = None
        self._data_file = -1
        self._data_path: Path | None = None
        self._videos: dict[str, tuple[int, _VideoStream]] = {}

    def add(self, rec: EpisodeRecord) -> None:
        import pyarrow.parquet as pq

        episode = len(self.episode_rows)
        columns = _episode_columns(rec)
        if self.features is None:
            self.features = _features(rec, columns, self.fps, self.codec)
        task = self.tasks.setdefault(rec.instruction, len(self.tasks))
        table = _frame_table(columns, episode, self.frames, task, self.fps)
        if self._data_writer is None or self._data_path.stat().st_size / 2**20 >= DATA_FILE_MB:
            self._close_data()
            self._data_file += 1
            self._data_path = self.root / DATA_PATH.format(**_chunk_file(self._data_file))
            self._data_path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(self._data_path, table.schema)
        self._data_writer.write_table(table)
        steps = len(rec.actions)
        row: dict[str, Any] = {
            "episode_index": episode,
            "tasks": [rec.instruction],
            "length": steps,
            "data/chunk_index": _chunk_file(self._data_file)["chunk_index"],
            "data/file_index": _chunk_file(self._data_file)["file_index"],
            "dataset_from_index": self.frames,
            "dataset_to_index": self.frames + steps,
        }
        for key, camera in ((AGENT_KEY, "agentview_rgb"), (WRIST_KEY, "eye_in_hand_rgb")):
            frames = np.asarray(rec.obs[camera])
            index, stream = self._video(key, frames.shape[1:])
            start = stream.add(frames)
            row.update(
                {
                    f"videos/{key}/chunk_index": _chunk_file(index)["chunk_index"],
                    f"videos/{key}/file_index": _chunk_file(index)["file_index"],
                    f"videos/{key}/from_timestamp": start / self.fps,
                    f"videos/{key}/to_timestamp": (start + steps) / self.fps,
                }
            )
            self.stats.add_images(key, frames)
        for key, values in columns.items():
            self.stats.add_numeric(key, values)
        frame = np.arange(steps)
        for key, values in (("timestamp", frame / self.fps), ("frame_index", frame), ("index", self.frames + frame)):
            self.stats.add_numeric(key, values)
        self.stats.add_numeric("episode_index", np.full(steps, episode))
        self.stats.add_numeric("task_index", np.full(steps, task))
        if rec.model_file not in self.model_files:
            self.model_files.append(rec.model_file)
        self.extras.append(
            {
                "episode_index": episode,
                "task": rec.task,
                "style": rec.style,
                "instruction": rec.instruction,
                "seed": int(rec.seed),
                "success": bool(rec.success),
                "init_state": np.asarray(rec.init_state, np.float64).tolist(),
                "model_file": self.model_files.index(rec.model_file),
            }
        )
        self.episode_rows.append(row)
        self.frames += steps

    def _video(self, key: str, shape: tuple[int, ...]) -> tuple[int, _VideoStream]:
        index, stream = self._videos.get(key, (-1, None))
        if stream is None or stream.size_mb() >= VIDEO_FILE_MB:
            if stream is not None:
                stream.close()
            index += 1
            path = self.root / VIDEO_PATH.format(video_key=key, **_chunk_file(index))
            stream = _VideoStream(path, self.fps, shape, self.codec)
            self._videos[key] = (index, stream)
        return index, stream

    def _close_data(self) -> None:
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None

    def close(self) -> None:
        self._close_data()
        for _, stream in self._videos.values():
            stream.close()
        self._videos.clear()

    def finish(self, meta: Mapping[str, Any]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.close()
        episodes_path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        episodes_path.parent.mkdir(parents=True, exist_ok=True)
        rows = [{**r, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0} for r in self.episode_rows]
        pq.write_table(pa.Table.from_pylist(rows), episodes_path)
        _write_tasks(self.root, self.tasks)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "fps": self.fps,
            "features": self.features,
            "total_episodes": len(self.episode_rows),
            "total_frames": self.frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB,
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "robot_type": meta.get("robot_type"),
            "splits": {"train": f"0:{len(self.episode_rows)}"},
        }
        _dump(self.root / INFO_PATH, info)
        _dump(self.root / STATS_PATH, self.stats.to_json())
        _dump(self.root / SIDECAR_PATH, {**meta, "model_files": self.model_files, "episodes": self.extras})


def _dump(path: Path, value: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=2, default=json_default) + "\n", encoding="utf-8")


def write_lerobot(
    root: Path | str,
    episodes: Iterable[EpisodeRecord],
    *,
    fps: int,
    env_args: Mapping[str, Any],
    problem_info: Mapping[str, Any],
    bddl_file_content: str = "",
    codec: str = "lossless",
    progress: Callable[[], object] | None = None,
    provenance: Mapping[str, Any] | None = None,
) -> Path:
    """Stream ``episodes`` into a LeRobotDataset v3 directory at ``root``, atomically (an existing
    directory is replaced only once the new one is complete). ``codec``: ``lossless`` or ``av1``
    (see the module docstring)."""
    root = Path(root)
    if codec not in CODECS:
        raise dataset_error(root, None, "codec", f"is {codec!r}; expected one of {sorted(CODECS)}")
    with atomic_dir(root) as tmp:
        writer = _Writer(tmp, int(fps), codec)
        try:
            seeds = []
            for rec in episodes:
                writer.add(rec)
                seeds.append(int(rec.seed))
                if progress is not None:
                    progress()
                raise_if_interrupted()
            if not seeds:
                raise dataset_error(root, None, None, "expected at least one episode, the iterable yielded none")
            version = toolkit_version()
            writer.finish(
                {
                    "version": version,
                    "problem_info": dict(problem_info),
                    "env_args": dict(env_args),
                    "bddl_file_content": bddl_file_content,
                    "provenance": {
                        "toolkit": "vla-steer",
                        "version": version,
                        "seeds": seeds,
                        **dict(provenance or {}),
                    },
                }
            )
        finally:
            writer.close()
    return root
