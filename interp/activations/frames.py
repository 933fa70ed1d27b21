"""Frames to capture: :class:`Frame`, and the readers that yield them from demonstrations (LIBERO
HDF5 or LeRobotDataset v3) (:func:`demo_frames`, over the files :func:`rollouts.datasets.demo_files` lists) or a
text corpus (:func:`text_frames`)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from interp.activations.store import _error
from rollouts.datasets import demo_files, open_demos


@dataclass(frozen=True)
class Frame:
    """One forward pass to capture: where it comes from, and the model's inputs."""

    episode: int
    step: int
    task: str
    instruction: str
    observation: Mapping[str, Any] | None = None
    source: str = ""  # the demonstrations source (file, or v3 source as given); "" for text
    source_episode: int = -1  # v3 episode_index, or N of the HDF5 demo key demo_N


def demo_frames(path: Path | str, stride: int = 1, shard: tuple[int, int] | None = None) -> Iterator[Frame]:
    """Every ``stride``-th step of every demonstration, with the env's observations
    (:meth:`rollouts.datasets.Demo.observations`).

    Episode ids count demonstrations in file order (sorted files, then their order), so they are stable
    across runs and a resumed collection skips exactly what was committed. ``shard=(k, n)`` keeps
    the episodes with id % n == k (their images are never read by the other shards)."""
    episode = 0
    for file in demo_files(path):
        with open_demos(file) as demos:
            for demo in demos:
                if shard is None or episode % shard[1] == shard[0]:
                    yield from _demonstration_frames(demo, episode, stride, str(file))
                episode += 1


def _demonstration_frames(demo: Any, episode: int, stride: int, source: str) -> Iterator[Frame]:
    steps = slice(0, len(demo), stride)
    task = demo.task or demo.instruction
    for t, obs in zip(range(len(demo))[steps], demo.observations(steps)):
        yield Frame(episode, t, task, demo.instruction, obs, source, demo.episode_index)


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
