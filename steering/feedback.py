"""Steering strength set by feedback: a PID controller that holds the end effector's speed at a target.

A fixed alpha either under-steers or breaks episodes; here each episode's alpha is set before each
step from what the robot has done (CTRL-STEER's idea). The measured speed is the mean displacement
per step of the end effector over the last ``window`` steps, read from consecutive observations
(``robot0_eef_pos``) as :func:`rollouts.metrics.episode_metrics` reads the path. The target is
``target_ratio`` times ``reference``, the unsteered displacement per step (metres per step; measure
it first: the ``displacement_per_step`` mean of an unsteered run of the same model and task).

Each step, once ``window`` displacements are known (before that: ``alpha_init``)::

    error      = target_ratio - measured / reference          (dimensionless)
    integral'  = integral + error
    raw        = alpha_init + kp * error + ki * integral' + kd * (error - previous error)
    alpha      = raw clamped to [-alpha_max, alpha_max]

and the integral keeps ``integral'`` unless the clamp bit and the error pushes further into it
(anti-windup). The derivative is 0 at the first controlled step. A direction whose positive
alpha speeds the robot up (the ``faster`` vectors) then needs positive gains for either target:
a ratio below 1 drives alpha negative.

``gate`` > 0 pushes only while the robot moves freely: when the measured speed is below ``gate``
times ``reference``, the step's alpha is 0 and the controller's state is held. A speed target reads
the policy's own slow phases (reaching a handle, grasping, pressing) as "too slow" and pushes
hardest there; the gate keeps the push out of them. With ``kp`` and ``ki`` 0 the controller is a
fixed ``alpha_init`` switched off in those phases.

``every`` > 1 updates the alpha only at steps 0, every, 2 * every, ... of an episode and holds it in
between. That is the loop a policy that plans a chunk and executes ``n_action_steps`` of it needs
(``every`` = ``n_action_steps``, ``window`` the same): its alpha acts only when it plans, so a
controller updated at every step integrates errors the alpha cannot answer and oscillates between
its clamps; once per plan, each update reads the speed of the chunk the last alpha produced.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

#: The observation key of the end effector's position (what the speed is measured on).
EEF_KEY = "robot0_eef_pos"


@dataclass(frozen=True)
class SpeedFeedback:
    """The settings of a speed controller (see the module docstring); ``controller()`` makes one
    episode's."""

    reference: float
    target_ratio: float
    alpha_max: float
    kp: float = 10.0
    ki: float = 2.0
    kd: float = 0.0
    window: int = 5
    alpha_init: float = 0.0
    every: int = 1  # steps between updates (a chunked policy's n_action_steps: once per plan)
    gate: float = 0.0  # below this ratio of the reference speed, alpha 0 (0: never)

    @property
    def target(self) -> float:
        """The displacement per step aimed at (metres)."""
        return self.target_ratio * self.reference

    def controller(self) -> SpeedController:
        return SpeedController(self)


@dataclass
class SpeedController:
    """One episode's controller: ``update(observation)`` is the alpha of the step about to be taken."""

    settings: SpeedFeedback
    steps: list[float] = field(default_factory=list)  # displacement of each step so far (metres)
    integral: float = 0.0
    previous_error: float | None = None
    last_position: np.ndarray | None = None
    alpha: float | None = None  # the alpha held since the last update

    def update(self, observation: Mapping[str, Any]) -> float:
        s = self.settings
        position = np.asarray(observation[EEF_KEY], dtype=np.float64).reshape(3)
        if self.last_position is not None:
            self.steps.append(float(np.linalg.norm(position - self.last_position)))
        self.last_position = position
        if self.alpha is not None and len(self.steps) % s.every:  # between updates: held
            return self.alpha
        self.alpha = self._control()
        return self.alpha

    def _control(self) -> float:
        s = self.settings
        if len(self.steps) < s.window:  # warming up: too few steps to measure a speed
            return self._clamp(s.alpha_init)
        measured = float(np.mean(self.steps[-s.window :]))
        if measured < s.gate * s.reference:  # the policy's own slow phase: no push, state held
            return 0.0
        error = s.target_ratio - measured / s.reference
        derivative = 0.0 if self.previous_error is None else error - self.previous_error
        self.previous_error = error
        integral = self.integral + error
        raw = s.alpha_init + s.kp * error + s.ki * integral + s.kd * derivative
        alpha = self._clamp(raw)
        if alpha == raw or np.sign(error) != np.sign(raw):  # no windup while the clamp holds
            self.integral = integral
        return alpha

    def _clamp(self, alpha: float) -> float:
        return float(min(max(alpha, -self.settings.alpha_max), self.settings.alpha_max)) + 0.0  # never -0.0
