import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering through Mesa on CPU-only machines


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray", reason="the [ray] extra is installed by make test")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()
