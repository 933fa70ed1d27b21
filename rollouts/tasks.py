"""Tasks and style modifiers of the embedded tabletop kitchen.

A task is a language instruction, how its initial state is randomised and a success predicate over
the MuJoCo state. Styles (speed and, for bowl transport, carrying height) change how the scripted
expert moves and appear in the instruction text, so a policy trained on the demos can be told them.
Pure Python: no MuJoCo import here, so `vla-steer tasks` and the CLI stay instant.
"""

from __future__ import annotations

from dataclasses import dataclass

from vla_steer.errors import UnknownNameError

SPEEDS = ("slowly", "quickly")
HEIGHTS = ("low", "high")
STYLE_WORDS = SPEEDS + HEIGHTS

# Thresholds follow LIBERO's predicates where LIBERO has one (anchors.md section 4).
DRAWER_OPEN_BELOW = -0.12  # slide qpos (m); negative = pulled toward the robot
DRAWER_CLOSED_ABOVE = -0.01
KNOB_ON_AT = 0.5  # rad
KNOB_OFF_BELOW = 0.15
ON_PLATE_RADIUS = 0.04  # bowl centre within this of the plate centre (xy)
BESIDE_MIN, BESIDE_MAX = 0.08, 0.20  # front/behind: offset along x from the plate centre
BESIDE_LATERAL = 0.06  # and at most this far sideways


@dataclass(frozen=True)
class Task:
    name: str
    instruction: str  # the unmarked instruction
    family: str  # "drawer", "stove" or "bowl": which objects matter
    has_height_style: bool = False


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task("open_drawer", "open the top drawer of the cabinet", "drawer"),
        Task("close_drawer", "close the top drawer of the cabinet", "drawer"),
        Task("stove_on", "turn on the stove", "stove"),
        Task("stove_off", "turn off the stove", "stove"),
        Task("bowl_on_plate", "put the bowl on the plate", "bowl", True),
        Task("bowl_front_of_plate", "put the bowl in front of the plate", "bowl", True),
        Task("bowl_behind_plate", "put the bowl behind the plate", "bowl", True),
    )
}

CONTRAST_PAIRS = (
    ("open_drawer", "close_drawer"),
    ("stove_on", "stove_off"),
    ("bowl_front_of_plate", "bowl_behind_plate"),
)


@dataclass(frozen=True)
class Style:
    """How the expert moves: speed in {"", slowly, quickly}, height in {"", low, high}."""

    speed: str = ""
    height: str = ""

    @property
    def name(self) -> str:
        return ",".join(w for w in (self.speed, self.height) if w)


def get_task(name: str) -> Task:
    if name not in TASKS:
        raise UnknownNameError("task", name, sorted(TASKS))
    return TASKS[name]


def parse_style(text: str | None, task: str | None = None) -> Style:
    """'quickly', 'slowly,high', '' or 'default' -> Style; height words only for bowl tasks."""
    task_info = get_task(task) if task is not None else None
    words = [w.strip() for w in (text or "").replace("+", ",").split(",") if w.strip()]
    speed = height = ""
    for word in words:
        if word in ("default", "unmarked", "normal"):
            continue
        if word in SPEEDS and not speed:
            speed = word
        elif word in HEIGHTS and not height:
            height = word
        else:
            raise UnknownNameError("style", word, ("default",) + STYLE_WORDS)
    if height and task_info is not None and not task_info.has_height_style:
        raise UnknownNameError(f"style for task {task!r}", height, ("default",) + SPEEDS)
    return Style(speed, height)


def instruction_for(task: str, style: Style | str = "") -> str:
    """e.g. 'open the top drawer of the cabinet quickly', 'put the bowl on the plate slowly, lifting it high'."""
    style = parse_style(style, task) if isinstance(style, str) else style
    text = get_task(task).instruction
    if style.speed:
        text += f" {style.speed}"
    if style.height == "high":
        text += ", lifting it high"
    elif style.height == "low":
        text += ", keeping it low"
    return text


def styles_for(task: str) -> list[Style]:
    """Every style of a task: speeds crossed with heights for bowl tasks."""
    heights = ("",) + HEIGHTS if get_task(task).has_height_style else ("",)
    return [Style(s, h) for s in ("",) + SPEEDS for h in heights]


def describe_tasks() -> str:
    lines = ["task                 instruction (unmarked)                 styles"]
    for task in TASKS.values():
        styles = " ".join(s.name or "default" for s in styles_for(task.name))
        lines.append(f"{task.name:<20} {task.instruction:<38} {styles}")
    lines.append("")
    lines.append("contrast pairs: " + ", ".join(f"{a}/{b}" for a, b in CONTRAST_PAIRS))
    lines.append("example: " + instruction_for("bowl_on_plate", "quickly,high"))
    return "\n".join(lines)
