"""SAEs where a two-expert policy reads a concept: an activation store of pi0.5's action expert holds
every denoising step's chunk residual from the noise a rollout would draw, and an SAE feature set
in that expert acts only in the denoising steps its window names."""

from __future__ import annotations

import json
import runpy
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import yaml

from interp.activations import ActivationStoreError, collect_activations
from interp.activations.frames import Frame
from interp.adapters.tiny_vla import pi05_adapter
from interp.denoising import converted_observation, frame_noise
from interp.hooks import plain_hook, recorder
from interp.interventions import DenoisingWindow, SAEFeature
from interp.models.tiny_pi05.golden import pi05_observations
from rollouts.collect import CollectJob, collect
from sae.io import load_sae
from steering.experiment.validation import load_spec, validate_spec
from steering.vectors import load_vectors

LAYER, INSTRUCTION = 1, "turn on the stove quickly"


@pytest.fixture(scope="module")
def adapter(micro_pi05):
    return pi05_adapter(micro_pi05(n_action_steps=2))


@pytest.fixture(scope="module")
def frames(micro_pi05) -> list[Frame]:
    observations = pi05_observations(micro_pi05(), n=3, seed=5)
    at = [(0, 0), (0, 4), (1, 2)]  # (episode, step) of each frame
    return [Frame(e, t, "stove_on", INSTRUCTION, obs) for (e, t), obs in zip(at, observations)]


def _denoised_by_hand(adapter, frame: Frame) -> list[torch.Tensor]:
    """The action expert's block LAYER output in each denoising pass, by a bare module hook."""
    held: list[torch.Tensor] = []
    noise = frame_noise(adapter, frame.episode, frame.step)
    observation = converted_observation(adapter, frame.observation)
    with torch.no_grad(), plain_hook(adapter.block(LAYER, "action"), recorder(held)):
        adapter.chunk_rows([observation], [frame.instruction], noise)
    return held


def test_an_action_expert_store_holds_every_denoising_steps_chunk(adapter, frames, tmp_path: Path) -> None:
    out = tmp_path / "action.h5"
    result = collect_activations(adapter, frames, LAYER, "all", out, dtype="float32", expert="action")
    steps, chunk, width = adapter.denoise_steps, adapter.chunk_size, adapter.group("action").d_model
    assert width != adapter.d_model and result.rows == len(frames) * steps * chunk
    with h5py.File(out, "r") as f:  # read back with h5py, not the toolkit's reader
        acts = f["activations"][: int(f.attrs["n_rows"])]
        index = {key: f[f"index/{key}"][: len(acts)] for key in ("episode", "step", "position")}
        assert f.attrs["hook"] == f"{adapter.group('action').layers_path}.{LAYER}.output"
        assert int(f.attrs["d_model"]) == width
    per_frame = steps * chunk
    for i, frame in enumerate(frames):
        expected = torch.cat([h[0] for h in _denoised_by_hand(adapter, frame)]).numpy()
        rows = slice(i * per_frame, (i + 1) * per_frame)
        np.testing.assert_allclose(acts[rows], expected, rtol=1e-5, atol=1e-6)
        assert set(index["episode"][rows]) == {frame.episode} and set(index["step"][rows]) == {frame.step}
        assert index["position"][rows].tolist() == list(range(chunk)) * steps
    again = collect_activations(adapter, frames, LAYER, "all", out, dtype="float32", expert="action")
    assert (again.new_rows, again.skipped_frames) == (0, len(frames))  # resumed: nothing twice


def test_the_action_expert_takes_every_position_and_a_bad_expert_is_named(adapter, frames, tmp_path: Path) -> None:
    out = tmp_path / "x.h5"
    with pytest.raises(ActivationStoreError, match="positions 'instruction' with expert 'action'.*'all'"):
        collect_activations(adapter, frames, LAYER, "instruction", out, expert="action")
    with pytest.raises(Exception, match="no layer group 'vision'; it has knowledge, action"):
        collect_activations(adapter, frames, LAYER, "all", out, expert="vision")
    assert not out.exists()


@pytest.fixture(scope="module")
def action_sae(adapter, tmp_path_factory) -> Path:
    from sae_lens import StandardSAE
    from sae_lens.saes.standard_sae import StandardSAEConfig

    width = adapter.group("action").d_model
    sae = StandardSAE(StandardSAEConfig(d_in=width, d_sae=16))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        sae.W_enc.copy_(torch.randn(width, 16, generator=g) * 0.3)
        sae.W_dec.copy_(torch.randn(16, width, generator=g) * 0.3)
    path = tmp_path_factory.mktemp("sae") / "action"
    sae.save_model(path)
    return path


def test_an_sae_feature_in_the_action_expert_acts_in_its_window_only(adapter, frames, action_sae) -> None:
    """Set at denoising step 2: step 1's residual is the unsteered one, step 2's is moved by exactly
    the SAE's own feature change of the unsteered step-2 residual, and the chunk changes."""
    sae, frame, feature, value = load_sae(action_sae), frames[0], 3, 4.0
    clean = _denoised_by_hand(adapter, frame)
    steered = SAEFeature(LAYER, sae, feature, value, group="action", window=DenoisingWindow(steps=(2,)))
    with steered.apply(adapter):
        moved = _denoised_by_hand(adapter, frame)
    torch.testing.assert_close(moved[0], clean[0])
    with torch.no_grad():
        expected = clean[1] + sae.feature_change(clean[1].float(), feature, value)
    torch.testing.assert_close(moved[1], expected, rtol=1e-5, atol=1e-6)
    assert (moved[1] - clean[1]).abs().max() > 1e-3 and (moved[2] - clean[2]).abs().max() > 1e-4


def test_an_action_expert_sae_from_store_to_closed_loop_on_the_shipped_pi05(tmp_path: Path, cli) -> None:
    """activations --expert action -> sae pretrain -> site-vectors --expert action --sae -> an
    sae_feature condition in that expert, validated and run; the same SAE named at the knowledge
    expert is refused before any episode; and the paper-question benchmark writes a spec from these
    artifacts (laid out as its build.sh lays them out) that validates against the model."""
    demos = collect(CollectJob("stove_off", "", 1, 1, tmp_path / "d.hdf5", image_size=64))
    model, acts, sae_dir = "tiny-pi05-default", tmp_path / "action.h5", tmp_path / "saes" / "scratch_s0"
    where = ["--model", model, "--layer", "1", "--expert", "action"]
    rows = ["--demos", demos, "--positions", "all", "--stride", "40", "--out", acts, "--quiet"]
    assert (made := cli("activations", *where, *rows)).code == 0, made.err
    fit = ["--acts", acts, "--out", sae_dir, "--d-sae", "32", "--epochs", "1", "--batch-size", "32", "--quiet"]
    assert (trained := cli("sae", "pretrain", *fit)).code == 0, trained.err
    # the off-target direction the spec needs: stove_off has no height style, another direction serves
    for concept, style, extra in (
        ("faster", "quickly", ["--sae", sae_dir, "--sae-top-k", "2"]),
        ("higher", "slowly", []),
    ):
        contrast = ["--a", demos, "--a-style", style, "--b-style", "default", "--stride", "40", "--quiet", *extra]
        found = cli(
            "site-vectors", *where, *contrast, "--concept", concept, "--out", tmp_path / f"{concept}.safetensors"
        )
        assert found.code == 0, found.err
        assert f"{concept}: action L1 all (denoising steps all)" in found.out  # not the decode phase
    feature = load_vectors(tmp_path / "faster.safetensors").metadata["sae:scratch_s0:top_feature"]
    condition = {"name": "feature", "type": "sae_feature", "sae": str(sae_dir), "feature": feature, "alpha": 2.0}
    spec = {"model": model, "tasks": ["stove_off"], "episodes": 1, "max_steps": 4, "seed": 7, "image_size": 64}
    steered = {**condition, "layer": 1, "expert": "action", "steps": "first:2", "positions": "all"}
    (tmp_path / "ok.yaml").write_text(yaml.safe_dump({**spec, "conditions": [steered]}))
    run = cli("experiment", "run", tmp_path / "ok.yaml", "--out", tmp_path / "run", "--quiet")
    assert run.code == 0, run.err
    records = [json.loads(line) for line in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()]
    assert [(r["condition"], r["error"], r["length"]) for r in records] == [("feature@alpha=2.0", None, 4)]
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump({**spec, "conditions": [{**condition, "layer": 1}]}))
    bad = cli("experiment", "run", tmp_path / "bad.yaml", "--out", tmp_path / "bad", "--quiet")
    assert bad.code == 2 and "key 'sae'" in bad.err and "expected" in bad.err
    assert not (tmp_path / "bad" / "episodes.jsonl").exists()
    runpy.run_path("benchmarks/paper_question/write_spec.py")["main"](tmp_path, "tiny-pi05-action")
    comparison = load_spec(tmp_path / "comparison.yaml")
    validate_spec(comparison)
    by_name = {c["name"]: c for c in comparison.conditions}
    steering = {
        "residual",
        "sae_scratch",
        "sae_scratch_decoded",
        "sae_scratch_top2_decoded",
        "random",
        "height_direction",
    }
    assert set(by_name) == {"unsteered", *steering}
    assert all(by_name[n]["expert"] == "action" and by_name[n]["layer"] == 1 for n in steering)
    # the top-2 features' rows added get the residual direction's pushes (alphas rounded to 0.001)
    vectors, top2 = load_vectors(tmp_path / "faster.safetensors"), by_name["sae_scratch_top2_decoded"]
    norm = {
        c: float(np.linalg.norm(vectors.methods[by_name[c]["method"]].direction)) for c in ("residual", top2["name"])
    }
    assert top2["method"] == "sae:scratch_s0:dec_top2"
    np.testing.assert_allclose(
        np.array(top2["alpha"]) * norm[top2["name"]],
        np.array(by_name["residual"]["alpha"]) * norm["residual"],
        atol=0.0006 * norm[top2["name"]],
    )
