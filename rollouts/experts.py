"""Scripted experts for every task, with speed and carrying-height styles.

An expert is a sequence of phases (reach a point, grip, wait); each step it reads the simulator
(privileged state, as a demonstrator would see the scene) and emits a LIBERO 7-D action that moves
the gripper toward the phase's target at the style's speed. Small action noise and per-episode
waypoint jitter keep demonstrations from being identical.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np

from rollouts import tasks as T
from rollouts.env import CONTROL_HZ, MAX_SPEED, TabletopEnv

STEP_METRES = MAX_SPEED / CONTROL_HZ  # displacement per step at |a| = 1
SPEED_SCALE = {"slowly": 0.3, "": 0.6, "quickly": 1.0}
GRIP_WAIT_STEPS = {"slowly": 10, "": 6, "quickly": 4}
CARRY_HEIGHT = {"low": 0.07, "": 0.15, "high": 0.30}  # grip-site height while carrying the bowl
OPEN, HALF_OPEN, CLOSED = -1.0, 0.0, 1.0

# Geometry the experts rely on (metres / radians), matched to scenes/tabletop_kitchen.xml.
HANDLE_ABOVE = 0.07
# The drawer closes on the handle once the grip site is at its height and this close sideways:
# grasps up to 15 mm off still open the drawer (docs/open_drawer_stalls.md, oracle check), so the
# expert's grasps spread over the region a policy actually arrives in, not a 4 mm cluster.
HANDLE_GRASP_HEIGHT = 0.005
HANDLE_GRASP_LATERAL = 0.010
KNOB_PUSH_RADIUS = 0.045
KNOB_LEVER_Z = 0.055
KNOB_BEHIND = 0.7  # angle between the finger and the lever while pushing
KNOB_AHEAD = 0.35  # the push target leads the lever by this angle, so contact force stays up
BOWL_GRASP_Z = 0.03
BESIDE_OFFSET = 0.13


Target = Callable[[TabletopEnv], np.ndarray]


@dataclass
class Phase:
    name: str
    target: Target | None  # None: hold still
    gripper: float
    until: Callable[[TabletopEnv, np.ndarray | None, int], bool]
    frozen: bool = False  # evaluate the target once, on entering the phase
    max_steps: int = 150


def reached(tol: float):
    return lambda env, target, steps: target is not None and np.linalg.norm(env.eef_pos() - target) < tol


def waited(n: int):
    return lambda env, target, steps: steps >= n


def at_grasp_height(height: float, lateral: float):
    """Within ``height`` of the target vertically and ``lateral`` of it in the horizontal plane."""

    def check(env, target, steps):
        if target is None:
            return False
        delta = env.eef_pos() - target
        return abs(delta[2]) < height and np.linalg.norm(delta[:2]) < lateral

    return check


def either(*conditions):
    return lambda env, target, steps: any(c(env, target, steps) for c in conditions)


class ScriptedExpert:
    """Runs a task's phases in closed loop; `act(env)` returns the next 7-D action."""

    def __init__(self, env: TabletopEnv, rng: np.random.Generator, noise: float = 0.04):
        self.env, self.rng, self.noise = env, rng, noise
        style = env.style
        self.speed = SPEED_SCALE[style.speed] * rng.uniform(0.92, 1.05)
        self.wait = GRIP_WAIT_STEPS[style.speed]
        self.carry_z = CARRY_HEIGHT[style.height] + rng.uniform(-0.01, 0.01)
        self.jitter = rng.uniform(-0.003, 0.003, size=3)
        self.phases = PLANS[env.task.name](self)
        self._index, self._steps, self._target = 0, 0, None
        self._enter_phase()

    @property
    def phase(self) -> str:
        return self.phases[self._index].name if self._index < len(self.phases) else "done"

    def act(self) -> np.ndarray:
        self._advance()
        if self._index >= len(self.phases):
            return np.array([0, 0, 0, 0, 0, 0, self.phases[-1].gripper], dtype=np.float64)
        phase = self.phases[self._index]
        target = self._current_target(phase)
        move = np.zeros(3) if target is None else self.velocity_towards(target)
        self._steps += 1
        return np.concatenate([move, np.zeros(3), [phase.gripper]])

    def restart(self, phase: str) -> None:
        """Start the plan over from the phase named ``phase`` (after a mistake it cannot fix in place)."""
        self._index = self.phase_index(phase)
        self._enter_phase()

    def phase_index(self, phase: str) -> int:
        return [p.name for p in self.phases].index(phase)

    # ----- internals -----------------------------------------------------------------------
    def _advance(self) -> None:
        while self._index < len(self.phases):
            phase = self.phases[self._index]
            target = self._current_target(phase)
            if phase.until(self.env, target, self._steps) or self._steps >= phase.max_steps:
                self._index += 1
                self._enter_phase()
            else:
                return

    def _enter_phase(self) -> None:
        self._steps = 0
        if self._index < len(self.phases):
            phase = self.phases[self._index]
            self._target = phase.target(self.env) + self.jitter if phase.frozen and phase.target else None

    def _current_target(self, phase: Phase) -> np.ndarray | None:
        if phase.target is None:
            return None
        return self._target if phase.frozen else phase.target(self.env) + self.jitter

    def velocity_towards(self, target: np.ndarray) -> np.ndarray:
        """The expert's translation command towards ``target`` at its speed (with its action noise)."""
        delta = target - self.env.eef_pos()
        desired = delta / STEP_METRES * 0.7  # proportional: slow down near the target
        norm = np.linalg.norm(desired)
        if norm > self.speed:
            desired *= self.speed / norm
        desired += self.rng.normal(0.0, self.noise * self.speed, size=3)
        return np.clip(desired, -1.0, 1.0)


# ----- plans -------------------------------------------------------------------------------
def _above(point: np.ndarray, dz: float) -> np.ndarray:
    return point + np.array([0.0, 0.0, dz])


def _open_drawer(ex: ScriptedExpert) -> list[Phase]:
    handle = lambda env: env.site_pos("handle_site")  # noqa: E731
    return [
        Phase("approach_handle", lambda env: _above(handle(env), HANDLE_ABOVE), HALF_OPEN, reached(0.012)),
        Phase(
            "lower_to_handle",
            handle,
            HALF_OPEN,
            either(reached(0.006), at_grasp_height(HANDLE_GRASP_HEIGHT, HANDLE_GRASP_LATERAL)),
        ),
        Phase("grip_handle", None, CLOSED, waited(ex.wait)),
        Phase(
            "pull",
            lambda env: handle(env) + [-0.05, 0.0, 0.0],
            CLOSED,
            lambda env, target, steps: env.drawer_qpos() < T.DRAWER_OPEN_BELOW - 0.02,
            max_steps=200,
        ),
        Phase("release", None, OPEN, waited(ex.wait)),
        Phase("retreat", lambda env: _above(env.eef_pos(), 0.06), OPEN, reached(0.01), frozen=True),
    ]


def _close_drawer(ex: ScriptedExpert) -> list[Phase]:
    in_front = lambda env: env.site_pos("handle_site") + [-0.045, 0.0, 0.0]  # noqa: E731
    return [
        Phase("approach_front", lambda env: _above(in_front(env), HANDLE_ABOVE), CLOSED, reached(0.012)),
        Phase("lower_in_front", in_front, CLOSED, reached(0.006)),
        Phase(
            "push",
            lambda env: env.site_pos("handle_site") + [0.05, 0.0, 0.0],
            CLOSED,
            lambda env, target, steps: env.drawer_qpos() > T.DRAWER_CLOSED_ABOVE + 0.005,
            max_steps=200,
        ),
        Phase("retreat", lambda env: env.eef_pos() + [-0.05, 0.0, 0.05], CLOSED, reached(0.01), frozen=True),
    ]


def _knob_point(env: TabletopEnv, angle: float) -> np.ndarray:
    centre = env.knob_center()
    # The lever points along -x at angle 0 and rotates counter-clockwise seen from above.
    return np.array(
        [centre[0] - KNOB_PUSH_RADIUS * np.cos(angle), centre[1] - KNOB_PUSH_RADIUS * np.sin(angle), KNOB_LEVER_Z]
    )


def _turn_knob(ex: ScriptedExpert, direction: float, done: Callable[[TabletopEnv], bool]) -> list[Phase]:
    behind = lambda env, extra=0.0: env.knob_qpos() - direction * (KNOB_BEHIND + extra)  # noqa: E731
    start = lambda env: _knob_point(env, behind(env, 0.15))  # noqa: E731
    return [
        Phase("approach_knob", lambda env: _above(start(env), 0.07), CLOSED, reached(0.01)),
        Phase("lower_beside_lever", start, CLOSED, reached(0.006)),
        Phase(
            "push_lever",
            lambda env: _knob_point(env, env.knob_qpos() + direction * KNOB_AHEAD),
            CLOSED,
            lambda env, target, steps: done(env),
            max_steps=200,
        ),
        Phase("retreat", lambda env: _above(env.eef_pos(), 0.07), CLOSED, reached(0.01), frozen=True),
    ]


def _stove_on(ex: ScriptedExpert) -> list[Phase]:
    return _turn_knob(ex, +1.0, lambda env: env.knob_qpos() >= T.KNOB_ON_AT + 0.1)


def _stove_off(ex: ScriptedExpert) -> list[Phase]:
    return _turn_knob(ex, -1.0, lambda env: env.knob_qpos() < T.KNOB_OFF_BELOW - 0.08)


def _move_bowl(ex: ScriptedExpert, goal: Target, place_z: float) -> list[Phase]:
    bowl = lambda env: env.body_pos("bowl")  # noqa: E731
    at_height = lambda point, z: np.array([point[0], point[1], z])  # noqa: E731
    return [
        Phase("approach_bowl", lambda env: at_height(bowl(env), 0.13), OPEN, reached(0.012)),
        Phase("lower_to_bowl", lambda env: at_height(bowl(env), BOWL_GRASP_Z), OPEN, reached(0.005)),
        Phase("grasp", None, CLOSED, waited(ex.wait)),
        Phase("lift", lambda env: at_height(env.eef_pos(), ex.carry_z), CLOSED, reached(0.01), frozen=True),
        Phase("carry", lambda env: at_height(goal(env), ex.carry_z), CLOSED, reached(0.008), frozen=True),
        Phase("lower_to_place", lambda env: at_height(goal(env), place_z), CLOSED, reached(0.006), frozen=True),
        Phase("release", None, OPEN, waited(ex.wait)),
        Phase("retreat", lambda env: _above(env.eef_pos(), 0.08), OPEN, reached(0.01), frozen=True),
    ]


def _plate(env: TabletopEnv) -> np.ndarray:
    return env.body_pos("plate")


PLANS: dict[str, Callable[[ScriptedExpert], list[Phase]]] = {
    "open_drawer": _open_drawer,
    "close_drawer": _close_drawer,
    "stove_on": _stove_on,
    "stove_off": _stove_off,
    "bowl_on_plate": lambda ex: _move_bowl(ex, _plate, 0.045),
    "bowl_front_of_plate": lambda ex: _move_bowl(ex, lambda env: _plate(env) + [-BESIDE_OFFSET, 0, 0], 0.034),
    "bowl_behind_plate": lambda ex: _move_bowl(ex, lambda env: _plate(env) + [BESIDE_OFFSET, 0, 0], 0.034),
}


@dataclass
class EpisodeResult:
    success: bool
    length: int
    actions: np.ndarray
    eef_positions: np.ndarray  # (T+1, 3): before the first and after every action
    perturbed: np.ndarray | None = None  # (T,) bool: steps whose action was a perturbation


# Phases where a push off course is recoverable: free-space reaching and carrying. Perturbing a
# grip, a pull or a push would only produce failed demos.
PERTURBABLE_PHASES = ("approach", "lower", "lift", "carry")


@dataclass
class MissPlan:
    """The steps of one acted-out mistake: the points it steers through, the gripper it holds, how
    many steps it then closes the gripper for where it ended, and whether the expert starts over."""

    points: list[np.ndarray]
    gripper: float
    restart: Literal["never", "if_stuck", "always"]
    close_steps: int = 0


@dataclass(frozen=True)
class HandleMiss:
    """A policy's typical open_drawer mistakes, acted out before the expert corrects them.

    A learned policy starts down onto the handle off target and stalls (docs/open_drawer_stalls.md):
    either it descends past the handle's height beside it and presses the palm on the bar, or it
    comes straight down 18-23 mm behind it (+x) and one finger lands on top of the bar, the other on
    the drawer front. Expert-only demos never visit those states, so the policy has no label there.
    On entering the lowering phase, a perturbed episode (with this probability) acts one of them
    out: ``behind_share`` of the misses move over to a point behind the handle and descend straight
    down onto the bar, the rest steer to a point beside and up to ``below`` under the handle. The
    miss steps are marked perturbed (training drops them); the expert's correction is kept. After a
    miss from behind that got stuck, the expert starts its plan over from ``restart_phase`` (lift
    off, approach again): straight at the handle from there would push the finger into the bar.
    """

    probability: float = 0.8
    lateral: tuple[float, float] = (0.004, 0.016)  # horizontal miss distance (m), uniform
    below: tuple[float, float] = (-0.024, 0.003)  # vertical offset from the handle (m), uniform
    behind_share: float = 0.5
    behind: tuple[float, float] = (0.021, 0.029)  # +x offset of the misses from behind (m), uniform
    behind_sideways: float = 0.012  # their |y| offset (m), uniform up to this
    behind_from: float = 0.06  # height above the handle they descend from (m)
    behind_down_to: float = -0.024  # ... and towards (m); most stop on the bar on the way
    max_steps: int = 40
    phase: str = "lower_to_handle"
    restart_phase: str = "approach_handle"
    site: str = "handle_site"

    def waypoints(self, rng: np.random.Generator, handle: np.ndarray) -> tuple[list[np.ndarray], bool]:
        """The points one miss steers through, and whether it comes from behind."""
        if rng.random() < self.behind_share:
            over = handle + np.array([rng.uniform(*self.behind), rng.uniform(-1.0, 1.0) * self.behind_sideways, 0.0])
            return [over + [0.0, 0.0, self.behind_from], over + [0.0, 0.0, self.behind_down_to]], True
        angle = rng.uniform(0.0, 2.0 * np.pi)
        distance = rng.uniform(*self.lateral)
        return [
            handle + np.array([distance * np.cos(angle), distance * np.sin(angle), rng.uniform(*self.below)])
        ], False

    def plan(self, rng: np.random.Generator, expert: ScriptedExpert) -> MissPlan:
        points, from_behind = self.waypoints(rng, expert.env.site_pos(self.site))
        return MissPlan(points, HALF_OPEN, "if_stuck" if from_behind else "never")


def _random_offset(rng: np.random.Generator, distance: tuple[float, float]) -> np.ndarray:
    """A horizontal offset of uniform length in ``distance`` at a uniform angle."""
    angle, length = rng.uniform(0.0, 2.0 * np.pi), rng.uniform(*distance)
    return np.array([length * np.cos(angle), length * np.sin(angle), 0.0])


@dataclass(frozen=True)
class KnobMiss:
    """The stove tasks' typical policy mistake: it comes down near the knob's centre instead of
    beside the lever (where the lever lies depends on the knob's angle, which only the images show)
    and stalls at ~88 mm with both finger pads on the knob cap, or on the lever (benchmarks/
    RESULTS.md, "Where its failures stall"). Acted out on entering the lowering phase: down towards
    a point ``distance`` from the knob's centre at lever height (within ~20 mm the pads land on the
    cap); the expert then lifts off and starts over from its approach."""

    probability: float = 0.8
    distance: tuple[float, float] = (0.0, 0.028)
    max_steps: int = 40
    phase: str = "lower_beside_lever"
    restart_phase: str = "approach_knob"

    def plan(self, rng: np.random.Generator, expert: ScriptedExpert) -> MissPlan:
        centre = expert.env.knob_center()
        at_lever = np.array([centre[0], centre[1], KNOB_LEVER_Z])
        return MissPlan([at_lever + _random_offset(rng, self.distance)], CLOSED, "always")


@dataclass(frozen=True)
class BowlMiss:
    """The bowl tasks' typical policy mistake: the gripper comes down to grasp height ``distance``
    from the bowl and closes on nothing (a trace showed it re-closing there for most of an episode).
    Acted out on entering the lowering phase: down beside the bowl, closed for ``close_steps``;
    the expert then opens, climbs back to its approach point above the bowl and grasps."""

    probability: float = 0.8
    distance: tuple[float, float] = (0.05, 0.14)
    close_steps: int = 6
    max_steps: int = 60
    phase: str = "lower_to_bowl"
    restart_phase: str = "approach_bowl"

    def plan(self, rng: np.random.Generator, expert: ScriptedExpert) -> MissPlan:
        at_grasp = expert.phases[expert.phase_index(self.phase)].target(expert.env)
        return MissPlan([at_grasp + _random_offset(rng, self.distance)], OPEN, "always", self.close_steps)


Miss = HandleMiss | KnobMiss | BowlMiss


@dataclass(frozen=True)
class Perturbation:
    """DART-style recovery data: now and then the expert's action is replaced for a few steps by a
    push in a random direction at the style's speed; the expert then corrects from wherever it
    ended up. Behaviour cloning on expert-only paths never sees the off-course states its own
    errors lead to; these bursts put corrective actions from such states into the demos. The
    pushed steps are marked, so training skips them (their actions are not the expert's).
    ``misses`` act out the mistakes a policy makes where a task needs precision (:class:`HandleMiss`;
    expert version 4 adds :class:`KnobMiss` and :class:`BowlMiss`); each names the phase it detours,
    so a task meets at most the one of its own plan.
    """

    start_probability: float = 0.05  # per eligible step, when no burst is running
    min_steps: int = 3
    max_steps: int = 8
    max_down: float = 0.3  # cap on the downward share of a push (keeps off the table)
    misses: tuple[Miss, ...] = (HandleMiss(),)

    def push(self, rng: np.random.Generator, speed: float) -> tuple[np.ndarray, int]:
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        direction[2] = max(direction[2], -self.max_down)
        return speed * direction, int(rng.integers(self.min_steps, self.max_steps + 1))

    def miss_for(self, phase: str) -> Miss | None:
        return next((miss for miss in self.misses if miss.phase == phase), None)


def perturbation_for_version(expert_version: int) -> Perturbation:
    """The suite's perturbation at an expert version that is still reproducible (3 or 4)."""
    if expert_version == 3:
        return Perturbation()
    if expert_version == 4:
        return Perturbation(misses=(HandleMiss(), KnobMiss(), BowlMiss()))
    raise ValueError(f"expert_version {expert_version!r} cannot be collected any more: expected 3 or 4")


class _MissRun:
    """The steps of one miss: through its points until the last, stuck or out of steps; then its
    gripper closes there for the plan's ``close_steps``."""

    def __init__(self, miss: Miss, expert: ScriptedExpert, rng: np.random.Generator):
        self.miss, self.expert = miss, expert
        self.plan = miss.plan(rng, expert)
        self.steps, self.last, self.stuck, self.closed = 0, expert.env.eef_pos(), False, 0

    @property
    def restarts_plan(self) -> bool:
        return self.plan.restart == "always" or (self.plan.restart == "if_stuck" and self.stuck)

    def act(self) -> np.ndarray | None:
        """The next miss action, or None once the miss is over."""
        if self.closed:
            return self._close()
        points, position = self.plan.points, self.expert.env.eef_pos()
        self.stuck = self.steps >= 3 and np.linalg.norm(position - self.last) < 5e-4
        if len(points) > 1 and np.linalg.norm(position - points[0]) < 0.004:
            points.pop(0)
        if self.steps >= self.miss.max_steps or self.stuck or np.linalg.norm(position - points[-1]) < 0.004:
            return self._close()
        self.steps, self.last = self.steps + 1, position
        return np.concatenate([self.expert.velocity_towards(points[0]), np.zeros(3), [self.plan.gripper]])

    def _close(self) -> np.ndarray | None:
        if self.closed >= self.plan.close_steps:
            return None
        self.closed += 1
        return np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, CLOSED])


def run_expert(
    env: TabletopEnv, seed: int, on_step: Callable | None = None, perturbation: Perturbation | None = None
) -> EpisodeResult:
    """One seeded expert episode; `on_step(obs, action)` is called before every env.step.

    With a `perturbation`, bursts of pushes replace the expert's action now and then (their own
    random stream, so the unperturbed parts of the episode draw the same expert noise), and one of
    its misses may detour the phase it names (the expert waits meanwhile)."""
    obs, _ = env.reset(seed=seed)
    expert = ScriptedExpert(env, np.random.default_rng([seed, 7]))
    push_rng = np.random.default_rng([seed, 11])
    miss_rng = np.random.default_rng([seed, 17])
    decided = perturbation is None  # one miss decision per episode
    missing: _MissRun | None = None
    actions, positions, pushed, success = [], [env.eef_pos()], [], False
    push, push_left = np.zeros(3), 0
    for _ in range(env.max_steps):
        miss = None if decided else perturbation.miss_for(expert.phase)
        if miss is not None:
            missing = _MissRun(miss, expert, miss_rng) if miss_rng.random() < miss.probability else None
            decided = True
        action = missing.act() if missing is not None else None
        if action is None:
            if missing is not None and missing.restarts_plan:
                expert.restart(missing.miss.restart_phase)
            missing = None
            action = expert.act()  # keeps the expert's phase machine and counters going
        elif push_left > 0:
            push_left = 0
        if (
            perturbation is not None
            and push_left == 0
            and missing is None
            and expert.phase.startswith(PERTURBABLE_PHASES)
            and push_rng.random() < perturbation.start_probability
        ):
            push, push_left = perturbation.push(push_rng, expert.speed)
        pushed.append(push_left > 0 or missing is not None)
        if push_left > 0:
            action = action.copy()
            action[:3] = np.clip(push, -1.0, 1.0)
            push_left -= 1
        if on_step is not None:
            on_step(obs, action)
        obs, _, success, truncated, _ = env.step(action)
        actions.append(action)
        positions.append(env.eef_pos())
        if success or truncated:
            break
    return EpisodeResult(
        bool(success), len(actions), np.array(actions), np.array(positions), np.array(pushed, dtype=bool)
    )


class ExpertPolicy:
    """The scripted expert behind the policy interface: a privileged upper bound for experiments.

    It reads the simulator, so the runner binds it to the env of each episode (`bind_env`).
    """

    name = "expert"

    def __init__(self, image_size: int = 64):
        self.image_size = image_size
        self._expert: ScriptedExpert | None = None

    def bind_env(self, env: TabletopEnv, seed: int) -> None:
        self._expert = ScriptedExpert(env, np.random.default_rng([seed, 7]))

    def act(self, observation: dict, instruction: str) -> np.ndarray:
        if self._expert is None:
            raise RuntimeError("ExpertPolicy.act called before bind_env: it needs the simulator")
        return self._expert.act()
