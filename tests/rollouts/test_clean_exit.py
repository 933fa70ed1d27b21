"""Runs end clean: no MuJoCo EGL renderer outlives the EGL display, so no process prints
`Exception ignored in ... Renderer.__del__ ... EGLError` at exit."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from rollouts.env import TabletopEnv, close_renderers

NOISE = ("Exception ignored", "EGLError", "Traceback")


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def _assert_clean(result: subprocess.CompletedProcess, what: str) -> None:
    assert result.returncode == 0, f"{what}: {result.stderr[-3000:]}"
    found = [word for word in NOISE if word in result.stderr]
    assert not found, f"{what}: {found} in stderr:\n{result.stderr[-3000:]}"


def _cli(*args: str) -> list[str]:
    """The `vla-steer` console script's target, run by this interpreter."""
    return [sys.executable, "-c", "from steering.cli import main; main()", *args]


def test_cli_commands_end_without_egl_tracebacks(tmp_path):
    """collect, evaluate and an in-process (workers=1) experiment, each in its own process."""
    spec = {
        "name": "clean",
        "model": "random",
        "tasks": ["stove_on"],
        "episodes": 1,
        "seed": 0,
        "max_steps": 3,
        "image_size": 32,
        "gifs": 0,
        "conditions": [{"name": "unsteered", "type": "unsteered"}],
    }
    (tmp_path / "spec.yaml").write_text(json.dumps(spec))  # JSON is YAML
    commands = {
        "collect": [
            "collect",
            "--out",
            str(tmp_path / "demo.hdf5"),
            "--task",
            "stove_on",
            "--episodes",
            "1",
            "--image-size",
            "32",
            "--quiet",
        ],
        "evaluate": [
            "evaluate",
            "--model",
            "random",
            "--task",
            "stove_on",
            "--episodes",
            "1",
            "--max-steps",
            "3",
            "--out",
            str(tmp_path / "eval"),
            "--quiet",
        ],
        "experiment": [
            "experiment",
            "run",
            str(tmp_path / "spec.yaml"),
            "--out",
            str(tmp_path / "exp"),
            "--workers",
            "1",
            "--quiet",
        ],
    }
    for name, args in commands.items():
        _assert_clean(_run(_cli(*args), tmp_path), name)
    assert (tmp_path / "demo.hdf5").is_file() and (tmp_path / "eval" / "summary.json").is_file()
    assert (tmp_path / "exp" / "summary.json").is_file()


LEAKY = textwrap.dedent("""
    import weakref

    class Early:
        pass

    early = Early()
    weakref.finalize(early, lambda: None)   # as pytest and many libraries do before any rendering

    from rollouts.env import TabletopEnv

    kept = TabletopEnv("stove_on", image_size=32)   # alive until the interpreter exits
    kept.reset(seed=0)
    cycle = TabletopEnv("open_drawer", image_size=32)
    cycle.reset(seed=1)
    cycle.me = cycle                                # collected only at shutdown
    del cycle
    print("rendered")
""")


def test_envs_left_open_at_exit_are_closed_before_egl_is_torn_down(tmp_path):
    """Nobody closed these envs; the env module's exit hook still frees their GL contexts while
    EGL is alive. (Before it, this script printed two EGLError tracebacks per env.)"""
    script = tmp_path / "leaky.py"
    script.write_text(LEAKY)
    result = _run([sys.executable, str(script)], tmp_path)
    _assert_clean(result, "leaky.py")
    assert "rendered" in result.stdout


def test_close_renderers_closes_every_open_env_and_close_is_idempotent():
    env = TabletopEnv("stove_on", image_size=32)
    other = TabletopEnv("stove_on", render_images=False)
    try:
        env.reset(seed=0)
        other.reset(seed=0)
        assert env._renderer is not None and other._renderer is None
        assert close_renderers() >= 1
        assert env._renderer is None
        assert close_renderers() == 0
        obs, _ = env.reset(seed=0)  # rendering again opens a new renderer
        assert obs["agentview_image"].shape == (32, 32, 3) and env._renderer is not None
    finally:
        env.close()
        env.close()
        other.close()
    with TabletopEnv("stove_on", image_size=32) as scoped:  # gymnasium's context manager closes it
        scoped.reset(seed=0)
        assert scoped._renderer is not None
    assert scoped._renderer is None
