"""Directions where a two-expert policy reads a concept: `site-vectors --expert action` takes the
action expert's residual during denoising from the same flow noise on both sides of a contrast, and
the spec it leads to puts the vector back in that expert."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from interp.adapters.tiny_vla import pi05_adapter
from interp.denoising import frame_noise
from interp.flow_patching import prepare_frame
from interp.hooks import Site
from interp.models.tiny_pi05.golden import pi05_observations
from interp.patching import ContrastPair, Side
from rollouts.collect import CollectJob, collect
from steering.experiment.steer_specs import check_preset
from steering.vectors import VectorsError, vectors_from_frames

A, B = "turn on the stove quickly", "turn on the stove"


@pytest.fixture(scope="module")
def adapter(micro_pi05):
    return pi05_adapter(micro_pi05(n_action_steps=2))


@pytest.fixture(scope="module")
def observations(micro_pi05):
    return pi05_observations(micro_pi05(), n=4, seed=3)  # frame k of episode e: observations[2 * e + k]


def _episodes(instruction: str, observations: list) -> list:
    return [[(instruction, observations[2 * e + k]) for k in range(2)] for e in range(2)]


def test_the_action_expert_direction_is_the_patching_difference_of_the_same_frames_and_noise(adapter, observations):
    vectors = vectors_from_frames(
        adapter, _episodes(A, observations), _episodes(B, observations), "faster", 1, {}, expert="action"
    )
    site = Site("resid", 1, "action")
    per_episode = []
    for e in range(2):
        frames = []
        for k in range(2):
            noise = frame_noise(adapter, e, k * adapter.n_action_steps)  # plan k of a rollout seeded e
            pair = ContrastPair(Side(A, observations[2 * e + k]), Side(B, observations[2 * e + k]))
            frames.append(prepare_frame(adapter, pair, noise, [site]).difference[site])
        per_episode.append(torch.stack(frames).mean(0))
    expected = torch.stack(per_episode).mean(0).numpy()
    direction = vectors.methods["residual"].direction
    assert direction.shape == (adapter.group("action").d_model,) != (adapter.d_model,)
    np.testing.assert_allclose(direction, expected, rtol=1e-4, atol=1e-6)
    assert vectors.metadata | {"expert": "action", "steps": "all", "phase": "every_step"} == vectors.metadata


def test_identical_sides_give_exactly_zero_because_the_noise_is_shared(adapter, observations):
    same = _episodes(A, observations)
    vectors = vectors_from_frames(adapter, same, same, "none", 0, {}, expert="action")
    assert not np.any(vectors.methods["residual"].direction)


def test_an_unknown_expert_is_named(adapter, observations):
    with pytest.raises(VectorsError, match="expert 'vision'.*layer groups knowledge, action"):
        frames = _episodes(A, observations)
        vectors_from_frames(adapter, frames, frames, "x", 0, {}, expert="vision")


def test_site_vectors_to_steer_spec_on_the_shipped_pi05(tmp_path: Path, cli) -> None:
    demos = collect(CollectJob("stove_off", "", 1, 1, tmp_path / "d.hdf5", image_size=64))
    common = ["--model", "tiny-pi05-default", "--a", str(demos), "--a-style", "quickly", "--b-style", "default"]
    bad = cli(
        "site-vectors",
        *common,
        "--expert",
        "action",
        "--layer",
        "9",
        "--concept",
        "f",
        "--out",
        str(tmp_path / "x.safetensors"),
    )
    assert bad.code == 2 and "--layer 9: tiny-pi05-default action has layers 0..3" in bad.err
    out = tmp_path / "faster.safetensors"
    made = cli(
        "site-vectors",
        *common,
        "--expert",
        "action",
        "--layer",
        "1",
        "--concept",
        "faster",
        "--stride",
        "40",
        "--out",
        str(out),
        "--quiet",
    )
    assert made.code == 0, made.err
    assert "faster: action L1 all (denoising steps all)" in made.out  # its steps, not a decode phase
    spec = tmp_path / "faster.yaml"
    written = cli(
        "steer-spec", "--vectors", str(out), "--model", "tiny-pi05-default", "--alpha", "1", "--out", str(spec)
    )
    assert written.code == 0, written.err
    raw = yaml.safe_load(spec.read_text())
    assert (raw["expert"], raw["steps"], raw["layer"], raw["positions"]) == ("action", "all", 1, "all")
    assert check_preset(spec) == []  # the action expert's width and layers, not the knowledge expert's
