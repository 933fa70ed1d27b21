"""Convert demonstrations between LIBERO-format HDF5 and LeRobotDataset v3, either way.

HDF5 -> v3 -> HDF5 gives back the same arrays (lossless video by default): every LIBERO array
travels as a v3 feature and the episode metadata in ``meta/vla_steer.json``. v3 -> HDF5 of a
dataset that this toolkit did not write needs LIBERO's arrays, which such a dataset lacks: the
conversion is refused, naming the first missing array (read such a dataset directly as
``--demos`` instead).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from rollouts.datasets import LEROBOT_V3, open_demos, source_format, write_demos
from rollouts.demo_schema import LIBERO_IMAGE_KEYS, LIBERO_OBS_KEYS, EpisodeRecord, dataset_error
from rollouts.lerobot_format import write_lerobot

FORMATS = ("hdf5", "lerobot")
DEFAULT_FPS = 20  # the embedded scene's control rate


def demo_record(demo: Any, source: Path | str) -> EpisodeRecord:
    """One stored episode (HDF5 ``Demo`` or v3 ``LeRobotEpisode`` of ``source``) as the record its
    writer took."""
    missing = [k for k in LIBERO_OBS_KEYS if k not in demo.obs_keys]
    if missing:
        raise dataset_error(
            source,
            demo.name,
            missing[0],
            f"missing; converting needs every LIBERO observation ({', '.join(missing)} absent)",
        )
    obs = {k: demo.images(k, upright=True) if k in LIBERO_IMAGE_KEYS else demo.obs(k) for k in LIBERO_OBS_KEYS}
    return EpisodeRecord(
        task=demo.task or "",
        style=demo.style or "",
        instruction=demo.instruction,
        seed=-1 if demo.seed is None else int(demo.seed),
        success=bool(demo.success),
        actions=demo.actions,
        states=demo.states,
        robot_states=demo.robot_states,
        rewards=demo.rewards,
        dones=demo.dones,
        init_state=demo.init_state,
        model_file=demo.model_file or "",
        obs=obs,
        perturbed=demo.perturbed,
    )


def convert(
    source: Path | str,
    out: Path | str,
    to: str | None = None,
    *,
    codec: str = "lossless",
    progress: Callable[[], object] | None = None,
) -> Path:
    """Write the episodes of ``source`` (either format) to ``out`` in the other format (or ``to``:
    ``hdf5`` / ``lerobot``), atomically."""
    to = to or ("hdf5" if source_format(source) == LEROBOT_V3 else "lerobot")
    if to not in FORMATS:
        raise dataset_error(out, None, "format", f"is {to!r}; expected one of {list(FORMATS)}")
    with open_demos(source) as demos:
        env_args, problem_info = demos.env_args, dict(demos.problem_info)
        problem_info.setdefault("language_instruction", demos.instruction)
        provenance = {"converted_from": str(source)}

        def records() -> Iterator[EpisodeRecord]:
            for demo in demos:
                yield demo_record(demo, source)

        if to == "hdf5":
            return write_demos(
                out, records(), env_args=env_args, problem_info=problem_info, progress=progress, provenance=provenance
            )
        fps = int(env_args.get("env_kwargs", {}).get("control_freq", DEFAULT_FPS))
        return write_lerobot(
            out,
            records(),
            fps=fps,
            env_args=env_args,
            problem_info=problem_info,
            codec=codec,
            progress=progress,
            provenance=provenance,
        )
