"""Closed-loop evaluation: seeded episodes of any policy in the tabletop env.

A policy is anything with `act(observation, instruction) -> 7-D action` (every adapter of
`interp.adapters`, the random baseline below, the scripted expert); an optional `reset()` is
called before each episode, an optional `bind_env(env, seed)` after it (for policies that read
the simulator), and an optional `image_size` attribute sets the cameras' resolution. Episode i uses seed
`seed + i`, so two policies evaluated with the same seed start from the same states.

Results stream into `episodes.jsonl` (one line per finished episode, flushed), so an interrupted
run resumes where it stopped; a crashed episode is recorded with its error and counted apart.
"""
from __future__ import annotations

import json
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator, Protocol

import numpy as np

from rollouts import tasks as T
from rollouts.metrics import episode_metrics, summarize
from steering.errors import VlaSteerError
from steering.files import write_json_atomic

EPISODES_FILE = "episodes.jsonl"


class Policy(Protocol):
    def act(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray: ...


class RandomPolicy:
    """Uniform random actions: the floor any trained policy must clear."""

    def __init__(self, seed: int = 0):
        self.seed, self.rng = seed, np.random.default_rng(seed)

    def bind_env(self, env, seed: int) -> None:
        # Reseed per episode: the same episode gets the same actions in any worker, in any order.
        self.rng = np.random.default_rng([self.seed, seed])

    def act(self, observation: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=7)


@dataclass(frozen=True)
class EvalConfig:
    task: str
    style: str = ""
    episodes: int = 50
    seed: int = 0
    max_steps: int | None = 400   # None: the env's own (LIBERO: per suite)
    image_size: int = 128
    gifs: int = 0                 # save a GIF of the first `gifs` episodes
    env: str = "tabletop"         # or "libero:<suite>[:<task>]"

    def __post_init__(self) -> None:
        if self.env == "tabletop":
            T.parse_style(self.style, self.task)


def make_env(env: str, task: str, style: str = "", image_size: int = 128, max_steps: int | None = None):
    """The embedded tabletop scene, or a real LIBERO task (optional extra)."""
    if env == "tabletop":
        from rollouts.env import DEFAULT_MAX_STEPS, TabletopEnv

        return TabletopEnv(task, style, image_size=image_size, max_steps=max_steps or DEFAULT_MAX_STEPS)
    from rollouts.libero import LiberoEnv, parse_env_name

    suite, libero_task = parse_env_name(env, task)
    return LiberoEnv(suite, libero_task, image_size=image_size, max_steps=max_steps)


def run_episode(policy: Policy, env, seed: int, instruction: str, keep_frames: bool = False) -> dict[str, Any]:
    """One closed-loop episode; exceptions inside it are caught and recorded, never scored."""
    actions: list[np.ndarray] = []
    positions: list[np.ndarray] = []
    frames: list[np.ndarray] = []
    success, error = False, None
    try:
        if hasattr(policy, "reset"):
            policy.reset()
        obs, _ = env.reset(seed=seed)
        if hasattr(policy, "bind_env"):          # privileged policies (the scripted expert)
            policy.bind_env(env, seed)
        positions.append(env.eef_pos())
        for _ in range(env.max_steps):
            if keep_frames:
                frames.append(obs["agentview_image"])
            action = np.asarray(policy.act(obs, instruction), dtype=np.float64).reshape(7)
            obs, _, success, truncated, _ = env.step(action)
            actions.append(action)
            positions.append(env.eef_pos())
            if success or truncated:
                break
    except Exception as exc:  # a crash is data about the policy, not a failure of the run
        error = f"{type(exc).__name__}: {exc}"
        traceback_text = traceback.format_exc(limit=4)
    record: dict[str, Any] = {
        "seed": seed, "success": None if error else bool(success), "length": len(actions), "error": error,
        "actions": np.round(np.array(actions), 5).tolist(),
        "eef_positions": np.round(np.array(positions), 5).tolist(),
        "metrics": episode_metrics(np.array(positions).reshape(-1, 3), np.array(actions).reshape(-1, 7))
        if len(positions) > 1 else None,
    }
    if error:
        record["traceback"] = traceback_text
    if keep_frames:
        record["_frames"] = frames
    return record


def evaluate(policy: Policy, config: EvalConfig, out_dir: Path | str, quiet: bool = False) -> dict:
    """Run `config.episodes` episodes into out_dir (episodes.jsonl, summary.json, gifs/); resumable."""
    from tqdm import tqdm

    from rollouts.media import write_gif

    out_dir = Path(out_dir)
    _check_or_write_config(out_dir, config, policy)
    _drop_torn_tail(out_dir / EPISODES_FILE)
    done = {r["episode"]: r for r in read_episodes(out_dir)}
    env = make_env(config.env, config.task, config.style, getattr(policy, "image_size", config.image_size),
                   config.max_steps)
    bar = tqdm(total=config.episodes, initial=len(done), desc=f"evaluate {config.task}", unit="ep", disable=quiet)
    try:
        with open(out_dir / EPISODES_FILE, "a") as sink:
            for i in range(config.episodes):
                if i in done:
                    continue
                record = run_episode(policy, env, config.seed + i, env.instruction, keep_frames=i < config.gifs)
                frames = record.pop("_frames", None)
                if frames:
                    write_gif(frames, out_dir / "gifs" / f"episode_{i:03d}.gif", fps=20, scale=2)
                record = {"episode": i, "task": config.task, "style": config.style,
                          "instruction": env.instruction, **record}
                sink.write(json.dumps(record) + "\n")
                sink.flush()
                done[i] = record
                bar.update(1)
                bar.set_postfix(success=f"{np.mean([bool(r['success']) for r in done.values()]):.2f}")
    finally:
        bar.close()
        env.close()
    summary = summarize([done[i] for i in sorted(done)], seed=config.seed)
    summary.update({"task": config.task, "style": config.style, "env": config.env})
    write_json_atomic(out_dir / "summary.json", summary)
    return summary


def read_episodes(out_dir: Path | str) -> Iterator[dict]:
    """Finished episodes of a run; a torn last line (the run was killed mid-write) is skipped."""
    path = Path(out_dir) / EPISODES_FILE
    if not path.exists():
        return
    lines = path.read_text().splitlines()
    for number, line in enumerate(lines, 1):
        try:
            yield json.loads(line)
        except json.JSONDecodeError:
            if number != len(lines):
                raise VlaSteerError(f"{path}: line {number} is not valid JSON (expected one episode per line)")


def _drop_torn_tail(path: Path) -> None:
    """Cut a half-written last line (the run was killed mid-write) before appending after it."""
    if not path.exists():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


def _check_or_write_config(out_dir: Path, config: EvalConfig, policy: Policy) -> None:
    """A run directory belongs to one config (more episodes may be added): mixing would corrupt it."""
    wanted = {**asdict(config), "policy": _policy_name(policy)}
    path = out_dir / "config.json"
    if path.exists():
        existing = json.loads(path.read_text())
        changed = sorted(k for k in set(existing) | set(wanted)
                         if k not in ("gifs", "episodes") and existing.get(k) != wanted.get(k))
        if changed:
            raise VlaSteerError(f"{path}: this run directory holds a different evaluation "
                                f"(differs in {', '.join(changed)}); use another --out or delete it")
        return
    write_json_atomic(path, wanted)


def _policy_name(policy: Policy) -> str:
    return getattr(policy, "name", None) or type(policy).__name__
