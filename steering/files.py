"""Atomic file writes: every artifact appears complete or not at all (DESIGN.md conventions)."""
from __future__ import annotations

import hashlib
import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temp path beside `path`; rename it over `path` only if the body completes.

    Same directory so the rename is atomic; BaseException so Ctrl-C also cleans up, and a file
    already at `path` is untouched until the new one is complete.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_figure(fig: Any, path: Path | str, dpi: int = 120) -> Path:
    """Write a matplotlib figure as PNG atomically, then close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    plt.close(fig)
    return path


def write_json_atomic(path: Path | str, payload: Any, indent: int = 2) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(payload, indent=indent, default=_json_default) + "\n")
    return Path(path)


def _json_default(obj: Any) -> Any:
    """numpy scalars and arrays, and paths, as plain JSON."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def toolkit_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vla-steer")
    except PackageNotFoundError:
        return "0+unknown"


def file_sha256(path: Path | str) -> str:
    """Content hash of a source file, for provenance records."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def provenance(sources: list[Path | str] | tuple = (), **extra: Any) -> dict[str, Any]:
    """What every artifact records about how it was made: version, inputs' hashes, config, seed."""
    return {"vla_steer_version": toolkit_version(),
            "sources": {str(p): file_sha256(p) for p in sources}, **extra}
