"""interp.interventions, steering.probe_steer: specs applied through the hooks, and the open-loop probe end to end on
the OpenVLA-layout model with a small LIBERO-format file."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch

from interp.hooks import Site, add_vector, capture, override_neurons
from interp.interventions import (
    NeuronOverride,
    VectorAdd,
    action_bins,
    apply_interventions,
)
from interp.token_space import find_cluster, random_like
from rollouts.datasets import open_demos
from steering.probe_steer import SteerProbeConfig, probe_steer
from vla_steer.errors import VlaSteerError


@torch.no_grad()
def test_specs_equal_the_hooks_they_stand_for(llama_adapter, no_hooks_left) -> None:
    adapter = llama_adapter
    inputs = adapter.build_inputs("open the drawer")
    flat = [3, 64 + 10, 64 + 11]  # layer 0 neuron 3, layer 1 neurons 10 and 11
    vector = torch.linspace(-1, 1, adapter.d_model)
    specs = [NeuronOverride(tuple(flat), 4.0, phase="prefill"), VectorAdd(1, vector, scale=0.5, positions="last")]
    with apply_interventions(adapter, specs):
        via_specs = adapter.forward(inputs)
    with (
        override_neurons(adapter, {0: [3], 1: [10, 11]}, 4.0, phase="prefill"),
        add_vector(adapter, Site("resid", 1), vector, 0.5, positions="last"),
    ):
        via_hooks = adapter.forward(inputs)
    torch.testing.assert_close(via_specs, via_hooks)
    assert not torch.allclose(via_specs, adapter.forward(inputs))
    no_hooks_left(adapter.module)
    with pytest.raises(VlaSteerError, match="flat index 128 out of range"):
        NeuronOverride((128,), 1.0).apply(adapter)


@torch.no_grad()
def test_override_from_cluster_sets_its_neurons(llama_adapter) -> None:
    cluster = find_cluster(llama_adapter, "fast", method="knn", size=6).cluster
    spec = NeuronOverride.from_cluster(cluster, 7.0)
    assert spec.by_layer(64) == cluster.by_layer()
    wanted = [Site("ffn", layer) for layer in cluster.by_layer()]
    with spec.apply(llama_adapter), capture(llama_adapter, wanted) as cap:
        llama_adapter.forward(llama_adapter.build_inputs("pick up the bowl"))
    for layer, neurons in cluster.by_layer().items():
        assert torch.all(cap.stack(Site("ffn", layer))[:, neurons] == 7.0)


def _observations_one_by_one(path, max_steps: int) -> list[tuple[str, dict]]:
    """The probe's observations, read frame by frame with the dataset reader (which owns the
    upright convention) and h5py for the per-demo instruction attribute."""
    out = []
    with open_demos(path) as demos, h5py.File(path, "r") as raw:
        for demo in demos:
            instruction = raw["data"][demo.name].attrs["vla_steer_instruction"]
            for t in range(min(len(demo), max_steps)):
                image = demo.images("agentview_rgb", upright=True, frames=slice(t, t + 1))[0]
                out.append((instruction, {"agentview_image": image, "robot_states": demo.robot_states[t]}))
    return out


@torch.no_grad()
def test_probe_reports_the_action_shift(openvla_adapter, demo_file, tmp_path) -> None:
    adapter = openvla_adapter
    cluster = find_cluster(adapter, "fast", method="knn", size=10).cluster
    config = SteerProbeConfig(alphas=(10.0,), seed=0, max_steps=2)
    report = probe_steer(adapter, [("fast", cluster)], demo_file, tmp_path, config)
    conditions = report["conditions"]
    assert list(conditions) == ["unsteered", "fast@10", "random(fast)@10"] and report["steps"] == 4
    observed = _observations_one_by_one(demo_file, max_steps=2)
    unsteered = np.stack([adapter.act(obs, text) for text, obs in observed])
    with override_neurons(adapter, cluster.by_layer(), 10.0):
        steered = np.stack([adapter.act(obs, text) for text, obs in observed])
    np.testing.assert_allclose(conditions["unsteered"]["actions"], unsteered, atol=1e-6)
    np.testing.assert_allclose(conditions["fast@10"]["actions"], steered, atol=1e-6)
    assert conditions["random(fast)@10"]["neurons"] == random_like(cluster, 0).flat_indices
    row = conditions["fast@10"]
    norm, base_norm = np.linalg.norm(steered[:, :3], axis=1), np.linalg.norm(unsteered[:, :3], axis=1)
    assert row["delta_pos_norm"]["mean"] == pytest.approx(norm.mean(), abs=1e-6)
    change = row["vs_unsteered"]["delta_pos_norm_change"]
    assert change["mean"] == pytest.approx((norm - base_norm).mean(), abs=1e-6)
    assert change["ci95"][0] <= change["mean"] <= change["ci95"][1]
    assert row["per_axis"]["z"]["mean"] == pytest.approx(steered[:, 2].mean(), abs=1e-6)
    assert row["vs_unsteered"]["changed_steps"] == np.mean(np.any(np.abs(steered - unsteered) > 1e-9, axis=1)) > 0
    hist = row["token_histogram"]
    assert set(hist) == {"x", "y", "z", "roll", "pitch", "yaw", "gripper"}
    assert all(sum(counts.values()) == 4 for counts in hist.values())
    assert all(31744 <= token < 32000 for counts in hist.values() for token in counts)
    saved = json.loads((tmp_path / "probe.json").read_text())
    assert saved["conditions"]["fast@10"]["delta_pos_norm"] == row["delta_pos_norm"]
    table = (tmp_path / "probe.txt").read_text()
    assert "random(fast)@10" in table and "unsteered" in table


def test_action_bins_are_the_decoded_tokens(openvla_adapter) -> None:
    tokens = np.array([[31745 + i * 30 for i in range(7)]])  # 31744 decodes like 31745 (OpenVLA clips bin 255)
    actions = openvla_adapter.decode_actions(tokens[0])[None]
    np.testing.assert_array_equal(action_bins(openvla_adapter, actions), tokens)


def test_probe_refuses_a_cluster_of_another_model(openvla_adapter, llama_adapter, demo_file) -> None:
    wide = find_cluster(llama_adapter, "fast", method="knn", size=3).cluster
    wide.model["d_ffn"] = 128
    with pytest.raises(VlaSteerError, match="n_layers 2, d_ffn 128"):
        probe_steer(openvla_adapter, [("fast", wide)], demo_file)


def _l2_sae_dir(tmp_path, d_in: int, d_sae: int = 16):
    """An SAE in the format `sae finetune --normalization l2` writes (SAELens's
    constant_norm_rescale), with random weights, saved by sae_lens itself."""
    from sae_lens import StandardSAE
    from sae_lens.saes.standard_sae import StandardSAEConfig

    sae = StandardSAE(StandardSAEConfig(d_in=d_in, d_sae=d_sae, normalize_activations="constant_norm_rescale"))
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        sae.W_enc.copy_(torch.randn(d_in, d_sae, generator=g))
        sae.W_dec.copy_(torch.randn(d_sae, d_in, generator=g))
        sae.b_enc.copy_(torch.full((d_sae,), 0.5))
        sae.b_dec.copy_(torch.randn(d_in, generator=g) * 0.1)
    sae.save_model(tmp_path / "sae_l2")
    return tmp_path / "sae_l2"


@torch.no_grad()
def test_sae_feature_moves_the_residual_by_the_change_in_the_saes_own_reconstruction(llama_adapter, tmp_path) -> None:
    """On an l2-normalised SAE (constant_norm_rescale), setting feature k to a value moves the
    residual by exactly what that does to sae_lens's own reconstruction, |x|/sqrt(d) times the
    bare decoder row."""
    from sae_lens import SAE

    from interp.interventions import SAEFeature
    from sae.io import load_sae

    adapter, layer, k, value = llama_adapter, 1, 2, 5.0
    sae_dir = _l2_sae_dir(tmp_path, adapter.d_model)
    inputs = adapter.build_inputs("open the drawer")
    site = Site("resid", layer)
    with capture(adapter, [site]) as cap:
        adapter.forward(inputs)
    x = cap.stack(site).float()  # [positions, d]
    with SAEFeature(layer, load_sae(sae_dir), k, value).apply(adapter), capture(adapter, [site]) as cap:
        adapter.forward(inputs)
    moved = cap.stack(site).float() - x

    theirs = SAE.load_from_disk(sae_dir)  # read back with sae_lens
    z = theirs.encode(x)
    before = theirs.decode(z)
    z_set = z.clone()
    z_set[:, k] = value
    theirs.encode(x)  # per-token norm of these rows again
    after = theirs.decode(z_set)
    torch.testing.assert_close(moved, after - before, rtol=1e-4, atol=1e-5)
    # the same, written out: (value - z_k) W_dec[k] |x| / sqrt(d)
    norm = x.norm(dim=1, keepdim=True) / adapter.d_model**0.5
    expected = (value - z[:, k : k + 1]) * theirs.W_dec[k] * norm
    torch.testing.assert_close(moved, expected, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(norm, torch.ones_like(norm), rtol=0.1)  # the rescale matters here
