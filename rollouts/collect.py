"""Collect scripted-expert demonstrations into LIBERO-format HDF5 files (or LeRobotDataset v3
directories, ``fmt="lerobot"``).

One file per (task, style), as LIBERO keeps one file per task. Episode i of a file uses seed
`seed + i` for both the initial state and the expert's noise, so a file is reproducible.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from rollouts import tasks as T
from rollouts.datasets import DatasetError, EpisodeRecord, open_demos, write_demos
from rollouts.env import TabletopEnv
from rollouts.experts import perturbation_for_version, run_expert
from rollouts.lerobot_format import write_lerobot
from vla_steer.files import RunMismatchError, read_json_object, write_json_atomic

SUITE_EPISODES = 30  # per (task, style) in the default training suite
SUITE_IMAGE_SIZE = 64  # the tiny VLA's input size; keeps the suite at a few hundred MB
CONTROL_FREQ = 20  # env steps per second (a v3 dataset's fps)
SUITE_PERTURB_FRACTION = 0.5  # half the suite's episodes carry recovery pushes (policy training data)
#: Bumped whenever the scripted experts or their perturbations change what a seed produces, so a
#: resumed collection never mixes files of two experts. 2: open_drawer's widened grasp region and
#: handle misses (rollouts.experts.HandleMiss); 3: misses from behind onto the bar, after which
#: the expert starts over from its approach; 4 (only on request, not the default): knob-cap
#: landings and missed bowl grasps too (rollouts.experts.KnobMiss, BowlMiss; its drawer files equal
#: version 3's; benchmarks/RESULTS.md, "Knob and bowl misses", measures what they do to a policy).
#: Files without the field are version 1. Versions 3 and 4 can be collected.
EXPERT_VERSION = 3
COLLECTABLE_VERSIONS = (3, 4)


@dataclass(frozen=True)
class CollectJob:
    task: str
    style: str
    episodes: int
    seed: int
    out: Path
    image_size: int = 128
    perturb_fraction: float = 0.0  # share of episodes with recovery pushes (rollouts.experts.Perturbation)
    expert_version: int = EXPERT_VERSION

    def __post_init__(self) -> None:
        T.parse_style(self.style, self.task)  # unknown task or style fails before any work
        if not 0.0 <= self.perturb_fraction <= 1.0:
            raise ValueError(f"perturb_fraction must be in [0, 1], got {self.perturb_fraction}")
        if self.expert_version not in COLLECTABLE_VERSIONS:
            raise ValueError(f"expert_version must be one of {COLLECTABLE_VERSIONS}, got {self.expert_version!r}")

    def perturbation_for(self, seed: int):
        """The episode's Perturbation or None; drawn from its seed, so reruns agree."""
        chosen = np.random.default_rng([seed, 13]).random() < self.perturb_fraction
        return perturbation_for_version(self.expert_version) if chosen else None

    @property
    def instruction(self) -> str:
        return T.instruction_for(self.task, self.style)


def suite_jobs(
    out_dir: Path,
    episodes: int = SUITE_EPISODES,
    seed: int = 0,
    image_size: int = SUITE_IMAGE_SIZE,
    perturb_fraction: float = SUITE_PERTURB_FRACTION,
    expert_version: int = EXPERT_VERSION,
) -> list[CollectJob]:
    """The default training suite: every task at every speed, bowl tasks also at both heights."""
    jobs = []
    for task in T.TASKS:
        styles = ["", *T.SPEEDS] + (list(T.HEIGHTS) if T.get_task(task).has_height_style else [])
        for style in styles:
            name = f"{task}_{style or 'default'}.hdf5"
            job_seed = seed + 10_000 * (len(jobs) + 1)  # distinct initial states per file
            jobs.append(
                CollectJob(
                    task, style, episodes, job_seed, out_dir / name, image_size, perturb_fraction, expert_version
                )
            )
    return jobs


def _episode_record(env, task: str, style: str, seed: int, perturbation=None):
    """Run one expert episode, recording LIBERO's per-step arrays (observation before each action)."""
    steps: dict[str, list] = {k: [] for k in ("states", "robot_states", "agent", "wrist", "eef", "grip", "joints")}

    def record(obs, action):
        steps["states"].append(env.get_sim_state())
        steps["robot_states"].append(obs["robot_states"])
        steps["agent"].append(obs["agentview_image"])
        steps["wrist"].append(obs["robot0_eye_in_hand_image"])
        steps["eef"].append(obs["robot0_eef_pos"])
        steps["grip"].append(obs["robot0_gripper_qpos"])
        steps["joints"].append(obs["robot0_joint_pos"])

    result = run_expert(env, seed, on_step=record, perturbation=perturbation)
    n = result.length
    eef = np.array(steps["eef"])
    ori = np.zeros((n, 3))  # axis-angle of the world-aligned gripper frame
    rewards = np.zeros(n)
    dones = np.zeros(n, dtype=np.uint8)
    rewards[-1], dones[-1] = float(result.success), 1
    states = np.array(steps["states"])
    return EpisodeRecord(
        task=task,
        style=style,
        instruction=env.instruction,
        seed=seed,
        success=result.success,
        actions=result.actions.astype(np.float64),
        states=states,
        robot_states=np.array(steps["robot_states"]),
        rewards=rewards,
        dones=dones,
        init_state=states[0].copy(),
        model_file=env.model_xml,
        perturbed=result.perturbed,
        obs={
            "agentview_rgb": np.array(steps["agent"]),
            "eye_in_hand_rgb": np.array(steps["wrist"]),
            "ee_pos": eef,
            "ee_ori": ori,
            "ee_states": np.concatenate([eef, ori], axis=1),
            "gripper_states": np.array(steps["grip"]),
            "joint_states": np.array(steps["joints"]),
        },
    )


def env_args_for(job: CollectJob) -> dict:
    return {
        "type": 1,
        "env_name": "vla_steer/Tabletop-v0",
        "problem_name": job.task,
        "env_kwargs": {
            "task": job.task,
            "style": job.style,
            "image_size": job.image_size,
            "control_freq": CONTROL_FREQ,
            "camera_names": ["agentview", "robot0_eye_in_hand"],
        },
    }


def collect(
    job: CollectJob, progress: Callable[[], object] | None = None, only_successes: bool = False, fmt: str = "hdf5"
) -> Path:
    """Write `job.episodes` expert episodes to `job.out` (atomically): a LIBERO-format HDF5 file,
    or with ``fmt="lerobot"`` a LeRobotDataset v3 directory (lossless videos)."""
    if fmt not in ("hdf5", "lerobot"):
        raise ValueError(f"fmt must be 'hdf5' or 'lerobot', got {fmt!r}")
    env = TabletopEnv(job.task, job.style, image_size=job.image_size)

    def episodes() -> Iterator:
        written, seed = 0, job.seed
        while written < job.episodes:
            record = _episode_record(env, job.task, job.style, seed, job.perturbation_for(seed))
            seed += 1
            if only_successes and not record.success:
                continue
            written += 1
            yield record

    try:
        job.out.parent.mkdir(parents=True, exist_ok=True)
        problem_info = {
            "problem_name": job.task,
            "domain_name": "vla_steer_tabletop",
            "language_instruction": job.instruction,
        }
        provenance = {
            "seed": job.seed,
            "style": job.style,
            "only_successes": only_successes,
            "perturb_fraction": job.perturb_fraction,
            "expert_version": job.expert_version,
        }
        args = {"env_args": env_args_for(job), "problem_info": problem_info, "progress": progress}
        if fmt == "lerobot":
            return write_lerobot(job.out, episodes(), fps=CONTROL_FREQ, provenance=provenance, **args)
        return write_demos(job.out, episodes(), provenance=provenance, **args)
    finally:
        env.close()


def _collect_in_worker(job: CollectJob) -> tuple[str, int]:
    os.environ.setdefault("MUJOCO_GL", "egl")
    collect(job, only_successes=True)
    return str(job.out), job.episodes


SUITE_MANIFEST = "suite.json"


@dataclass
class SuiteResult:
    """What `collect_suite` did: every file of the suite, those it wrote and those already complete."""

    files: list[Path]
    written: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    manifest: Path | None = None

    def describe(self) -> str:
        return f"{len(self.skipped)} files already complete, wrote {len(self.written)}"


def _recorded(job: CollectJob) -> dict[str, Any] | None:
    """The settings an existing file was collected with, or None if it must be collected (again):
    missing, or unreadable / not a complete LIBERO file (writes are atomic, so that is foreign)."""
    if not job.out.exists():
        return None
    try:
        with open_demos(job.out) as demos:
            demos.validate()
            kwargs = demos.env_args.get("env_kwargs", {})
            made = demos._json_attr("vla_steer_provenance", required=False)
            return {
                "episodes": len(demos),
                "task": kwargs.get("task"),
                "style": kwargs.get("style"),
                "image_size": kwargs.get("image_size"),
                "seed": made.get("seed"),
                "perturb_fraction": made.get("perturb_fraction"),
                "only_successes": made.get("only_successes"),
                "expert_version": made.get("expert_version", 1),
            }
    except DatasetError:
        return None


def _wanted(job: CollectJob) -> dict[str, Any]:
    return {
        "episodes": job.episodes,
        "task": job.task,
        "style": job.style,
        "image_size": job.image_size,
        "seed": job.seed,
        "perturb_fraction": job.perturb_fraction,
        "only_successes": True,
        "expert_version": job.expert_version,
    }


def _check_manifest(out_dir: Path, manifest: dict[str, Any]) -> None:
    """A suite directory holds one suite: its suite.json must agree with this run's settings."""
    path = out_dir / SUITE_MANIFEST
    if not path.is_file():
        return
    existing = read_json_object(path, RunMismatchError, "pass --overwrite to collect the suite again")
    for key in ("episodes_per_file", "seed", "image_size", "perturb_fraction", "expert_version"):
        if existing.get(key, 1 if key == "expert_version" else "(not recorded)") != manifest[key]:
            raise RunMismatchError(
                f"{path}: this directory holds a suite collected with {key} "
                f"{existing.get(key, '(not recorded)')!r}, this run asks for {manifest[key]!r}; "
                "pass --overwrite to collect it again, or use another --out"
            )


def collect_suite(
    out_dir: Path,
    episodes: int = SUITE_EPISODES,
    seed: int = 0,
    workers: int = 2,
    image_size: int = SUITE_IMAGE_SIZE,
    quiet: bool = False,
    perturb_fraction: float = SUITE_PERTURB_FRACTION,
    overwrite: bool = False,
    expert_version: int = EXPERT_VERSION,
) -> SuiteResult:
    """Collect the default suite with a process pool; files already complete are kept (resume).

    A file is kept only if it was collected with this run's settings (episodes, image size, seed,
    perturbation share, task, style); a file or suite.json with others raises RunMismatchError
    naming the file and key, unless ``overwrite`` (collect every file again).
    """
    from multiprocessing import get_context

    from tqdm import tqdm

    out_dir = Path(out_dir)
    jobs = suite_jobs(out_dir, episodes, seed, image_size, perturb_fraction, expert_version)
    manifest = {
        "episodes_per_file": episodes,
        "seed": seed,
        "image_size": image_size,
        "perturb_fraction": perturb_fraction,
        "expert_version": expert_version,
        "files": [
            {"file": j.out.name, "task": j.task, "style": j.style, "seed": j.seed, "instruction": j.instruction}
            for j in jobs
        ],
    }
    if not overwrite:
        _check_manifest(out_dir, manifest)
    todo = []
    for job in jobs:
        recorded = None if overwrite else _recorded(job)
        if recorded is None:
            todo.append(job)
            continue
        for key, value in _wanted(job).items():
            if recorded[key] != value:
                raise RunMismatchError(
                    f"{job.out}: collected with {key} {recorded[key]!r}, this run asks for {value!r}; pass "
                    "--overwrite to collect the suite again, or use another --out"
                )
    bar = tqdm(
        total=sum(j.episodes for j in jobs),
        initial=sum(j.episodes for j in jobs if j not in todo),
        desc="collect suite",
        unit="ep",
        disable=quiet,
    )
    if todo:  # a rerun with every file complete starts no workers
        with get_context("spawn").Pool(max(1, min(workers, len(todo)))) as pool:
            for path, n in pool.imap_unordered(_collect_in_worker, todo):
                bar.update(n)
                bar.set_postfix_str(Path(path).name)
    bar.close()
    path = write_json_atomic(out_dir / SUITE_MANIFEST, manifest)
    return SuiteResult([j.out for j in jobs], [j.out for j in todo], [j.out for j in jobs if j not in todo], path)
