"""What every demonstration format here shares: LIBERO's key names, an episode as the env and
expert produced it (:class:`EpisodeRecord`), a stored step as an env observation, and the one
error-message format (file, episode, key, then what was expected)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vla_steer.errors import DatasetError

# --- schema constants: the exact LIBERO key sets ------------------------------------------------
LIBERO_DATA_ATTRS: tuple[str, ...] = ("problem_info", "env_args", "bddl_file_content", "num_demos", "total")
LIBERO_STEP_DATASETS: tuple[str, ...] = ("actions", "states", "robot_states", "rewards", "dones")
LIBERO_DEMO_KEYS: tuple[str, ...] = LIBERO_STEP_DATASETS + ("obs",)
LIBERO_DEMO_ATTRS: tuple[str, ...] = ("num_samples", "model_file", "init_state")
LIBERO_IMAGE_KEYS: tuple[str, ...] = ("agentview_rgb", "eye_in_hand_rgb")
LIBERO_OBS_KEYS: tuple[str, ...] = LIBERO_IMAGE_KEYS + (
    "ee_pos",
    "ee_ori",
    "ee_states",
    "gripper_states",
    "joint_states",
)
ACTION_DIM = 7
# Joint-name prefixes of the robot in our scene and in LIBERO's robosuite XML (not task objects).
ROBOT_JOINT_PREFIXES = ("robot", "gripper", "mount")

# EpisodeRecord field -> per-demo attribute name (names LIBERO never uses).
VLA_STEER_DEMO_ATTRS: dict[str, str] = {
    "task": "vla_steer_task",
    "style": "vla_steer_style",
    "instruction": "vla_steer_instruction",
    "seed": "vla_steer_seed",
    "success": "vla_steer_success",
    "perturbed": "vla_steer_perturbed",  # (T,) uint8: steps whose action was a recovery-data push
}
VLA_STEER_DATA_ATTRS: tuple[str, ...] = ("vla_steer_version", "vla_steer_provenance")


def dataset_error(path: Path | str, where: str | None, key: str | None, expected: str) -> DatasetError:
    """One message format for every dataset error: file, demo, key, then what was expected."""
    parts = [str(path)] + ([where] if where else []) + ([f"key {key!r}"] if key else [])
    return DatasetError(": ".join(parts) + ": " + expected)


def abbreviate(names: list[str], limit: int = 8) -> str:
    if len(names) <= limit:
        return ", ".join(names) or "(none)"
    return ", ".join(names[: limit - 2]) + f", ..., {', '.join(names[-2:])} ({len(names)} in all)"


@dataclass
class EpisodeRecord:
    """One episode as the env and expert produced it; images upright, as rendered."""

    task: str
    style: str
    instruction: str
    seed: int
    success: bool
    actions: np.ndarray
    states: np.ndarray
    robot_states: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    init_state: np.ndarray
    model_file: str
    obs: dict[str, np.ndarray] = field(default_factory=dict)
    perturbed: np.ndarray | None = None  # (T,) bool, see rollouts.experts.Perturbation


def env_observation(agent: np.ndarray, wrist: np.ndarray | None, state: np.ndarray) -> dict[str, np.ndarray]:
    """A stored step under the env's observation names (no wrist image where ``wrist`` is None);
    robot_states = gripper qpos 2 + eef pos 3 + eef quat 4."""
    state = np.asarray(state, dtype=np.float64)
    obs = {
        "agentview_image": agent,
        "robot_states": state,
        "robot0_gripper_qpos": state[:2],
        "robot0_eef_pos": state[2:5],
        "robot0_eef_quat": state[5:9],
    }
    if wrist is not None:
        obs["robot0_eye_in_hand_image"] = wrist
    return obs
