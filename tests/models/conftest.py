"""Shared fixtures: a small tokenizer, a small random TinyVLA, fake observations, tiny demos, and the
bug golden outputs guard against (a dropped KV cache)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from interp import hf_compat
from interp.models.corpus import build_corpus
from interp.models.tiny_vla import NormStats, TinyVLA, TinyVLAConfig
from interp.models.tokenizer import train_tokenizer


@pytest.fixture(scope="session")
def tokenizer():
    return train_tokenizer(build_corpus(seed=0, n_sentences=500))


def small_config(vocab_size: int, **kw) -> TinyVLAConfig:
    args = dict(
        vocab_size=vocab_size,
        d_model=32,
        n_layers=2,
        n_heads=2,
        n_kv_heads=2,
        d_ffn=64,
        image_size=32,
        cameras=("agentview", "eye_in_hand"),
        image_tokens=(4, 2),
        encoder_channels=(8, 16),
        scene_dim=3,
    )
    args.update(kw)
    return TinyVLAConfig(**args)


@pytest.fixture(scope="session")
def small_vla(tokenizer) -> TinyVLA:
    rng = np.random.default_rng(0)
    stats = NormStats.from_arrays(rng.uniform(-0.8, 0.8, (200, 7)), rng.normal(0, 0.1, (200, 9)))
    stats = stats.with_scene(["bowl.x", "bowl.y", "drawer"], rng.normal(0, 0.05, (200, 3)))
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = TinyVLA(small_config(len(tokenizer)), tokenizer, stats)
        # Random init gives near-uniform logits; scale the head so greedy choices are well separated.
        model.language_model.lm_head.weight.data.mul_(30)
    return model.eval()


def fake_obs(seed: int, size: int = 32) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "agentview_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "robot_states": rng.normal(0, 0.1, 9),
    }


@pytest.fixture(scope="session")
def tiny_demos(tmp_path_factory):
    """2 tasks x 4 expert episodes at 32x32, written by the real collector."""
    from rollouts.collect import CollectJob, collect

    out = tmp_path_factory.mktemp("tiny_demos")
    for task, style in (("stove_on", ""), ("open_drawer", "quickly")):
        collect(CollectJob(task, style, 4, 7, out / f"{task}_{style or 'default'}.hdf5", 32))
    return out


def drop_cache(monkeypatch) -> None:
    """The bug golden outputs guard against: the KV cache never reaches the decoder (as a ``cache=``
    keyword that a transformers release swallows into ``**kwargs``)."""
    keep = hf_compat.forward_kwargs

    def dropping(module, **kwargs):
        out = keep(module, **kwargs)
        for name in hf_compat.CACHE_NAMES:
            out.pop(name, None)
        return out

    monkeypatch.setattr(hf_compat, "forward_kwargs", dropping)


@pytest.fixture
def cache_dropped(monkeypatch):
    drop_cache(monkeypatch)
