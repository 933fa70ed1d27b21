import importlib.util
import os
from typing import NamedTuple

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering through Mesa on CPU-only machines

if importlib.util.find_spec("lerobot") is not None:  # the lerobot profile: its workarounds go first, since
    from interp.adapters import (
        lerobot_compat,  # transformers imports the overlay's torchvision too
    )

    lerobot_compat.install()


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray", reason="the [ray] extra is installed by make test")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


class CliRun(NamedTuple):
    code: int
    out: str
    err: str


@pytest.fixture
def cli(capsys):
    """``cli(*args)``: ``vla-steer ARGS`` in this process (no console-script start-up per call): its
    exit code and what it printed to stdout and stderr from the call's start."""
    from steering.cli import main

    def run(*args: object) -> CliRun:
        capsys.readouterr()
        try:
            main([str(a) for a in args])
            code = 0
        except SystemExit as done:
            code = done.code if isinstance(done.code, int) else (0 if done.code is None else 1)
        return CliRun(code, *capsys.readouterr())

    return run
