"""Frames to capture: :class:`Frame`, and the readers that yield them from LIBERO demos
(:func:`demo_files`, :func:`demo_frames`) or a text corpus (:func:`text_frames`)."""
from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from interp.activations.store import _error


@dataclass(frozen=True)
class Frame:
    """One forward pass to capture: where it comes from, and the model's inputs."""

    episode: int
    step: int
    task: str
    instruction: str
    observation: Mapping[str, Any] | None = None


def demo_files(path: Path | str) -> list[Path]:
    """A LIBERO HDF5 file, or the ``*.hdf5`` / ``*.h5`` files of a directory, sorted."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix in (".hdf5", ".h5") and p.is_file())
        if not files:
            raise _error(path, None, "directory holds no .hdf5/.h5 demo files")
        return files
    if not path.is_file():
        raise _error(path, None, "not found; expected a LIBERO-format HDF5 file or a directory of them")
    return [path]


def demo_frames(path: Path | str, stride: int = 1, shard: tuple[int, int] | None = None) -> Iterator[Frame]:
    """Every ``stride``-th step of every demo, with env-named observations (upright images).

    Episode ids count demos in file order (sorted files, then demo order), so they are stable
    across runs and a resumed collection skips exactly what was committed. ``shard=(k, n)`` keeps
    the episodes with id % n == k (their images are never read by the other shards)."""
    from rollouts.datasets import open_demos

    episode = 0
    for file in demo_files(path):
        with open_demos(file) as demos:
            for demo in demos:
                if shard is None or episode % shard[1] == shard[0]:
                    yield from _demo_steps(demo, episode, stride)
                episode += 1


def _demo_steps(demo: Any, episode: int, stride: int) -> Iterator[Frame]:
    agentview = demo.images("agentview_rgb", upright=True)
    eye = demo.images("eye_in_hand_rgb", upright=True) if "eye_in_hand_rgb" in demo.obs_keys else None
    states = demo.robot_states
    task = demo.task or demo.instruction
    for t in range(0, len(demo), stride):
        obs = {"agentview_image": agentview[t], "robot_states": states[t]}
        if eye is not None:
            obs["robot0_eye_in_hand_image"] = eye[t]
        yield Frame(episode, t, task, demo.instruction, obs)


def text_frames(path: Path | str, shard: tuple[int, int] | None = None) -> Iterator[Frame]:
    """One frame per non-empty line of a text corpus (episode = line number, step 0)."""
    path = Path(path)
    if not path.is_file():
        raise _error(path, None, "text corpus not found; expected a UTF-8 file with one sequence per line")
    with open(path, encoding="utf-8") as f:
        for line_no, line in enumerate(f):
            text = line.strip()
            if text and (shard is None or line_no % shard[1] == shard[0]):
                yield Frame(line_no, 0, "text", text, None)
