import importlib.util
import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering through Mesa on CPU-only machines

if importlib.util.find_spec("lerobot") is not None:  # the lerobot profile: its workarounds go first, since
    from interp.adapters import lerobot_compat      # transformers imports the overlay's torchvision too

    lerobot_compat.install()


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray", reason="the [ray] extra is installed by make test")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()
