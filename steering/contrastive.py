"""Contrastive episode segmentation: which state dimension separates two tasks, and when it moves.

The paper's rule (seed paper section 3.4): per demo, delta s = s_T - s_0; average per task; rank
dims by |mean_A - mean_B|; take the first dim whose two means have opposite signs and both pass a
minimum displacement. By default only the qpos entries of non-robot joints are candidates (the
scene XML says which entries those are): the time entry, every velocity entry and the robot's own
joints are excluded, because terminal velocities are noise and the arm moves differently in
opposite tasks. Each demo's "progress band" is where the selected dim travels from 5 % to 95 % of
its terminal displacement, padded; a demo whose displacement is negligible falls back to the
window of largest per-step change. Everything lands in a JSON manifest a person can check.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from rollouts.datasets import open_demos
from rollouts.demo_schema import ROBOT_JOINT_PREFIXES
from vla_steer.errors import VlaSteerError
from vla_steer.files import provenance, save_figure, write_json_atomic

QPOS_WIDTH = {"free": 7, "ball": 4, "slide": 1, "hinge": 1}


class SegmentationError(VlaSteerError):
    """Demo sets that cannot be contrasted: no separating dim, mismatched widths, empty sets."""


@dataclass(frozen=True)
class SegmentConfig:
    min_displacement: float = 0.01  # both task means must move at least this much (state units)
    band: tuple[float, float] = (0.05, 0.95)
    buffer: int = 3  # steps of padding on each side of the band
    fallback_window: int = 10  # steps, for demos whose terminal displacement is negligible
    force_dim: int | None = None
    all_dims: bool = False  # the paper's rule over every state dim
    top_candidates: int = 8


@dataclass
class DemoStates:
    """One demo's states and where it came from."""

    label: str
    file: str
    demo: str
    instruction: str
    states: np.ndarray
    model_file: str | None = None
    state_names: list[str] | None = None  # a v3 dataset's state feature names (no scene XML there)


# ----- which state entries are which joint ------------------------------------------------------
@dataclass(frozen=True)
class StateEntry:
    index: int  # column in LIBERO's flattened state [time, qpos, qvel]
    joint: str
    kind: str  # "qpos" or "qvel"
    component: int  # 0.. within the joint (free joint: x y z qw qx qy qz)
    joint_type: str

    @property
    def description(self) -> str:
        suffix = f"[{self.component}]" if QPOS_WIDTH.get(self.joint_type, 1) > 1 else ""
        return f"{self.joint}{suffix} ({self.joint_type}), {self.kind} {self.index - 1}"


def joints_in_qpos_order(model_xml: str) -> list[tuple[str, str]]:
    """(name, type) of every joint in MuJoCo's qpos order, read from the XML text alone.

    MuJoCo numbers bodies depth-first and lists each body's joints before its children's, so a
    pre-order walk of <worldbody> gives qpos order. This works on robosuite/LIBERO model files
    whose meshes cannot be loaded here; for our own scene a test checks it against MuJoCo.
    """
    root = ET.fromstring(model_xml)
    defaults = _default_joint_types(root)
    worldbody = root.find("worldbody")
    if worldbody is None:
        raise SegmentationError("model XML has no <worldbody>; expected an MJCF model file")
    joints: list[tuple[str, str]] = []

    def visit(body: ET.Element, inherited_class: str) -> None:
        body_class = body.get("childclass", inherited_class)
        for child in body:
            if child.tag == "freejoint":
                joints.append((child.get("name", f"joint{len(joints)}"), "free"))
            elif child.tag == "joint":
                jtype = child.get("type") or defaults.get(child.get("class", body_class), "hinge")
                joints.append((child.get("name", f"joint{len(joints)}"), jtype))
        for child in body:
            if child.tag == "body":
                visit(child, body_class)

    visit(worldbody, "main")
    return joints


def _default_joint_types(root: ET.Element) -> dict[str, str]:
    """Joint types set by <default class=...><joint type=.../> (rare, but legal MJCF)."""
    types: dict[str, str] = {}

    def visit(node: ET.Element, inherited: str) -> None:
        name = node.get("class", "main")
        joint = node.find("joint")
        jtype = joint.get("type") if joint is not None and joint.get("type") else inherited
        types[name] = jtype
        for child in node.findall("default"):
            visit(child, jtype)

    for top in root.findall("default"):
        visit(top, "hinge")
    return types


def state_entries(model_xml: str) -> list[StateEntry]:
    """Every column of the flattened state except time, named by joint."""
    entries: list[StateEntry] = []
    index = 1
    joints = joints_in_qpos_order(model_xml)
    for name, jtype in joints:
        for c in range(QPOS_WIDTH.get(jtype, 1)):
            entries.append(StateEntry(index, name, "qpos", c, jtype))
            index += 1
    velocity_width = {"free": 6, "ball": 3}
    for name, jtype in joints:
        for c in range(velocity_width.get(jtype, 1)):
            entries.append(StateEntry(index, name, "qvel", c, jtype))
            index += 1
    return entries


def candidate_dims(
    state_width: int, model_xml: str | None, all_dims: bool, robot_prefixes: Sequence[str] = ROBOT_JOINT_PREFIXES
) -> tuple[list[int], dict[int, str]]:
    """State columns to consider, and a readable name for each column we can name."""
    names: dict[int, str] = {}
    if model_xml is not None:
        entries = state_entries(model_xml)
        if 1 + len(entries) != state_width:
            raise SegmentationError(
                f"the model XML describes {1 + len(entries)} state columns "
                f"but the demos have {state_width}; is model_file the scene of these demos?"
            )
        names = {e.index: e.description for e in entries}
        if not all_dims:
            keep = [
                e.index for e in entries if e.kind == "qpos" and not e.joint.lower().startswith(tuple(robot_prefixes))
            ]
            return keep, names
    return list(range(state_width)), names


# ----- selection and bands ------------------------------------------------------------------------
@dataclass
class Candidate:
    dim: int
    name: str
    mean_a: float
    mean_b: float

    @property
    def separation(self) -> float:
        return abs(self.mean_a - self.mean_b)


def rank_dims(a: list[DemoStates], b: list[DemoStates], dims: list[int], names: dict[int, str]) -> list[Candidate]:
    delta = lambda demos: np.mean([d.states[-1] - d.states[0] for d in demos], axis=0)  # noqa: E731
    mean_a, mean_b = delta(a), delta(b)
    ranked = [Candidate(d, names.get(d, f"state[{d}]"), float(mean_a[d]), float(mean_b[d])) for d in dims]
    return sorted(ranked, key=lambda c: -c.separation)


def select_dim(ranked: list[Candidate], config: SegmentConfig) -> Candidate:
    if config.force_dim is not None:
        for cand in ranked:
            if cand.dim == config.force_dim:
                return cand
        raise SegmentationError(
            f"--dim {config.force_dim} is not a candidate state dim "
            f"(candidates: {sorted(c.dim for c in ranked)[:20]} ...; try --all-dims)"
        )
    for cand in ranked:
        if (
            np.sign(cand.mean_a) != np.sign(cand.mean_b)
            and min(abs(cand.mean_a), abs(cand.mean_b)) >= config.min_displacement
        ):
            return cand
    table = "\n".join(
        f"  dim {c.dim:>4} {c.name:<40} mean A {c.mean_a:+.4f}  mean B {c.mean_b:+.4f}"
        for c in ranked[: config.top_candidates]
    )
    raise SegmentationError(
        "no state dim separates the two demo sets (opposite-sign means, both "
        f"|mean| >= {config.min_displacement}); top candidates:\n{table}"
    )


def progress_band(axis: np.ndarray, config: SegmentConfig) -> tuple[int, int, str]:
    """(start, end, rule): inclusive step indices of where the axis makes its move."""
    d = axis - axis[0]
    last = len(axis) - 1
    total = abs(d[-1])
    if total < config.min_displacement or len(axis) < 2:
        start, end = _max_velocity_window(axis, config)
        rule = "max_velocity"
    else:
        lo, hi = config.band
        progress = np.abs(d) / total
        start, end = int(np.argmax(progress >= lo)), int(np.argmax(progress >= hi))
        rule = "progress_band"
    return max(0, start - config.buffer), min(last, end + config.buffer), rule


def _max_velocity_window(axis: np.ndarray, config: SegmentConfig) -> tuple[int, int]:
    if len(axis) < 2:
        return 0, len(axis) - 1
    speed = np.abs(np.diff(axis))
    width = min(config.fallback_window, len(speed))
    sums = np.convolve(speed, np.ones(width), mode="valid")
    start = int(np.argmax(sums))
    return start, min(len(axis) - 1, start + width)


# ----- the whole analysis ---------------------------------------------------------------------------
@dataclass
class Segment:
    label: str
    instruction: str
    file: str
    demo: str
    dim: int
    start: int
    end: int
    rule: str
    axis: list[float] = field(repr=False)


def segment(a: list[DemoStates], b: list[DemoStates], config: SegmentConfig = SegmentConfig()) -> dict:
    """The manifest (a JSON-ready dict) for two demo sets."""
    _check_sets(a, b)
    model_xml = next((d.model_file for d in a + b if d.model_file), None)
    dims, names = candidate_dims(a[0].states.shape[1], model_xml, config.all_dims)
    if model_xml is None and a[0].state_names:
        names = dict(enumerate(a[0].state_names))
    ranked = rank_dims(a, b, dims, names)
    chosen = select_dim(ranked, config)
    segments = []
    for demo in a + b:
        axis = demo.states[:, chosen.dim]
        start, end, rule = progress_band(axis, config)
        segments.append(
            Segment(
                demo.label,
                demo.instruction,
                demo.file,
                demo.demo,
                chosen.dim,
                start,
                end,
                rule,
                [round(float(v), 6) for v in axis],
            )
        )
    return {
        "a": a[0].label,
        "b": b[0].label,
        "dim": chosen.dim,
        "dim_name": chosen.name,
        "mean_delta_a": chosen.mean_a,
        "mean_delta_b": chosen.mean_b,
        "candidates": [{**asdict(c), "separation": c.separation} for c in ranked[: config.top_candidates]],
        "config": asdict(config),
        "segments": [asdict(s) for s in segments],
    }


def _check_sets(a: list[DemoStates], b: list[DemoStates]) -> None:
    for name, demos in (("A", a), ("B", b)):
        if not demos:
            raise SegmentationError(f"demo set {name} is empty (check the file and the task filter)")
    widths = {d.states.shape[1] for d in a}, {d.states.shape[1] for d in b}
    if len(widths[0] | widths[1]) != 1:
        raise SegmentationError(
            f"state widths differ: set A has {sorted(widths[0])} and set B has "
            f"{sorted(widths[1])} columns; both sets must come from the same scene"
        )


def load_demo_states(paths: Sequence[Path | str], task: str | None = None) -> list[DemoStates]:
    """Demos of one side of the contrast, optionally only those of one task (mixed files)."""
    out: list[DemoStates] = []
    for path in paths:
        with open_demos(path) as demos:
            for demo in demos:
                label = demo.task or demos.problem_info.get("problem_name") or demos.instruction
                if task is not None and task not in (demo.task, demo.instruction, label):
                    continue
                out.append(
                    DemoStates(
                        label, str(path), demo.name, demo.instruction, demo.states, demo.model_file, demo.state_names
                    )
                )
    if task is not None and not out:
        raise SegmentationError(f"no demo of task {task!r} in {', '.join(map(str, paths))}")
    return out


def segment_files(
    a: Sequence[Path | str],
    b: Sequence[Path | str],
    out: Path | str,
    a_task: str | None = None,
    b_task: str | None = None,
    config: SegmentConfig = SegmentConfig(),
    figure: bool = True,
) -> dict:
    """`vla-steer segment`: read both sides, segment, write the manifest (and its figure)."""
    manifest = segment(load_demo_states(a, a_task), load_demo_states(b, b_task), config)
    manifest["sources"] = {"a": [str(p) for p in a], "b": [str(p) for p in b], "a_task": a_task, "b_task": b_task}
    manifest["provenance"] = provenance([*a, *b], config=asdict(config))
    out = Path(out)
    if figure:
        manifest["figure"] = str(plot_segments(manifest, out.with_suffix(".png")))
    write_json_atomic(out, manifest)
    return manifest


def resample(values: Sequence[float], length: int) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 1:
        return np.repeat(values, length)
    return np.interp(np.linspace(0, len(values) - 1, length), np.arange(len(values)), values)


def plot_segments(manifest: dict, out: Path, length: int = 50) -> Path:
    """Each task's segments resampled to a fixed length, mean +/- 1 std (the paper's Figure 8)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    x = np.linspace(0, 1, length)
    for label, colour in ((manifest["a"], "tab:blue"), (manifest["b"], "tab:orange")):
        curves = np.array(
            [
                resample(np.array(s["axis"][s["start"] : s["end"] + 1]) - s["axis"][0], length)
                for s in manifest["segments"]
                if s["label"] == label
            ]
        )
        mean, std = curves.mean(axis=0), curves.std(axis=0)
        ax.plot(x, mean, color=colour, label=f"{label} (n={len(curves)})")
        ax.fill_between(x, mean - std, mean + std, color=colour, alpha=0.25)
    ax.set_xlabel("progress through segment")
    ax.set_ylabel(f"{manifest['dim_name'].split(' (')[0]} displacement")
    ax.set_title(f"{manifest['a']} vs {manifest['b']}: state dim {manifest['dim']}")
    ax.legend(frameon=False)
    fig.tight_layout()
    return save_figure(fig, out, dpi="figure")
