"""File helpers of the tiny VLA and its trainer: JSON that fails naming the file, and the marker
that says what a saved directory holds. Generic ones (atomic writes, hashes) live in vla_steer.files."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from vla_steer.errors import ModelError
from vla_steer.files import toolkit_version, write_json_atomic

MARKER_FILE = "vla_steer_tiny_vla.json"
MARKER_KINDS = ("tiny_vla", "base_lm", "tiny_pi05")
FORMAT_VERSION = 1
#: Camera name -> key of the env observation, and the robot-state key: what both embedded models read.
CAMERA_OBS_KEYS = {"agentview": "agentview_image", "eye_in_hand": "robot0_eye_in_hand_image"}
STATE_KEY = "robot_states"


def read_json(path: Path, what: str = "file") -> Any:
    """JSON content of ``path``; ModelError naming the file when missing or malformed."""
    if not path.is_file():
        raise ModelError(f"{path} is missing: the model directory needs its {what}")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelError(f"{path} is not valid JSON: {err}") from err


def write_marker(directory: Path, kind: str, provenance: Mapping[str, Any]) -> None:
    if kind not in MARKER_KINDS:
        raise ValueError(f"marker kind {kind!r} not in {MARKER_KINDS}")
    write_json_atomic(
        directory / MARKER_FILE,
        {
            "kind": kind,
            "format_version": FORMAT_VERSION,
            "vla_steer_version": toolkit_version(),
            "provenance": dict(provenance),
        },
    )


def require_saved(directory: str | Path, kind: str, label: str, other: str) -> Path:
    """``directory`` as a Path, after checking it exists (``label`` names it in the error) and its
    marker says ``kind``; ``other`` tells the user what to call when it holds the other kind."""
    directory = Path(directory)
    if not directory.is_dir():
        raise ModelError(f"{label} directory not found: {directory}")
    found = read_marker(directory)["kind"]
    if found != kind:
        raise ModelError(f"{directory / MARKER_FILE}: kind {found!r}; expected {kind!r} ({other})")
    return directory


def read_marker(directory: Path) -> dict[str, Any]:
    """The marker of a saved tiny-VLA or base-LM directory (ModelError naming the file)."""
    path = Path(directory) / MARKER_FILE
    marker = read_json(path, "marker file")
    if not isinstance(marker, dict) or marker.get("kind") not in MARKER_KINDS:
        raise ModelError(f"{path}: 'kind' must be one of {', '.join(MARKER_KINDS)}; got {marker!r:.80}")
    return marker


def require_files(directory: Path, names: tuple[str, ...]) -> None:
    for name in names:
        if not (directory / name).is_file():
            raise ModelError(f"{directory / name} is missing: a saved model directory needs {', '.join(names)}")
