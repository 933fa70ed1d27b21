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


@pytest.fixture(scope="session")
def micro_pi05():
    """``micro_pi05(**fields)``: a micro tiny pi0.5 with random weights (seed 0: width 64, 2 layers, a
    chunk of 4 denoised in 3 steps, 32 px cameras), its config's ``fields`` replaced."""
    from dataclasses import replace

    import torch

    from interp.models.corpus import build_corpus
    from interp.models.tiny_pi05 import TinyPI05Config, TinyPI05Policy
    from interp.models.train_pi05 import pi05_tokenizer

    tokenizer = pi05_tokenizer(build_corpus(seed=1, n_sentences=200))
    sizes = dict(width=64, depth=2, ffn=128, head_dim=16, expert_width=32, expert_ffn=64)
    base = TinyPI05Config(
        vocab_size=len(tokenizer), **sizes, image_size=32, vision_width=32, vision_depth=1, chunk=4, denoise_steps=3
    )

    def build(**fields):
        torch.manual_seed(0)
        return TinyPI05Policy(replace(base, **fields), tokenizer).eval()

    return build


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
