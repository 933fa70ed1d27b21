"""Gymnasium environment of the embedded tabletop kitchen, with LIBERO's observations and actions.

Action: LIBERO's 7-D delta action (dx, dy, dz, droll, dpitch, dyaw, gripper) in [-1, 1] at 20 Hz.
Translation maps to a gripper velocity of `MAX_SPEED * a[:3]`; the gripper has no rotational joints,
so a[3:6] are accepted and ignored; a[6] = -1 opens the jaws fully, +1 closes them (LIBERO's sign).
The controller keeps no hidden state (velocity targets, finger targets come from the action), so
`set_sim_state(get_sim_state())` restores the episode exactly, as with LIBERO's `states`.

Images are returned upright; LIBERO's files store them turned 180 degrees, which `rollouts.datasets`
handles on write and read.
"""

from __future__ import annotations

import atexit
import os
import weakref
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from rollouts import tasks as T

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering on CPU-only machines (Mesa)
# Mesa's software rasterizer renders on the calling thread: for the policy's small frames its helper
# threads cost more than they save, and they would compete with the policy and the other envs
# (benchmarks/rasterizer_threads.py)
os.environ.setdefault("LP_NUM_THREADS", "0")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
from gymnasium import spaces  # noqa: E402

CONTROL_HZ = 20
PHYSICS_SUBSTEPS = 25  # 0.002 s timestep x 25 = 0.05 s per control step
MAX_SPEED = 0.4  # m/s at |a| = 1, i.e. 2 cm per control step
FINGER_OPEN = 0.04  # finger slide travel (m) when fully open
DEFAULT_MAX_STEPS = 400
CAMERAS = ("agentview", "robot0_eye_in_hand")
HOME = np.array([-0.15, 0.0, 0.25])  # gripper_base body position in the XML (slide qpos = offset)
TABLE_Z = 0.0


def scene_path() -> Path:
    return Path(str(resources.files("rollouts") / "scenes" / "tabletop_kitchen.xml"))


class TabletopEnv(gym.Env):
    """LIBERO-style tabletop kitchen: drawer, stove knob, bowl, plate and a distractor."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        task: str = "open_drawer",
        style: str = "",
        image_size: int = 128,
        cameras: tuple[str, ...] = CAMERAS,
        render_images: bool = True,
        max_steps: int = DEFAULT_MAX_STEPS,
        render_mode: str | None = "rgb_array",
    ):
        self.task = T.get_task(task)
        self.style = T.parse_style(style, task)
        self.instruction = T.instruction_for(task, self.style)
        self.image_size, self.cameras = int(image_size), tuple(cameras)
        self.render_images, self.max_steps, self.render_mode = render_images, max_steps, render_mode
        self.model_xml = scene_path().read_text()
        self.model = mujoco.MjModel.from_xml_path(str(scene_path()))
        self.data = mujoco.MjData(self.model)
        self._ids = _SceneIndex(self.model)
        self._renderer: mujoco.Renderer | None = None
        self._steps = 0
        self.action_space = spaces.Box(-1.0, 1.0, shape=(7,), dtype=np.float32)
        self.observation_space = self._make_observation_space()

    # ----- Gymnasium API -------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "init_state" in options:
            self.set_sim_state(np.asarray(options["init_state"], dtype=np.float64))
        else:
            self._randomise_initial_state()
        self._steps = 0
        return self._observation(), self._info()

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(7), -1.0, 1.0)
        self._apply_action(action)
        mujoco.mj_step(self.model, self.data, nstep=PHYSICS_SUBSTEPS)
        # mj_step leaves positions-derived quantities one substep stale; observations, rendering and
        # success must all describe the state that get_sim_state() returns.
        mujoco.mj_forward(self.model, self.data)
        self._steps += 1
        success = self.is_success()
        truncated = self._steps >= self.max_steps and not success
        return self._observation(), float(success), success, truncated, self._info(success)

    def render(self) -> np.ndarray:
        return self.render_camera("agentview")

    def close(self) -> None:
        """Free the renderer's GL context (rendering again opens a new one); safe to call twice."""
        renderer, self._renderer = self._renderer, None
        _OPEN_RENDERERS.discard(self)
        if renderer is not None:
            renderer.close()

    # ----- LIBERO-style state access ---------------------------------------------------------
    def get_sim_state(self) -> np.ndarray:
        """Flattened MuJoCo state [time, qpos, qvel], exactly LIBERO's `states` layout."""
        return np.concatenate([[self.data.time], self.data.qpos, self.data.qvel]).astype(np.float64)

    def set_sim_state(self, state: np.ndarray) -> None:
        nq, nv = self.model.nq, self.model.nv
        if state.shape != (1 + nq + nv,):
            raise ValueError(f"sim state must have shape ({1 + nq + nv},), got {state.shape}")
        self.data.time = state[0]
        self.data.qpos[:] = state[1 : 1 + nq]
        self.data.qvel[:] = state[1 + nq :]
        self.data.act[:] = 0
        mujoco.mj_forward(self.model, self.data)

    @property
    def state_dim(self) -> int:
        return 1 + self.model.nq + self.model.nv

    # ----- scene quantities (used by experts, metrics and success) ----------------------------
    def eef_pos(self) -> np.ndarray:
        return self.data.site_xpos[self._ids.grip_site].copy()

    def gripper_qpos(self) -> np.ndarray:
        return self.data.qpos[self._ids.finger_qpos].copy()

    def drawer_qpos(self) -> float:
        return float(self.data.qpos[self._ids.drawer_qpos])

    def knob_qpos(self) -> float:
        return float(self.data.qpos[self._ids.knob_qpos])

    def scene_readout(self) -> dict[str, float]:
        """What the task concepts move, read now: the drawer's slide (m; negative is open), the knob's
        angle (rad; larger is on) and how far the bowl is in front of the plate (m; negative: behind)."""
        return {
            "drawer_slide": round(self.drawer_qpos(), 6),
            "knob_angle": round(self.knob_qpos(), 6),
            "bowl_front_of_plate": round(-float(_bowl_offset(self)[0]), 6),
        }

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.xpos[self.model.body(name).id].copy()

    def site_pos(self, name: str) -> np.ndarray:
        return self.data.site_xpos[self.model.site(name).id].copy()

    def knob_center(self) -> np.ndarray:
        return self.body_pos("knob")

    def bowl_in_gripper_contact(self) -> bool:
        """True while either finger pad touches the bowl."""
        ids = self._ids
        for i in range(self.data.ncon):
            pair = {self.data.contact[i].geom1, self.data.contact[i].geom2}
            if ids.bowl_geom in pair and pair & ids.finger_geoms:
                return True
        return False

    def is_success(self) -> bool:
        return _SUCCESS[self.task.name](self)

    def bowl_resting(self) -> bool:
        bowl_vel = self.data.qvel[self._ids.bowl_qvel : self._ids.bowl_qvel + 3]
        return (
            not self.bowl_in_gripper_contact()
            and float(np.linalg.norm(bowl_vel)) < 0.05
            and self.body_pos("bowl")[2] < 0.06
        )

    # ----- rendering ---------------------------------------------------------------------------
    def render_camera(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
            _track_renderer(self)
        self._update_burner_colour()
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render().copy()

    def _update_burner_colour(self) -> None:
        lit = self.knob_qpos() >= T.KNOB_ON_AT
        self.model.geom_rgba[self._ids.burner_geom] = (0.95, 0.25, 0.05, 1) if lit else (0.3, 0.3, 0.32, 1)

    # ----- internals ---------------------------------------------------------------------------
    def _apply_action(self, action: np.ndarray) -> None:
        self.data.ctrl[0:3] = action[:3] * MAX_SPEED
        opening = FINGER_OPEN * (1.0 - action[6]) / 2.0
        self.data.ctrl[3], self.data.ctrl[4] = opening, -opening

    def _observation(self) -> dict[str, np.ndarray]:
        eef_pos, gripper = self.eef_pos(), self.gripper_qpos()
        eef_quat = _EEF_QUAT_XYZW.copy()
        obs = {
            "robot0_eef_pos": eef_pos,
            "robot0_eef_quat": eef_quat,
            "robot0_gripper_qpos": gripper,
            "robot0_joint_pos": self.data.qpos[self._ids.arm_qpos].copy(),
            "robot_states": np.concatenate([gripper, eef_pos, eef_quat]),
        }
        if self.render_images:
            obs["agentview_image"] = self.render_camera("agentview")
            obs["robot0_eye_in_hand_image"] = self.render_camera("robot0_eye_in_hand")
        return obs

    def _info(self, success: bool | None = None) -> dict[str, Any]:
        return {
            "success": self.is_success() if success is None else success,
            "instruction": self.instruction,
            "task": self.task.name,
            "style": self.style.name,
            "step": self._steps,
        }

    def _make_observation_space(self) -> spaces.Dict:
        vec = lambda n: spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float64)  # noqa: E731
        space = {
            "robot0_eef_pos": vec(3),
            "robot0_eef_quat": vec(4),
            "robot0_gripper_qpos": vec(2),
            "robot0_joint_pos": vec(3),
            "robot_states": vec(9),
        }
        if self.render_images:
            img = spaces.Box(0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8)
            space["agentview_image"] = img
            space["robot0_eye_in_hand_image"] = img
        return spaces.Dict(space)

    def _randomise_initial_state(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        sample_initial_state(self, self.np_random)
        self.data.ctrl[:] = 0
        self.data.ctrl[3], self.data.ctrl[4] = FINGER_OPEN, -FINGER_OPEN
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_step(self.model, self.data, nstep=10)  # let objects settle onto the table
        self.data.qvel[:] = 0
        self.data.time = 0.0
        mujoco.mj_forward(self.model, self.data)


# Envs whose renderer is open. MuJoCo's EGL backend registers `eglTerminate` with atexit when it
# makes its first context; a renderer still open after that (an env a test, a worker dict or a
# crashed command still holds) fails to free its context and MuJoCo's `Renderer.__del__` prints an
# "Exception ignored ... EGLError" traceback at exit. So the first renderer also registers
# `close_renderers` with atexit: registered later, it runs earlier (atexit is LIFO), while the EGL
# display is still alive. Callers should still close their envs (`env.close()`, `with env:`).
_OPEN_RENDERERS: "weakref.WeakSet[TabletopEnv]" = weakref.WeakSet()
_EXIT_HOOK: list[bool] = []


def _track_renderer(env: "TabletopEnv") -> None:
    _OPEN_RENDERERS.add(env)
    if not _EXIT_HOOK:  # after mujoco.Renderer(): EGL's own atexit hook exists now
        atexit.register(close_renderers)
        _EXIT_HOOK.append(True)


def close_renderers() -> int:
    """Close every TabletopEnv renderer still open in this process; returns how many were."""
    envs = list(_OPEN_RENDERERS)
    for env in envs:
        env.close()
    return len(envs)


# The gripper frame is world-aligned (no rotation joints): identity quaternion, robosuite's xyzw order.
_EEF_QUAT_XYZW = np.array([0.0, 0.0, 0.0, 1.0])


class _SceneIndex:
    """Addresses of the joints, geoms and sites the env reads every step."""

    def __init__(self, model: mujoco.MjModel):
        qadr = lambda j: int(model.jnt_qposadr[model.joint(j).id])  # noqa: E731
        self.arm_qpos = [qadr(f"robot0_slide_{a}") for a in "xyz"]
        self.finger_qpos = [qadr("robot0_finger_joint1"), qadr("robot0_finger_joint2")]
        self.drawer_qpos = qadr("top_drawer_slide")
        self.knob_qpos = qadr("stove_knob_hinge")
        self.free_qpos = {name: qadr(f"{name}_joint") for name in ("bowl", "plate", "ketchup")}
        self.bowl_qvel = int(model.jnt_dofadr[model.joint("bowl_joint").id])
        self.grip_site = model.site("grip_site").id
        self.bowl_geom = model.geom("bowl_body").id
        self.burner_geom = model.geom("burner").id
        self.finger_geoms = {model.geom("finger_left_pad").id, model.geom("finger_right_pad").id}


def sample_initial_state(env: TabletopEnv, rng: np.random.Generator) -> None:
    """Random object poses within task-valid ranges; the task decides drawer and knob."""
    qpos, ids, task = env.data.qpos, env._ids, env.task.name
    qpos[ids.arm_qpos] = rng.uniform([-0.03, -0.04, -0.03], [0.03, 0.04, 0.02])
    qpos[ids.finger_qpos] = (FINGER_OPEN, -FINGER_OPEN)
    qpos[ids.drawer_qpos] = rng.uniform(-0.16, -0.13) if task == "close_drawer" else rng.uniform(-0.004, 0)
    qpos[ids.knob_qpos] = rng.uniform(0.75, 1.05) if task == "stove_off" else rng.uniform(0.0, 0.08)
    plate = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.05)])
    bowl = plate + [rng.uniform(-0.09, -0.03), rng.uniform(0.12, 0.17)]
    ketchup = np.array([rng.uniform(-0.2, -0.13), rng.uniform(-0.26, -0.2)])
    for name, xy, z in (("plate", plate, 0.005), ("bowl", bowl, 0.022), ("ketchup", ketchup, 0.04)):
        adr = ids.free_qpos[name]
        yaw = rng.uniform(-np.pi, np.pi)
        qpos[adr : adr + 3] = (xy[0], xy[1], z)
        qpos[adr + 3 : adr + 7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))


def _bowl_offset(env: TabletopEnv) -> np.ndarray:
    return env.body_pos("bowl") - env.body_pos("plate")


def _bowl_beside(env: TabletopEnv, sign: float) -> bool:
    dx, dy, _ = _bowl_offset(env)
    return env.bowl_resting() and T.BESIDE_MIN <= sign * dx <= T.BESIDE_MAX and abs(dy) <= T.BESIDE_LATERAL


def _bowl_on_plate(env: TabletopEnv) -> bool:
    dx, dy, dz = _bowl_offset(env)
    return env.bowl_resting() and float(np.hypot(dx, dy)) < T.ON_PLATE_RADIUS and dz > 0.022


_SUCCESS = {
    "open_drawer": lambda env: env.drawer_qpos() < T.DRAWER_OPEN_BELOW,
    "close_drawer": lambda env: env.drawer_qpos() > T.DRAWER_CLOSED_ABOVE,
    "stove_on": lambda env: env.knob_qpos() >= T.KNOB_ON_AT,
    "stove_off": lambda env: env.knob_qpos() < T.KNOB_OFF_BELOW,
    "bowl_on_plate": _bowl_on_plate,
    "bowl_front_of_plate": lambda env: _bowl_beside(env, -1.0),
    "bowl_behind_plate": lambda env: _bowl_beside(env, +1.0),
}


def task_success(env: TabletopEnv, task: str) -> bool:
    """Whether ``task``'s goal holds in ``env``, whatever task the env was built for (the scene is
    shared: a prompt test checks the source task's goal in another task's episode)."""
    return _SUCCESS[T.get_task(task).name](env)


def register_envs() -> None:
    """Register `vla_steer/Tabletop-v0` with Gymnasium (idempotent; also run by the entry point)."""
    env_id = "vla_steer/Tabletop-v0"
    if env_id not in gym.registry:
        gym.register(
            id=env_id, entry_point="rollouts.env:TabletopEnv", max_episode_steps=None, disable_env_checker=True
        )


register_envs()
