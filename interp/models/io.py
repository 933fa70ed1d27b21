"""Small file helpers shared by the tiny VLA and its trainer: atomic writes, hashes, markers."""
from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from steering.errors import ModelError
from steering.files import atomic_path

MARKER_FILE = "vla_steer_tiny_vla.json"
MARKER_KINDS = ("tiny_vla", "base_lm")
FORMAT_VERSION = 1


def toolkit_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vla-steer")
    except PackageNotFoundError:
        return "0+unknown"


def write_json(path: Path, payload: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")


def read_json(path: Path, what: str = "file") -> Any:
    """JSON content of ``path``; ModelError naming the file when missing or malformed."""
    if not path.is_file():
        raise ModelError(f"{path} is missing: the model directory needs its {what}")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelError(f"{path} is not valid JSON: {err}") from err


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def write_marker(directory: Path, kind: str, provenance: Mapping[str, Any]) -> None:
    if kind not in MARKER_KINDS:
        raise ValueError(f"marker kind {kind!r} not in {MARKER_KINDS}")
    write_json(directory / MARKER_FILE, {"kind": kind, "format_version": FORMAT_VERSION,
                                         "vla_steer_version": toolkit_version(),
                                         "provenance": dict(provenance)})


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
