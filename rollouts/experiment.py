"""Steering experiments: conditions x tasks x episodes with paired seeds, in parallel, resumable.

A YAML spec names a model, tasks, episodes and conditions; every condition expands into grid
points (alpha x cluster size ...). Episode i of a task starts from seed `seed + i` under EVERY
point, so any two conditions are compared pair by pair. Workers are processes that each load the
model once; the main process is the only writer of `episodes.jsonl`, which makes resuming safe:
finished (point, task, style, episode) keys are skipped.
"""
from __future__ import annotations

import itertools
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rollouts import tasks as T
from rollouts.runner import EPISODES_FILE, read_episodes
from steering.errors import VlaSteerError

SPEC_KEYS = {"model", "env", "tasks", "styles", "episodes", "seed", "max_steps", "conditions", "gifs",
             "image_size", "name"}
CONDITION_KEYS = {
    "unsteered": {"name", "type"},
    "neurons": {"name", "type", "clusters", "alpha", "sizes", "positions", "phase"},
    "random_neurons": {"name", "type", "clusters", "alpha", "sizes", "positions", "phase", "seed"},
    "vector": {"name", "type", "vectors", "method", "alpha", "layer", "positions", "phase"},
    "sae_feature": {"name", "type", "sae", "feature", "value", "layer", "positions", "phase"},
}


class SpecError(VlaSteerError):
    """An experiment spec with an unknown key, condition type or value."""


@dataclass(frozen=True)
class GridPoint:
    """One concrete condition: its type and the parameters that define the intervention."""

    condition: str
    type: str
    params: tuple[tuple[str, Any], ...] = ()

    @property
    def id(self) -> str:
        if not self.params:
            return self.condition
        return self.condition + "@" + ",".join(f"{k}={v}" for k, v in self.params if k in _GRID_KEYS)

    def param(self, key: str, default: Any = None) -> Any:
        return dict(self.params).get(key, default)


_GRID_KEYS = ("alpha", "size", "value")


@dataclass
class ExperimentSpec:
    model: str
    tasks: list[str]
    conditions: list[dict]
    env: str = "tabletop"
    styles: list[str] = field(default_factory=lambda: [""])
    episodes: int = 10
    seed: int = 0
    max_steps: int = 400
    gifs: int = 2
    image_size: int | None = None
    name: str = "experiment"
    base_dir: str = "."             # relative paths in the spec resolve against the spec's folder

    def grid(self) -> list[GridPoint]:
        return [point for condition in self.conditions for point in expand_condition(condition)]

    def resolve(self, path: str) -> str:
        p = Path(path)
        return str(p if p.is_absolute() or path in ("random", "expert") else Path(self.base_dir) / p)


def load_spec(path: Path | str) -> ExperimentSpec:
    import yaml

    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise SpecError(f"experiment spec not found: {path}") from None
    except yaml.YAMLError as err:
        raise SpecError(f"{path}: not valid YAML ({err})") from None
    return parse_spec(raw, path)


def parse_spec(raw: Any, source: Path | str = "<spec>") -> ExperimentSpec:
    if not isinstance(raw, dict):
        raise SpecError(f"{source}: expected a mapping with keys {sorted(SPEC_KEYS)}")
    _check_keys(raw, SPEC_KEYS, f"{source}")
    for key in ("model", "tasks", "conditions"):
        if key not in raw:
            raise SpecError(f"{source}: missing key {key!r}")
    tasks = [raw["tasks"]] if isinstance(raw["tasks"], str) else list(raw["tasks"])
    styles = [s or "" for s in raw.get("styles", [""])]
    if raw.get("env", "tabletop") == "tabletop":
        for task, style in itertools.product(tasks, styles):
            T.parse_style(style, task)
    spec = ExperimentSpec(model=str(raw["model"]), tasks=tasks, conditions=list(raw["conditions"]),
                          env=raw.get("env", "tabletop"), styles=styles,
                          episodes=int(raw.get("episodes", 10)), seed=int(raw.get("seed", 0)),
                          max_steps=int(raw.get("max_steps", 400)), gifs=int(raw.get("gifs", 2)),
                          image_size=raw.get("image_size"), name=raw.get("name", Path(str(source)).stem),
                          base_dir=str(Path(str(source)).parent))
    names = [point.id for point in spec.grid()]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise SpecError(f"{source}: condition points must be unique, repeated: {', '.join(duplicates)}")
    return spec


def _check_keys(mapping: dict, valid: set[str], where: str) -> None:
    unknown = sorted(set(mapping) - valid)
    if unknown:
        raise SpecError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; valid keys: {', '.join(sorted(valid))}")


def expand_condition(condition: dict) -> list[GridPoint]:
    """A condition with lists of alpha / sizes / values -> one GridPoint per combination."""
    if not isinstance(condition, dict) or "type" not in condition:
        raise SpecError(f"condition {condition!r}: expected a mapping with a 'type' "
                        f"(one of {', '.join(CONDITION_KEYS)})")
    kind = condition["type"]
    if kind not in CONDITION_KEYS:
        raise SpecError(f"condition {condition.get('name', kind)!r}: unknown type {kind!r}; "
                        f"valid types: {', '.join(CONDITION_KEYS)}")
    _check_keys(condition, CONDITION_KEYS[kind], f"condition {condition.get('name', kind)!r}")
    name = str(condition.get("name", kind))
    fixed = {k: v for k, v in condition.items() if k not in ("name", "type", "alpha", "sizes", "value")}
    axes = {"alpha": condition.get("alpha"), "size": condition.get("sizes"), "value": condition.get("value")}
    axes = {k: (v if isinstance(v, list) else [v]) for k, v in axes.items() if v is not None}
    points = []
    for combo in itertools.product(*axes.values()) if axes else [()]:
        params = {**fixed, **dict(zip(axes, combo))}
        points.append(GridPoint(name, kind, tuple(sorted(params.items()))))
    return points


# ----- execution -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeJob:
    point: GridPoint
    task: str
    style: str
    episode: int
    seed: int

    @property
    def key(self) -> tuple[str, str, str, int]:
        return (self.point.id, self.task, self.style, self.episode)


def jobs_for(spec: ExperimentSpec) -> list[EpisodeJob]:
    return [EpisodeJob(point, task, style, i, spec.seed + i)
            for point in spec.grid() for task in spec.tasks for style in spec.styles
            for i in range(spec.episodes)]


def pending_jobs(spec: ExperimentSpec, out_dir: Path) -> list[EpisodeJob]:
    done = {(e["condition"], e["task"], e["style"], e["episode"]) for e in read_episodes(out_dir)}
    return [job for job in jobs_for(spec) if job.key not in done]


_WORKER: dict[str, Any] = {}


def _init_worker(spec: ExperimentSpec) -> None:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    _one_torch_thread()
    _WORKER["spec"] = spec
    _WORKER["policy"] = load_policy(spec.resolve(spec.model), spec.seed)
    _WORKER["envs"] = {}


def _one_torch_thread() -> None:
    """Batch-1 policies gain nothing from intra-op threads, and several workers (plus MuJoCo's
    renderer) oversubscribe the cores badly; one thread per worker is the fast setting."""
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(1)


def _run_job(job: EpisodeJob) -> dict:
    from rollouts.runner import run_episode

    spec, policy = _WORKER["spec"], _WORKER["policy"]
    env = _env_for(spec, policy, job.task, job.style)
    keep_frames = job.episode < spec.gifs
    try:
        with condition_context(policy, job.point, spec):
            record = run_episode(policy, env, job.seed, env.instruction, keep_frames=keep_frames)
    except VlaSteerError as err:                  # an intervention that cannot be applied
        record = {"seed": job.seed, "success": None, "length": 0, "error": f"{type(err).__name__}: {err}",
                  "actions": [], "eef_positions": [], "metrics": None}
    return {"condition": job.point.id, "condition_name": job.point.condition, "condition_type": job.point.type,
            "params": dict(job.point.params), "task": job.task, "style": job.style, "episode": job.episode,
            "instruction": env.instruction, **record}


def _env_for(spec: ExperimentSpec, policy: Any, task: str, style: str):
    from rollouts.runner import make_env

    key = (task, style)
    if key not in _WORKER["envs"]:
        size = spec.image_size or getattr(policy, "image_size", 128)
        _WORKER["envs"][key] = make_env(spec.env, task, style, size, spec.max_steps)
    return _WORKER["envs"][key]


def condition_context(policy: Any, point: GridPoint, spec: ExperimentSpec):
    """The intervention a grid point stands for, as a context manager around one episode."""
    from contextlib import nullcontext

    if point.type == "unsteered":
        return nullcontext()
    from steering.interventions import condition_intervention

    return condition_intervention(policy, point, spec.resolve)


def load_policy(model: str, seed: int = 0):
    """'random', 'expert', or a model directory (any adapter)."""
    if model == "random":
        from rollouts.runner import RandomPolicy

        return RandomPolicy(seed)
    if model == "expert":
        from rollouts.experts import ExpertPolicy

        return ExpertPolicy()
    from interp.adapters.inspect import load_adapter

    return load_adapter(Path(model))


def run_experiment(spec: ExperimentSpec, out_dir: Path | str, workers: int = 1, quiet: bool = False,
                   executor: str = "local", address: str | None = None) -> dict:
    """Run every pending episode on the chosen executor; returns the summary (also summary.json)."""
    from tqdm import tqdm

    from steering.executors import make_executor

    out_dir = Path(out_dir)
    _check_or_write_spec(out_dir, spec)
    todo = pending_jobs(spec, out_dir)
    total = len(jobs_for(spec))
    bar = tqdm(total=total, initial=total - len(todo), desc=f"experiment {spec.name}", unit="ep", disable=quiet)
    try:
        with open(out_dir / EPISODES_FILE, "a") as sink:
            runner = make_executor(executor, workers, address)
            for record in runner.map_unordered(_init_worker, (spec,), _run_job, todo):
                _save_gif(out_dir, record)
                sink.write(json.dumps(record) + "\n")
                sink.flush()
                bar.update(1)
    finally:
        bar.close()
    return write_summary(out_dir)


def write_summary(out_dir: Path | str) -> dict:
    from rollouts.metrics import summarize_experiment
    from steering.files import write_json_atomic

    summary = summarize_experiment(list(read_episodes(out_dir)))
    write_json_atomic(Path(out_dir) / "summary.json", summary)
    return summary


def _close_worker() -> None:
    for env in _WORKER.get("envs", {}).values():
        env.close()
    _WORKER.clear()


def _save_gif(out_dir: Path, record: dict) -> None:
    frames = record.pop("_frames", None)
    if frames:
        from rollouts.media import write_gif

        safe = record["condition"].replace("/", "_").replace("@", "_").replace(",", "_").replace("=", "")
        write_gif(frames, out_dir / "gifs" / safe / f"{record['task']}_{record['style'] or 'default'}_"
                  f"{record['episode']:03d}.gif", fps=20, scale=2)


def _check_or_write_spec(out_dir: Path, spec: ExperimentSpec) -> None:
    from steering.files import write_json_atomic

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "spec.json"
    wanted = {k: v for k, v in asdict(spec).items() if k not in ("episodes", "gifs", "base_dir")}
    if path.exists():
        existing = {k: v for k, v in json.loads(path.read_text()).items() if k not in ("episodes", "gifs", "base_dir")}
        if existing != wanted:
            changed = sorted(k for k in set(existing) | set(wanted) if existing.get(k) != wanted.get(k))
            raise SpecError(f"{path}: this run directory holds a different experiment (differs in "
                            f"{', '.join(changed)}); use another --out or delete it")
    write_json_atomic(path, asdict(spec))
