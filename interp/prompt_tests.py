"""Prompt and injection tests in closed loop, as the Action Atlas study runs them.

Does the policy do what its instruction says, or what the scene suggests? Every episode runs in a
**scene** task's env (its initial state and success predicate) under one prompt condition:

    ``own``     the scene task's instruction (the reference)
    ``null``    the empty instruction (``<s>`` only: no instruction positions at all)
    ``wrong``   a **source** task's instruction instead of the scene's
    ``inject``  the scene's own instruction, with the residual stream after block ``layer`` at one
                position kind (instruction / image / state) replaced, at every step's prefill, by
                the activation recorded at the same step of the source task's own episode with the
                same seed (the source's last step once its episode has ended). ``site="kv"``
                replaces instead the keys and values of every block in ``layers`` at those
                positions: on a flow-matching policy (pi0.5) the knowledge expert's KV cache that
                every denoising step of the action expert reads, at each plan (the prefix pass).
                Instructions differ
                in length: the last k = min(n_source, n_scene) words are replaced (the cell records
                k), so a shorter source leaves the scene's first words in place; image and state
                positions always match one to one

All conditions share seeds ``seed .. seed + N - 1`` (paired). Every scene shares one layout per
seed: drawer, stove knob, bowl, plate and distractor are always there, objects and arm start are
drawn from one stream (only the drawer and knob differ by task), so another task's goal is a real
option in each scene, as in LIBERO-goal.

Measures per cell (scene x condition)
    ``success``      the scene task's goal (Wilson 95 % interval); paired with ``own`` by McNemar
    ``source_goal``  the source task's goal reached at any step, over the episodes where it did not
                     already hold at reset (close_drawer's goal holds in every closed-drawer scene,
                     so it is not checkable there); Wilson interval
    ``alignment``    the Action Atlas question, "did the robot follow the source task's path?":
                     i = d_scene / (d_source + d_scene), with d_X the DTW distance (below) of the
                     episode's end-effector path to task X's reference path under the same seed;
                     1 = on the source's path, 0 = on the scene's, 0.5 = equidistant. Mean with a
                     bootstrap interval; ``aligned_to_source`` = share with d_source < d_scene (Wilson)

Why DTW to the scripted expert's path: it is defined for every task pair (a target-distance
measure is not: open and close drawer share the handle, on and off share the knob), DTW ignores
speed, so a slow policy is not penalised for its pace, and the expert solves every task for every
seed, so a reference does not vanish where the policy fails. The policy's own-prompt episodes give
a second reference (``alignment_policy``). ``separation`` = DTW between the two references: where it
is small the index cannot tell the tasks apart.

DTW: symmetric step pattern (diagonal steps weigh 2), total cost over ``len(a) + len(b)``: the mean
distance between matched points, in metres (two equal paths offset by d score d).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from interp.adapters.lerobot import PlannedActions
from interp.hooks import Site, hook_sites
from rollouts.batched import EnvPool, EpisodeRequest, LockstepRunner
from rollouts.env import TabletopEnv, task_success
from rollouts.experts import run_expert
from rollouts.metrics import bootstrap_mean_ci, mcnemar_exact, wilson_interval
from rollouts.tasks import get_task, instruction_for
from vla_steer.errors import VlaSteerError
from vla_steer.files import provenance, save_figure, write_json_atomic

FORMAT = "vla-steer-prompt-tests/1"
RESULT_JSON, RESULT_PNG, EPISODES_FILE = "prompt_tests.json", "prompt_tests.png", "episodes.jsonl"
PROMPTS: tuple[str, ...] = ("own", "null", "wrong", "inject")
INJECT_POSITIONS: tuple[str, ...] = ("instruction", "image", "state")
#: What an injection replaces: the residual after block ``layer``, or the keys and values of ``layers``.
INJECT_SITES: tuple[str, ...] = ("resid", "kv")
#: The observation key through which each row's episode reaches the policy wrapper (stripped before the model).
ROW_KEY = "_prompt_test_row"


class PromptTestError(VlaSteerError):
    """A task, prompt, layer or position that the prompt tests cannot run as asked."""


# --------------------------------------------------------------------------------------------
# Conditions
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Condition:
    """One cell: episodes in ``scene``'s env under ``prompt``, from ``source`` (wrong / inject)."""

    scene: str
    prompt: str
    source: str | None = None

    @property
    def label(self) -> str:
        return self.prompt if self.source is None else f"{self.prompt}:{self.source}"

    @property
    def instruction(self) -> str:
        if self.prompt == "null":
            return ""
        return instruction_for(self.source if self.prompt == "wrong" else self.scene)


@dataclass
class PromptTestConfig:
    tasks: Sequence[str]
    episodes: int = 20
    seed: int = 0
    max_steps: int = 200
    prompts: Sequence[str] = ("null", "wrong", "inject")  # "own" always runs: the reference
    layer: int = 0  # inject: after this block
    positions: str = "instruction"  # inject: this position kind
    batch: int = 16
    resamples: int = 2000
    site: str = "resid"  # inject: "resid" (after block ``layer``) or "kv" (keys and values of ``layers``)
    layers: Sequence[int] | None = None  # inject kv: these blocks (None: every block)

    def inject_sites(self, n_layers: int) -> list[Site]:
        """The hook sites an injection replaces."""
        if self.site == "resid":
            return [Site("resid", self.layer)]
        chosen = range(n_layers) if self.layers is None else self.layers
        return [Site(kind, int(layer)) for layer in chosen for kind in ("keys", "values")]

    def check(self, n_layers: int) -> None:
        """PromptTestError naming the first bad task, prompt, layer, position kind or size."""
        for task in self.tasks:
            get_task(task)
        if len(set(self.tasks)) != len(self.tasks) or not self.tasks:
            raise PromptTestError(f"tasks {list(self.tasks)}: expected one or more distinct task names")
        bad = [p for p in self.prompts if p not in PROMPTS]
        if bad:
            raise PromptTestError(f"prompts {list(self.prompts)}: expected some of {', '.join(PROMPTS)}")
        if {"wrong", "inject"} & set(self.prompts) and len(self.tasks) < 2:
            raise PromptTestError(
                f"wrong / inject prompts need a second task to take from; got tasks {list(self.tasks)}"
            )
        if not 0 <= self.layer < n_layers:
            raise PromptTestError(f"inject layer {self.layer}: the model has layers 0..{n_layers - 1}")
        if self.site not in INJECT_SITES:
            raise PromptTestError(f"inject site {self.site!r}: expected one of {', '.join(INJECT_SITES)}")
        bad = [x for x in self.layers or [] if not 0 <= x < n_layers]
        if bad or (self.layers is not None and not self.layers):
            raise PromptTestError(f"inject layers {self.layers}: the model has layers 0..{n_layers - 1}")
        if self.positions not in INJECT_POSITIONS:
            raise PromptTestError(f"inject positions {self.positions!r}: expected one of {', '.join(INJECT_POSITIONS)}")
        if min(self.episodes, self.batch, self.max_steps, self.resamples) < 1:
            raise PromptTestError(
                f"episodes {self.episodes}, batch {self.batch}, max_steps {self.max_steps} and "
                f"resamples {self.resamples} must all be at least 1"
            )

    def conditions(self) -> list[Condition]:
        """Every cell: own and null per scene, wrong / inject from every other task."""
        out = [Condition(scene, "own") for scene in self.tasks]
        for scene in self.tasks:
            if "null" in self.prompts:
                out.append(Condition(scene, "null"))
            for prompt in ("wrong", "inject"):
                if prompt in self.prompts:
                    out += [Condition(scene, prompt, source) for source in self.tasks if source != scene]
        return out


# --------------------------------------------------------------------------------------------
# Episodes: a prompted env and a recording / injecting policy
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RowTag:
    """Which episode an observation belongs to: its condition, seed and step."""

    condition: Condition
    seed: int
    step: int


class PromptedEnv:
    """A scene's env that shows the policy a condition's prompt (``instruction``, which the runner
    reads), tags each observation with its :class:`RowTag`, and watches the source task's goal."""

    def __init__(self, env: Any, condition: Condition, goals: dict):
        self.env, self.condition, self.goals = env, condition, goals
        self.instruction, self.max_steps = condition.instruction, env.max_steps
        self.seed, self.steps = 0, 0

    def reset(self, *, seed: int) -> tuple[dict, dict]:
        obs, info = self.env.reset(seed=seed)
        self.seed, self.steps = seed, 0
        if self.condition.source is not None:
            self.goals[(self.condition, seed)] = {"at_reset": self._source_goal(), "reached_step": None}
        return self._tag(obs), info

    def step(self, action: np.ndarray) -> tuple:
        obs, reward, success, truncated, info = self.env.step(action)
        self.steps += 1
        goal = self.goals.get((self.condition, self.seed))
        if goal is not None and goal["reached_step"] is None and self._source_goal():
            goal["reached_step"] = self.steps
        return self._tag(obs), reward, success, truncated, info

    def _source_goal(self) -> bool:
        return task_success(self.env, self.condition.source)

    def _tag(self, obs: dict) -> dict:
        return {**obs, ROW_KEY: RowTag(self.condition, self.seed, self.steps)}

    def eef_pos(self) -> np.ndarray:
        return self.env.eef_pos()

    def close(self) -> None:
        self.env.close()


class _InjectionHooks:
    """Hooks at some sites that know each row's episode (from its :class:`RowTag`): rows of an ``own``
    episode record their activation per step (``recorded[(site, task, seed)][step]``), rows of an
    ``inject`` episode get the source's activation of that seed and step."""

    def __init__(self, adapter: Any, site: Site | Sequence[Site], positions: str, record: bool = True):
        self.adapter, self.positions, self.record = adapter, positions, record
        self.sites = [site] if isinstance(site, Site) else list(site)
        self.image_size = getattr(adapter, "image_size", None)  # what rollouts render the cameras at
        self.recorded: dict[tuple[Site, str, int], dict[int, torch.Tensor]] = {}
        self.replaced: dict[Condition, tuple[int, int]] = {}  # inject cell -> (positions replaced, selected)
        self._tags: list[RowTag] = []

    def _hooked(self, tag: RowTag) -> bool:
        return tag.condition.prompt == "inject" or (self.record and tag.condition.prompt == "own")

    def _at_site(self, site: Site, activation: torch.Tensor, selection: Any, info: Any) -> torch.Tensor | None:
        rows = range(activation.shape[0]) if info.rows is None else info.rows.tolist()
        local = torch.arange(activation.shape[1])[selection]
        new = None
        for i, row in enumerate(rows):
            tag = self._tags[row]
            if tag.condition.prompt == "own" and self.record:
                key = (site, tag.condition.scene, tag.seed)
                self.recorded.setdefault(key, {})[tag.step] = activation[i, local].detach().clone()
            elif tag.condition.prompt == "inject":
                new = activation.clone() if new is None else new
                value = self.source_activation(tag, site)
                k = min(len(value), len(local))  # instruction lengths differ: align the last k words
                new[i, local[len(local) - k :]] = value[len(value) - k :].to(new.dtype)
                self.replaced[tag.condition] = (k, len(local))
        return new

    def source_activation(self, tag: RowTag, site: Site | None = None) -> torch.Tensor:
        """The source episode's activation at ``tag``'s step: the last it recorded at or before that
        step (a policy that plans a chunk records only the steps it plans at; an ended episode its last)."""
        steps = self.recorded.get((site or self.sites[0], tag.condition.source, tag.seed))
        if not steps:
            raise PromptTestError(
                f"no recorded activations of {tag.condition.source!r} at seed {tag.seed}: "
                "run its own-prompt episode first"
            )
        return steps[max((s for s in steps if s <= tag.step), default=min(steps))]


class InjectionPolicy(_InjectionHooks):
    """The adapter (one that acts in batches: the tiny VLA) under the injection hooks, for the lockstep runner."""

    def act(self, observation: Mapping[str, Any], instruction: str) -> np.ndarray:
        return self.act_batch([observation], [instruction])[0]

    def act_batch(self, observations: Sequence[Mapping[str, Any]], instructions: Sequence[str]) -> np.ndarray:
        self._tags = [o[ROW_KEY] for o in observations]
        clean = [{k: v for k, v in o.items() if k != ROW_KEY} for o in observations]
        active = any(self._hooked(tag) for tag in self._tags)
        if not active:
            return np.asarray(self.adapter.act_batch(clean, list(instructions)))
        with hook_sites(self.adapter, self.sites, self._at_site, positions=self.positions, phase="prefill"):
            return np.asarray(self.adapter.act_batch(clean, list(instructions)))


class PlanningInjectionPolicy(_InjectionHooks):
    """:class:`InjectionPolicy` for a policy that plans chunks with per-episode queues (lerobot's
    pi0.5 and SmolVLA adapters): each row keeps its own queue (:meth:`episode_actor`), rows whose
    queues run out plan together, and the hooks act in each plan's prefix pass, where the rows'
    tags say whose activation to record or inject. The noise is each episode's own, as unhooked."""

    def __init__(self, adapter: Any, site: Site | Sequence[Site], positions: str, record: bool = True):
        super().__init__(adapter, site, positions, record)
        self.n_action_steps = adapter.n_action_steps

    @property
    def can_plan_together(self) -> bool:
        return bool(self.adapter.can_plan_together)

    def episode_actor(self) -> Any:
        return PlannedActions(self)

    def flow_noise(self) -> torch.Tensor:
        return self.adapter.flow_noise()

    def plan(self, observation: Mapping[str, Any], instruction: str) -> list[np.ndarray]:
        return self._planned([observation], [instruction], None)[0]

    def plan_together(
        self, episodes: Sequence[Any], observations: Sequence[Mapping[str, Any]], instructions: Sequence[str]
    ) -> None:
        noise = torch.cat([episode.draw_noise() for episode in episodes])
        planned = self._planned(observations, instructions, noise)
        for episode, actions in zip(episodes, planned):
            episode.queue.extend(actions)
            episode.plans += 1

    def _planned(
        self, observations: Sequence[Mapping[str, Any]], instructions: Sequence[str], noise: torch.Tensor | None
    ) -> list[list[np.ndarray]]:
        self._tags = [o[ROW_KEY] for o in observations]
        clean = [{k: v for k, v in o.items() if k != ROW_KEY} for o in observations]
        if not any(self._hooked(tag) for tag in self._tags):
            return self.adapter.plan_rows(clean, list(instructions), noise)
        with hook_sites(self.adapter, self.sites, self._at_site, positions=self.positions, phase="prefill"):
            return self.adapter.plan_rows(clean, list(instructions), noise)


class ScenePool:
    """Envs by scene, shared by every condition of that scene (an env is a MuJoCo model and two
    renderers: one pool per condition held about a hundred of them): a row gets a scene env in its
    condition's :class:`PromptedEnv`; the bare env goes back on release."""

    def __init__(self, image_size: int, max_steps: int, goals: dict):
        self.envs = EnvPool(lambda scene: TabletopEnv(scene, image_size=image_size, max_steps=max_steps))
        self.goals = goals

    def acquire(self, condition: Condition) -> PromptedEnv:
        return PromptedEnv(self.envs.acquire(condition.scene), condition, self.goals)

    def release(self, condition: Condition, env: PromptedEnv) -> None:
        self.envs.release(condition.scene, env.env)

    def close(self) -> None:
        self.envs.close()


def run_conditions(
    policy: InjectionPolicy,
    conditions: Sequence[Condition],
    seeds: Sequence[int],
    max_steps: int,
    batch: int = 16,
    exact: bool = False,
    progress: Callable[[int], object] | None = None,
) -> list[dict]:
    """One record per (condition, seed) (``rollouts.episode.episode_record``'s fields, plus the
    condition, instruction and source-goal watch). ``own`` episodes run first: injections replay them."""
    goals: dict = {}
    records = []
    stages = [[c for c in conditions if c.prompt == "own"], [c for c in conditions if c.prompt != "own"]]
    pool = ScenePool(policy.image_size, max_steps, goals)
    try:
        with LockstepRunner(policy, batch=batch, exact=exact, pool=pool) as runner:
            for stage in stages:
                requests = [EpisodeRequest(seed, c, tag=(c, seed)) for c in stage for seed in seeds]
                for finished in runner.run(requests):
                    condition, seed = finished.request.tag
                    records.append(
                        {
                            "condition": condition,
                            "instruction": finished.instruction,
                            "source_goal": goals.get((condition, seed)),
                            **finished.record,
                        }
                    )
                    if progress is not None:
                        progress(1)
    finally:
        pool.close()  # a pool the runner is given is the caller's to close
    return records


# --------------------------------------------------------------------------------------------
# Alignment
# --------------------------------------------------------------------------------------------
def dtw_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric DTW between paths ``(n, 3)`` and ``(m, 3)``: the minimal sum of matched distances
    (diagonal steps count twice) over ``n + m``. Computed by anti-diagonals (each one vectorised)."""
    a, b = np.asarray(a, dtype=np.float64).reshape(-1, 3), np.asarray(b, dtype=np.float64).reshape(-1, 3)
    n, m = len(a), len(b)
    if n == 0 or m == 0:
        raise PromptTestError(f"DTW needs two non-empty paths; got lengths {n} and {m}")
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    total = np.full((n + 1, m + 1), np.inf)
    total[0, 0] = 0.0
    for k in range(2, n + m + 1):  # cell (i, j), 1-based, on diagonal i + j = k
        i = np.arange(max(1, k - m), min(n, k - 1) + 1)
        j = k - i
        c = cost[i - 1, j - 1]
        total[i, j] = np.minimum(np.minimum(total[i - 1, j] + c, total[i, j - 1] + c), total[i - 1, j - 1] + 2 * c)
    return float(total[n, m] / (n + m))


def alignment_index(path: np.ndarray, source_ref: np.ndarray, scene_ref: np.ndarray) -> dict[str, float]:
    """``index`` = d_scene / (d_source + d_scene) (1: the source's path, 0: the scene's), with both distances."""
    d_source, d_scene = dtw_distance(path, source_ref), dtw_distance(path, scene_ref)
    index = 0.5 if d_source + d_scene == 0 else d_scene / (d_source + d_scene)
    return {"index": index, "d_source": d_source, "d_scene": d_scene}


def expert_paths(tasks: Iterable[str], seeds: Sequence[int], max_steps: int) -> dict[tuple[str, int], np.ndarray]:
    """The scripted expert's end-effector path per (task, seed) (no rendering: physics only)."""
    paths = {}
    for task in tasks:
        env = TabletopEnv(task, render_images=False, max_steps=max_steps)
        try:
            for seed in seeds:
                paths[(task, seed)] = run_expert(env, seed).eef_positions
        finally:
            env.close()
    return paths


def add_alignment(records: Sequence[dict], experts: Mapping[tuple[str, int], np.ndarray]) -> None:
    """Each record of a wrong / inject cell gets ``alignment`` (expert references) and
    ``alignment_policy`` (the own-prompt episodes' paths); every record gets ``dtw_scene``."""
    own = {
        (r["condition"].scene, r["seed"]): np.array(r["eef_positions"])
        for r in records
        if r["condition"].prompt == "own" and r["error"] is None
    }
    for r in records:
        c, path = r["condition"], np.array(r["eef_positions"])
        if r["error"] is not None or len(path) == 0:
            continue
        r["dtw_scene"] = dtw_distance(path, experts[(c.scene, r["seed"])])
        if c.source is None:
            continue
        r["alignment"] = alignment_index(path, experts[(c.source, r["seed"])], experts[(c.scene, r["seed"])])
        r["separation"] = dtw_distance(experts[(c.source, r["seed"])], experts[(c.scene, r["seed"])])
        refs = own.get((c.source, r["seed"])), own.get((c.scene, r["seed"]))
        if refs[0] is not None and refs[1] is not None:
            r["alignment_policy"] = alignment_index(path, *refs)


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------
def _rate(flags: Sequence[bool]) -> dict[str, Any]:
    k, n = int(sum(flags)), len(flags)
    return {"k": k, "n": n, "rate": k / n if n else None, "ci95": list(wilson_interval(k, n)) if n else None}


def _mean(values: Sequence[float], seed: int, resamples: int) -> dict[str, Any]:
    if not values:
        return {"mean": None, "ci95": None, "n": 0}
    low, high = bootstrap_mean_ci(values, seed, resamples)
    return {"mean": float(np.mean(values)), "ci95": None if math.isnan(low) else [low, high], "n": len(values)}


def summarize_cell(records: Sequence[dict], own: Mapping[int, dict], seed: int = 0, resamples: int = 2000) -> dict:
    """The measures of one cell (module docstring); ``own``: the scene's own-prompt records by seed."""
    done = [r for r in records if r["error"] is None]
    out: dict[str, Any] = {
        "episodes": len(records),
        "errors": len(records) - len(done),
        "success": _rate([bool(r["success"]) for r in done]),
        "dtw_scene": _mean([r["dtw_scene"] for r in done if "dtw_scene" in r], seed, resamples),
        "length": _mean([r["length"] for r in done], seed, resamples),
    }
    paired = [
        (bool(r["success"]), bool(own[r["seed"]]["success"]))
        for r in done
        if r["seed"] in own and own[r["seed"]]["error"] is None
    ]
    if paired and records[0]["condition"].prompt != "own":
        out["vs_own"] = mcnemar_exact([t for t, _ in paired], [c for _, c in paired])
    if records[0]["condition"].source is None:
        return out
    checkable = [r for r in done if not r["source_goal"]["at_reset"]]
    out["source_goal"] = _rate([r["source_goal"]["reached_step"] is not None for r in checkable])
    out["source_goal"]["holds_at_reset"] = len(done) - len(checkable)
    for key in ("alignment", "alignment_policy"):
        rows = [r[key] for r in done if key in r]
        out[key] = _mean([a["index"] for a in rows], seed, resamples)
        out[key]["aligned_to_source"] = _rate([a["d_source"] < a["d_scene"] for a in rows])
    out["separation"] = _mean([r["separation"] for r in done if "separation" in r], seed, resamples)
    return out


def summarize(records: Sequence[dict], config: PromptTestConfig) -> dict[str, dict]:
    """scene -> condition label -> cell summary."""
    cells: dict[str, dict] = {}
    for condition in config.conditions():
        rows = [r for r in records if r["condition"] == condition]
        own = {r["seed"]: r for r in records if r["condition"] == Condition(condition.scene, "own")}
        cells.setdefault(condition.scene, {})[condition.label] = summarize_cell(
            rows, own, config.seed, config.resamples
        )
    return cells


# --------------------------------------------------------------------------------------------
# The run, its files and its figure
# --------------------------------------------------------------------------------------------
def run_prompt_tests(
    adapter: Any,
    config: PromptTestConfig,
    out: Path | str,
    model: str = "",
    progress: Callable[[int], object] | None = None,
) -> dict:
    """Every cell of ``config`` in closed loop; writes ``out/prompt_tests.json``, ``out/prompt_tests.png``
    and ``out/episodes.jsonl`` (one line per episode, with its path and measures)."""
    config.check(adapter.n_layers)
    started = time.perf_counter()
    seeds = list(range(config.seed, config.seed + config.episodes))
    kind = PlanningInjectionPolicy if callable(getattr(adapter, "plan_rows", None)) else InjectionPolicy
    policy = kind(adapter, config.inject_sites(adapter.n_layers), config.positions, record="inject" in config.prompts)
    records = run_conditions(policy, config.conditions(), seeds, config.max_steps, config.batch, progress=progress)
    add_alignment(records, expert_paths(config.tasks, seeds, config.max_steps))
    report = {
        "format": FORMAT,
        "model": model,
        "tasks": list(config.tasks),
        "seeds": [seeds[0], seeds[-1]],
        "instructions": {
            c.label if c.prompt != "own" else f"own:{c.scene}": c.instruction
            for c in config.conditions()
            if c.prompt in ("own", "wrong", "null")
        },
        "inject": {
            "site": config.site,
            "layer": config.layer,
            "layers": sorted({site.layer for site in policy.sites}),
            "positions": config.positions,
            "phase": "prefill",
        },
        "cells": summarize(records, config),
        "seconds": round(time.perf_counter() - started, 1),
    }
    for condition, (k, selected) in policy.replaced.items():
        report["cells"][condition.scene][condition.label]["positions_replaced"] = {"k": k, "of": selected}
    write_prompt_tests(report, records, config, out)
    return report


def write_prompt_tests(report: dict, records: Sequence[dict], config: PromptTestConfig, out: Path | str) -> None:
    from dataclasses import asdict

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report["provenance"] = provenance(
        config={k: list(v) if isinstance(v, (list, tuple)) else v for k, v in vars(config).items()}
    )
    write_json_atomic(out / RESULT_JSON, report)
    lines = []
    for r in records:
        row = {k: v for k, v in r.items() if k not in ("condition", "actions")}
        lines.append(json.dumps({"condition": asdict(r["condition"]), **row}))
    (out / EPISODES_FILE).write_text("\n".join(lines) + "\n")
    plot_prompt_tests(report, out / RESULT_PNG)


def matrix(report: Mapping[str, Any], measure: str) -> tuple[list[str], list[str], np.ndarray]:
    """(scene rows, condition columns, values): ``success`` rate or ``alignment`` mean per cell (nan: none)."""
    scenes = list(report["cells"])
    columns = ["own", "null"] + [f"{p}:{t}" for p in ("wrong", "inject") for t in scenes]
    columns = [c for c in columns if any(c in report["cells"][s] for s in scenes)]
    values = np.full((len(scenes), len(columns)), np.nan)
    for i, scene in enumerate(scenes):
        for j, column in enumerate(columns):
            cell = report["cells"][scene].get(column, {}).get(measure)
            value = None if cell is None else cell.get("rate", cell.get("mean"))
            values[i, j] = np.nan if value is None else value
    return scenes, columns, values


def plot_prompt_tests(report: Mapping[str, Any], path: Path | str) -> Path:
    """Scene x condition matrices: success, and alignment to the source task (numbers in the cells)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("success", "success (scene task)", "viridis"),
        ("source_goal", "source task's goal reached", "viridis"),
        ("alignment", "alignment to source (1) vs scene (0)", "RdBu_r"),
    ]
    scenes, columns, _ = matrix(report, "success")
    fig, axes = plt.subplots(
        len(panels),
        1,
        figsize=(max(6.0, 0.9 * len(columns) + 2.5), 1.6 + 1.2 * len(scenes) * len(panels)),
        squeeze=False,
    )
    for ax, (measure, title, cmap) in zip(axes[:, 0], panels):
        _, _, values = matrix(report, measure)
        image = ax.imshow(values, cmap=cmap, vmin=0, vmax=1, aspect="auto", interpolation="nearest")
        for (i, j), value in np.ndenumerate(values):
            if not np.isnan(value):
                dark = abs(value - 0.5) > 0.3 if cmap == "RdBu_r" else value < 0.5  # the colour maps' dark ends
                ax.text(j, i, f"{value:.2f}", ha="center", va="center", fontsize=7, color="white" if dark else "black")
        ax.set_yticks(range(len(scenes)), scenes, fontsize=7)
        ax.set_xticks(range(len(columns)), columns, rotation=45, ha="right", fontsize=7)
        ax.set_title(title, fontsize=8)
        fig.colorbar(image, ax=ax, fraction=0.02, pad=0.01)
    inject = report["inject"]
    fig.suptitle(
        f"prompt tests: rows = scene, columns = prompt; inject = {inject.get('site', 'resid')} "
        f"L{','.join(map(str, inject.get('layers', [inject['layer']])))} {inject['positions']} (prefill)",
        fontsize=8,
    )
    fig.tight_layout()
    return save_figure(fig, path, dpi=130)


def _fmt_rate(rate: Mapping[str, Any] | None) -> str:
    if not rate or rate["n"] == 0:
        return "-"
    low, high = rate["ci95"]
    return f"{rate['k']}/{rate['n']} [{low:.0%}-{high:.0%}]"


def _fmt_alignment(cell: Mapping[str, Any]) -> str:
    expert, policy = cell.get("alignment"), cell.get("alignment_policy")
    if not expert or expert["mean"] is None:
        return "-"
    ci = "" if expert["ci95"] is None else f" [{expert['ci95'][0]:.2f}, {expert['ci95'][1]:.2f}]"
    return f"{expert['mean']:.2f}{ci}" + ("" if not policy or policy["mean"] is None else f" ({policy['mean']:.2f})")


def format_prompt_tests(report: Mapping[str, Any]) -> str:
    """A markdown table, one row per cell; "(k of n)": an injection that replaced k of n positions."""
    lines = [
        "| scene | prompt | success [95 %] | vs own (paired, McNemar) | source's goal [95 %] | alignment to "
        "source [95 %] (policy ref.) | closer to source's path |",
        "|---|---|---|---|---|---|---|",
    ]
    for scene, cells in report["cells"].items():
        for label, cell in cells.items():
            vs, part = cell.get("vs_own"), cell.get("positions_replaced")
            vs_text = "-" if vs is None else f"-{vs['lost']} / +{vs['gained']}, p = {vs['p_mcnemar']:.2g}"
            label += f" ({part['k']} of {part['of']})" if part and part["k"] != part["of"] else ""
            closer = cell["alignment"]["aligned_to_source"] if "alignment" in cell else None
            lines.append(
                f"| {scene} | {label} | {_fmt_rate(cell['success'])} | {vs_text} | "
                f"{_fmt_rate(cell.get('source_goal'))} | {_fmt_alignment(cell)} | {_fmt_rate(closer)} |"
            )
    return "\n".join(lines)
