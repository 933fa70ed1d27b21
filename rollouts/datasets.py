"""LIBERO-format HDF5 demonstrations: stream-write, lazy-read, validate, render GIFs.

The on-disk schema is LIBERO's (itself robomimic's), key for key, so files we write load in LIBERO
tooling and real LIBERO files load here:

    data                      attrs: problem_info (JSON), env_args (JSON), bddl_file_content,
                                     num_demos, total
    data/demo_{i}             datasets: actions (T,7), states (T,1+nq+nv), robot_states (T,9),
                                        rewards (T,), dones (T,)
                              attrs: num_samples, model_file, init_state
    data/demo_{i}/obs         agentview_rgb, eye_in_hand_rgb (T,H,W,3 uint8, turned 180 degrees),
                              ee_pos, ee_ori, ee_states, gripper_states, joint_states

Our own metadata lives only in attributes whose names start with ``vla_steer_``: LIBERO readers
ignore unknown attributes, whereas an extra dataset or a renamed key would break them.
"""

from __future__ import annotations

import json
import operator
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from rollouts.demo_schema import (
    ACTION_DIM,
    LIBERO_IMAGE_KEYS,
    LIBERO_OBS_KEYS,
    LIBERO_STEP_DATASETS,
    EpisodeRecord,
    abbreviate,
    dataset_error,
    env_observation,
)
from rollouts.lerobot_format import LeRobotDemos, is_dataset_dir, parse_source
from rollouts.media import write_gif
from vla_steer.errors import DatasetError
from vla_steer.files import atomic_path, file_sha256, json_default, toolkit_version, tree_sha256
from vla_steer.interrupts import raise_if_interrupted

# v1.8 object headers store attributes over 64 KiB densely (robosuite/MJCF model_file XML can be
# larger); capping at v1.10 keeps files readable by HDF5 1.10+ builds that LIBERO setups ship.
_LIBVER = ("v108", "v110")
_DEMO_NAME = re.compile(r"demo_(\d+)")
#: The two formats a demonstrations source can be in (see :func:`source_format`).
LIBERO_HDF5 = "libero-hdf5"
LEROBOT_V3 = "lerobot-v3"


def _as_str(value: Any) -> str:
    """Attributes come back as str from h5py writers and as bytes from some LIBERO files."""
    if isinstance(value, (bytes, np.bytes_)):
        return value.decode("utf-8")
    return str(value)


# --- write side ------------------------------------------------------------------------------
def _episode_arrays(rec: EpisodeRecord, index: int, path: Path) -> dict[str, np.ndarray]:
    """Validate one record and return its datasets keyed by path inside the demo group."""
    where = f"episode {index} (data/demo_{index})"
    obs_keys = set(rec.obs)
    if obs_keys != set(LIBERO_OBS_KEYS):
        missing, extra = sorted(set(LIBERO_OBS_KEYS) - obs_keys), sorted(obs_keys - set(LIBERO_OBS_KEYS))
        raise dataset_error(
            path,
            where,
            "obs",
            f"expected exactly LIBERO's obs keys {list(LIBERO_OBS_KEYS)}; missing {missing}, unexpected {extra}",
        )
    arrays = {k: np.asarray(getattr(rec, k)) for k in LIBERO_STEP_DATASETS}
    arrays.update({f"obs/{k}": np.asarray(rec.obs[k]) for k in LIBERO_OBS_KEYS})
    actions = arrays["actions"]
    if actions.ndim != 2 or actions.shape[1] != ACTION_DIM or actions.shape[0] == 0:
        raise dataset_error(path, where, "actions", f"expected shape (T>0, {ACTION_DIM}), got {actions.shape}")
    steps = actions.shape[0]
    for key, arr in arrays.items():
        if arr.ndim == 0 or arr.shape[0] != steps:
            raise dataset_error(
                path, where, key, f"expected {steps} steps (the length of 'actions'), got shape {arr.shape}"
            )
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise dataset_error(path, where, key, f"expected a numeric array, got dtype {arr.dtype}")
    for cam in LIBERO_IMAGE_KEYS:
        img = arrays[f"obs/{cam}"]
        if img.dtype != np.uint8 or img.ndim != 4 or img.shape[-1] != 3:
            raise dataset_error(
                path, where, f"obs/{cam}", f"expected (T,H,W,3) uint8 images, got {img.dtype} {img.shape}"
            )
    if rec.perturbed is not None and np.shape(rec.perturbed) != (steps,):
        raise dataset_error(
            path, where, "perturbed", f"expected a ({steps},) step mask, got shape {np.shape(rec.perturbed)}"
        )
    states, init_state = arrays["states"], np.asarray(rec.init_state)
    if states.ndim != 2 or init_state.shape != states.shape[1:]:
        raise dataset_error(
            path,
            where,
            "init_state",
            f"expected a 1-D state as wide as 'states' {states.shape}, got {init_state.shape}",
        )
    # h5py stores numpy bool as an HDF5 enum that other tools read awkwardly; LIBERO uses uint8.
    return {k: v.astype(np.uint8) if v.dtype == np.bool_ else v for k, v in arrays.items()}


def _write_demo(
    data: h5py.Group, index: int, rec: EpisodeRecord, arrays: dict[str, np.ndarray], compression: str | None
) -> None:
    grp = data.create_group(f"demo_{index}")
    grp.create_group("obs")
    for key, arr in arrays.items():
        if key.removeprefix("obs/") in LIBERO_IMAGE_KEYS:
            # LIBERO stores robosuite's raw renders (the upright frame turned 180 degrees); one chunk
            # per frame so readers can fetch a frame alone.
            grp.create_dataset(
                key,
                data=np.ascontiguousarray(arr[:, ::-1, ::-1]),
                chunks=(1, *arr.shape[1:]),
                compression=compression,
                track_times=False,
            )
        else:
            grp.create_dataset(key, data=arr, track_times=False)  # no object timestamps in the file
    grp.attrs["num_samples"] = int(arrays["actions"].shape[0])
    grp.attrs["model_file"] = rec.model_file
    grp.attrs["init_state"] = np.asarray(rec.init_state, dtype=np.float64)
    grp.attrs["vla_steer_task"] = rec.task
    grp.attrs["vla_steer_style"] = rec.style
    grp.attrs["vla_steer_instruction"] = rec.instruction
    grp.attrs["vla_steer_seed"] = int(rec.seed)
    grp.attrs["vla_steer_success"] = bool(rec.success)
    steps = arrays["actions"].shape[0]
    perturbed = np.zeros(steps, bool) if rec.perturbed is None else np.asarray(rec.perturbed, bool)
    grp.attrs["vla_steer_perturbed"] = perturbed.astype(np.uint8)


def write_demos(
    path: Path | str,
    episodes: Iterable[EpisodeRecord],
    *,
    env_args: Mapping[str, Any],
    problem_info: Mapping[str, Any],
    bddl_file_content: str = "",
    compression: str | None = "lzf",
    progress: Callable[[], object] | None = None,
    provenance: Mapping[str, Any] | None = None,
) -> Path:
    """Stream ``episodes`` into a LIBERO-schema HDF5 file at ``path``, atomically.

    Each episode is validated and written as soon as the iterable yields it, so a generator that
    runs rollouts never holds more than one episode. ``progress()`` is called (no arguments, so
    ``tqdm.update`` fits) after each demo. ``provenance`` (config, source hashes, ...) is merged into
    the ``vla_steer_provenance`` JSON next to the toolkit version and the seeds. If anything raises,
    the temp file is removed and an existing file at ``path`` is left as it was.
    """
    path = Path(path)
    if "language_instruction" not in problem_info:
        raise dataset_error(path, "data", "problem_info", "expected a mapping with 'language_instruction'")
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w", libver=_LIBVER) as f:
            data = f.create_group("data")
            total, seeds = 0, []
            for index, rec in enumerate(episodes):
                arrays = _episode_arrays(rec, index, path)
                _write_demo(data, index, rec, arrays, compression)
                total += int(arrays["actions"].shape[0])
                seeds.append(int(rec.seed))
                if progress is not None:
                    progress()
                raise_if_interrupted()
            if not seeds:
                raise dataset_error(path, "data", None, "expected at least one episode, the iterable yielded none")
            version = toolkit_version()
            data.attrs["problem_info"] = json.dumps(dict(problem_info), default=json_default)
            data.attrs["env_args"] = json.dumps(dict(env_args), default=json_default)
            data.attrs["bddl_file_content"] = bddl_file_content
            data.attrs["num_demos"] = len(seeds)
            data.attrs["total"] = total
            data.attrs["vla_steer_version"] = version
            data.attrs["vla_steer_provenance"] = json.dumps(
                {"toolkit": "vla-steer", "version": version, "seeds": seeds, **dict(provenance or {})},
                default=json_default,
                sort_keys=True,
            )
    return path


# --- read side -------------------------------------------------------------------------------
class Demo:
    """One ``data/demo_i`` group, read lazily: arrays are loaded when their property is accessed."""

    def __init__(self, file: DemoFile, name: str):
        self.name = name
        self._file = file
        self._group: h5py.Group = file._data[name]
        self._where = f"data/{name}"
        self._check_lengths()

    def __repr__(self) -> str:
        return f"Demo({self.name!r}, T={len(self)}, file={str(self._file.path)!r})"

    @property
    def episode_index(self) -> int:
        """N of ``demo_N``: the demo's number in the file."""
        return int(self.name.split("_")[1])

    def step_key(self, step: int) -> dict[str, Any]:
        """Where step ``step`` lives in the file: the demo key and the step."""
        return {"demo": self.name, "step": int(step)}

    @property
    def state_names(self) -> None:
        """HDF5 states are MuJoCo's flattened state: ``model_file`` names their columns."""
        return None

    def __len__(self) -> int:
        return int(self._group["actions"].shape[0])

    def _fail(self, key: str | None, expected: str) -> DatasetError:
        return dataset_error(self._file.path, self._where, key, expected)

    def _dataset(self, key: str) -> h5py.Dataset:
        node = self._group.get(key)
        if not isinstance(node, h5py.Dataset):
            present = sorted(k for k in self._group if isinstance(self._group[k], h5py.Dataset))
            raise self._fail(key, f"missing; datasets present: {abbreviate(present)}")
        return node

    def _obs_group(self) -> h5py.Group | None:
        node = self._group.get("obs")
        return node if isinstance(node, h5py.Group) else None

    def _step_datasets(self) -> Iterator[tuple[str, h5py.Dataset]]:
        """Every per-step dataset present (top level and obs/), keyed by path inside the demo."""
        for key in LIBERO_STEP_DATASETS:
            if isinstance(self._group.get(key), h5py.Dataset):
                yield key, self._group[key]
        obs = self._obs_group()
        for key in self.obs_keys:
            yield f"obs/{key}", obs[key]

    def _check_lengths(self) -> None:
        """Shape metadata only (no data read): every per-step array must match 'actions'."""
        steps = len(self)
        for key, ds in self._step_datasets():
            if ds.ndim == 0 or ds.shape[0] != steps:
                raise self._fail(key, f"expected {steps} steps (the length of 'actions'), got shape {ds.shape}")

    def _attr(self, name: str) -> Any:
        return self._group.attrs.get(name)

    def _str_attr(self, name: str) -> str | None:
        value = self._attr(name)
        return None if value is None else _as_str(value)

    # metadata -----------------------------------------------------------------------------
    @property
    def instruction(self) -> str:
        return self._str_attr("vla_steer_instruction") or self._file.instruction

    @property
    def task(self) -> str | None:
        return self._str_attr("vla_steer_task")

    @property
    def style(self) -> str | None:
        return self._str_attr("vla_steer_style")

    @property
    def seed(self) -> int | None:
        value = self._attr("vla_steer_seed")
        return None if value is None else int(value)

    @property
    def success(self) -> bool | None:
        value = self._attr("vla_steer_success")
        return None if value is None else bool(value)

    @property
    def perturbed(self) -> np.ndarray:
        """(T,) bool: steps whose action was a recovery-data push, not the expert's (all False
        for files without the mark, e.g. LIBERO's)."""
        value = self._attr("vla_steer_perturbed")
        mask = np.zeros(len(self), bool) if value is None else np.asarray(value).astype(bool)
        if mask.shape != (len(self),):
            raise self._fail("vla_steer_perturbed", f"expected a ({len(self)},) step mask, got shape {mask.shape}")
        return mask

    @property
    def num_samples(self) -> int:
        value = self._attr("num_samples")
        return len(self) if value is None else int(value)

    @property
    def model_file(self) -> str | None:
        return self._str_attr("model_file")

    @property
    def init_state(self) -> np.ndarray:
        value = self._attr("init_state")
        if value is None:
            raise self._fail("init_state", "missing attribute; expected the (1+nq+nv,) initial MuJoCo state")
        return np.asarray(value)

    # per-step arrays ----------------------------------------------------------------------
    @property
    def actions(self) -> np.ndarray:
        return self._dataset("actions")[()]

    @property
    def states(self) -> np.ndarray:
        return self._dataset("states")[()]

    @property
    def robot_states(self) -> np.ndarray:
        return self._dataset("robot_states")[()]

    @property
    def rewards(self) -> np.ndarray:
        return self._dataset("rewards")[()]

    @property
    def dones(self) -> np.ndarray:
        return self._dataset("dones")[()]

    @property
    def obs_keys(self) -> list[str]:
        obs = self._obs_group()
        return [] if obs is None else sorted(k for k in obs if isinstance(obs[k], h5py.Dataset))

    def _obs_dataset(self, key: str) -> h5py.Dataset:
        obs = self._obs_group()
        if obs is None or not isinstance(obs.get(key), h5py.Dataset):
            raise self._fail(f"obs/{key}", f"missing; obs keys present: {abbreviate(self.obs_keys)}")
        return obs[key]

    def _image_dataset(self, camera: str) -> h5py.Dataset:
        ds = self._obs_dataset(camera)
        if ds.ndim != 4 or ds.dtype != np.uint8 or ds.shape[-1] != 3:
            raise self._fail(f"obs/{camera}", f"expected (T,H,W,3) uint8 images, got {ds.dtype} {ds.shape}")
        return ds

    def obs(self, key: str) -> np.ndarray:
        """An observation array exactly as stored (images turned 180 degrees, as LIBERO keeps them)."""
        return self._obs_dataset(key)[()]

    def images(self, camera: str = "agentview_rgb", upright: bool = True, frames: slice | None = None) -> np.ndarray:
        """(T,H,W,3) uint8 frames of ``camera``; ``frames`` reads only a slice (chunks are per frame)."""
        img = self._image_dataset(camera)[frames if frames is not None else slice(None)]
        return np.ascontiguousarray(img[:, ::-1, ::-1]) if upright else img

    def observations(self, frames: slice | None = None) -> list[dict[str, np.ndarray]]:
        """The env's observations of the demonstration's steps (all, or the ``frames`` slice), as a
        policy reads them while acting: upright images (the wrist camera where the file has it), the
        robot state and its end-effector parts (:func:`env_observation`)."""
        frames = frames if frames is not None else slice(None)
        agent = self.images("agentview_rgb", upright=True, frames=frames)
        has_wrist = "eye_in_hand_rgb" in self.obs_keys
        wrist = self.images("eye_in_hand_rgb", upright=True, frames=frames) if has_wrist else None
        states = self.robot_states[frames]
        return [env_observation(agent[i], None if wrist is None else wrist[i], states[i]) for i in range(len(agent))]

    def validate(self) -> None:
        """Eager checks of everything a reader relies on, from metadata only (no image data read)."""
        self._check_lengths()
        actions, states = self._dataset("actions"), self._dataset("states")
        if actions.ndim != 2 or actions.shape[1] != ACTION_DIM:
            raise self._fail("actions", f"expected shape (T, {ACTION_DIM}), got {actions.shape}")
        if states.ndim != 2:
            raise self._fail("states", f"expected shape (T, 1+nq+nv), got {states.shape}")
        init = self._attr("init_state")
        if init is not None and np.shape(init) != states.shape[1:]:
            raise self._fail("init_state", f"expected shape {states.shape[1:]} like 'states', got {np.shape(init)}")
        for cam in set(LIBERO_IMAGE_KEYS) & set(self.obs_keys):
            self._image_dataset(cam)
        seed = self._attr("vla_steer_seed")
        if seed is not None and not np.issubdtype(np.asarray(seed).dtype, np.integer):
            raise self._fail("vla_steer_seed", f"expected an integer attribute, got {seed!r}")


class DemoFile:
    """An open LIBERO-format file. Use as a context manager, or call ``close()``."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self._h5 = _open_h5(self.path)
        try:
            self._data = self._h5.get("data")
            if not isinstance(self._data, h5py.Group):
                raise dataset_error(
                    self.path, None, "data", f"missing group; top-level keys: {abbreviate(sorted(self._h5))}"
                )
            self.problem_info: dict[str, Any] = self._json_attr("problem_info", required=True)
            if not isinstance(self.problem_info.get("language_instruction"), str):
                raise dataset_error(
                    self.path, "data", "problem_info", "expected JSON with a string 'language_instruction'"
                )
            self.demo_names: list[str] = sorted(
                (k for k in self._data if _DEMO_NAME.fullmatch(k)), key=lambda k: int(k.split("_")[1])
            )
            for name in self.demo_names:
                for key in ("actions", "states"):
                    if not isinstance(self._data[name].get(key), h5py.Dataset):
                        raise dataset_error(self.path, f"data/{name}", key, "missing dataset (required for reading)")
        except BaseException:
            self._h5.close()
            raise

    def _json_attr(self, name: str, required: bool) -> dict[str, Any]:
        raw = self._data.attrs.get(name)
        if raw is None:
            if required:
                raise dataset_error(self.path, "data", name, "missing attribute; expected a JSON object")
            return {}
        try:
            value = json.loads(_as_str(raw))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise dataset_error(self.path, "data", name, f"expected valid JSON ({exc})") from None
        if not isinstance(value, dict):
            raise dataset_error(self.path, "data", name, f"expected a JSON object, got {type(value).__name__}")
        return value

    @property
    def env_args(self) -> dict[str, Any]:
        return self._json_attr("env_args", required=False)

    @property
    def instruction(self) -> str:
        return self.problem_info["language_instruction"]

    def __repr__(self) -> str:
        return f"DemoFile({str(self.path)!r}, demos={len(self)})"

    def __len__(self) -> int:
        return len(self.demo_names)

    def __iter__(self) -> Iterator[Demo]:
        return (Demo(self, name) for name in self.demo_names)

    def __enter__(self) -> DemoFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._h5.close()

    def demo(self, name_or_index: str | int) -> Demo:
        """A demo by name (``demo_3`` or ``data/demo_3``) or by position in ``demo_names``."""
        if isinstance(name_or_index, str):
            name = name_or_index.removeprefix("data/")
            if name in self.demo_names:
                return Demo(self, name)
        else:
            index = operator.index(name_or_index)
            if -len(self) <= index < len(self):
                return Demo(self, self.demo_names[index])
        where = f"data/{name}" if isinstance(name_or_index, str) else f"demo index {index}"
        raise dataset_error(self.path, where, None, f"no such demo; valid demos: {abbreviate(self.demo_names)}")

    def validate(self) -> list[str]:
        for demo in self:
            demo.validate()
        return list(self.demo_names)


def _open_h5(path: Path) -> h5py.File:
    if not path.exists():
        raise dataset_error(path, None, None, "file does not exist; expected a LIBERO-format HDF5 file")
    if not path.is_file() or not h5py.is_hdf5(path):
        raise dataset_error(path, None, None, "not an HDF5 file; expected a LIBERO-format HDF5 file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise dataset_error(path, None, None, f"cannot open as HDF5 ({exc})") from None


def open_demos(path: Path | str) -> DemoFile | LeRobotDemos:
    """Open demonstrations for lazy reading: a LIBERO-format file (ours or real LIBERO), or a
    LeRobotDataset v3 source (``DIR``, ``DIR:FIRST-LAST``, ``...#camera=KEY,...``; see
    :mod:`rollouts.lerobot_format`), whose episodes answer like :class:`Demo`."""
    source = parse_source(path)
    return DemoFile(path) if source is None else LeRobotDemos(source)


def source_format(path: Path | str) -> str:
    """``lerobot-v3`` or ``libero-hdf5``: which reader :func:`open_demos` uses for ``path``."""
    return LIBERO_HDF5 if parse_source(path) is None else LEROBOT_V3


def frame_ref(source: str, fmt: str, episode: int, step: int) -> dict[str, Any]:
    """Where a frame lives in its source: ``{source, format, episode_index, frame_index}`` in a
    LeRobotDataset v3, ``{source, format, demo, step}`` (demo key ``demo_N``) in LIBERO HDF5."""
    if fmt == LEROBOT_V3:
        return {"source": source, "format": fmt, "episode_index": int(episode), "frame_index": int(step)}
    return {"source": source, "format": fmt, "demo": f"demo_{int(episode)}", "step": int(step)}


def source_sha256(path: Path | str) -> str:
    """Content hash of a demonstrations source: the HDF5 file, or every file of a v3 dataset."""
    source = parse_source(path)
    return file_sha256(path) if source is None else tree_sha256(source.root)


def validate_demos(path: Path | str) -> list[str]:
    """Check every demo eagerly; return the demo names, or raise DatasetError on the first problem."""
    with open_demos(path) as f:
        return f.validate()


# --- GIF -------------------------------------------------------------------------------------
def render_demo_gif(
    path: Path | str, demo: str | int, out: Path | str, camera: str = "agentview_rgb", fps: int = 20, scale: int = 2
) -> Path:
    """Write an animated GIF of a stored episode's frames (upright), atomically."""
    with open_demos(path) as f:
        stored = f.demo(demo)
        frames = stored.images(camera, upright=True)
        if len(frames) == 0:
            raise stored._fail(f"obs/{camera}", "expected at least one frame, got none")
    return write_gif(frames, out, fps=fps, scale=scale)


# --- demonstration files and steps as a policy reads them --------------------------------------
def demo_files(path: Path | str) -> list[Path]:
    """The demonstration sources ``path`` names, sorted: a LIBERO-format HDF5 file, a LeRobotDataset
    v3 source (as given, range and keys included), or a directory's ``*.hdf5`` / ``*.h5`` files,
    else the v3 datasets among its subdirectories."""
    if parse_source(path) is not None:
        return [Path(str(path))]
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix in (".hdf5", ".h5") and p.is_file())
        files = files or sorted(p for p in path.iterdir() if is_dataset_dir(p))
        if not files:
            raise dataset_error(
                path,
                None,
                None,
                "directory holds no .hdf5/.h5 demonstration files and no LeRobotDataset v3 directories "
                "(collect some with `vla-steer collect`)",
            )
        return files
    if not path.is_file():
        raise dataset_error(
            path,
            None,
            None,
            "not found; expected a LIBERO-format HDF5 file, a LeRobotDataset v3 directory or a directory of them",
        )
    return [path]
