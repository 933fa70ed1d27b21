"""SAE metrics against direct numpy computation, the PCA baseline against an SVD, action
fidelity on an OpenVLA-layout model, and `vla-steer sae eval`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from interp.activations import (
    ActivationStore,
    Frame,
    block_output_hook,
    demo_frames,
    select_positions,
)
from sae.io import LoadedSAE, load_sae
from sae.metrics import action_fidelity, evaluate, evaluate_sae, pca_baseline


def test_metrics_match_a_direct_computation(base_sae_dir, vla_store, vla_data):
    loaded = load_sae(base_sae_dir)
    with ActivationStore(vla_store) as store:
        m = evaluate_sae(loaded, store, batch_size=300)  # blocks that do not divide the rows
    x = vla_data.astype(np.float64)
    with torch.no_grad():
        x_hat_t, f_t = loaded.reconstruct(torch.from_numpy(vla_data))
    x_hat, active = x_hat_t.double().numpy(), f_t.numpy() > 0
    err = ((x - x_hat) ** 2).sum(1)
    cos = (x * x_hat).sum(1) / np.linalg.norm(x, axis=1) / np.linalg.norm(x_hat, axis=1)
    freq = active.mean(0)
    assert m["rows"] == len(x)
    assert m["mse"] == pytest.approx(err.mean() / x.shape[1], rel=1e-5)
    assert m["mse_per_token"] == pytest.approx(err.mean(), rel=1e-5)
    assert m["explained_variance"] == pytest.approx(1 - err.sum() / ((x - x.mean(0)) ** 2).sum(), rel=1e-5)
    assert m["cosine"] == pytest.approx(cos.mean(), rel=1e-5)
    assert m["l0"] == pytest.approx(active.sum(1).mean())
    assert m["dead_fraction"] == pytest.approx((freq == 0).mean())
    assert m["dense_fraction@0.1"] == pytest.approx((freq > 0.1).mean())
    assert m["shrinkage"] == pytest.approx((np.linalg.norm(x_hat, axis=1) / np.linalg.norm(x, axis=1)).mean(), rel=1e-5)
    assert m["relative_reconstruction_bias"] == pytest.approx((x_hat**2).sum() / (x * x_hat).sum(), rel=1e-5)


def test_pca_baseline_matches_svd(vla_store, vla_data):
    with ActivationStore(vla_store) as store:
        result = pca_baseline(store, [1, 4, 32], max_rows=1500)
    centred = vla_data[:1500].astype(np.float64) - vla_data[:1500].mean(0)
    s2 = np.linalg.svd(centred, compute_uv=False) ** 2
    assert result["rows"] == 1500
    for k in (1, 4, 32):
        assert result["explained_variance"][k] == pytest.approx(s2[:k].sum() / s2.sum(), rel=1e-6)


def test_eval_command_prints_and_writes_json(tmp_path, base_sae_dir, vla_store, capsys):
    from steering.cli import main

    out = tmp_path / "eval.json"
    with pytest.raises(SystemExit) as done:
        main(["sae", "eval", "--sae", str(base_sae_dir), "--acts", str(vla_store), "--out", str(out)])
    assert done.value.code in (0, None)
    report = json.loads(out.read_text())
    printed = capsys.readouterr().out
    assert f"{report['metrics']['explained_variance']:.6g}" in printed and "pca explained variance" in printed
    l0_k = max(1, round(report["metrics"]["l0"]))
    assert report["pca"]["l0_k"] == l0_k and report["pca"]["matched_k"] == min(l0_k, 32)  # a 32-wide store
    again = json.loads(json.dumps(evaluate(base_sae_dir, vla_store)))
    assert report == again | {"provenance": report["provenance"]}


# ---- action fidelity ---------------------------------------------------------------------------
def _sae(w_enc: torch.Tensor, b_enc: torch.Tensor, w_dec: torch.Tensor, b_dec: torch.Tensor) -> LoadedSAE:
    from sae_lens import StandardSAE
    from sae_lens.saes.standard_sae import StandardSAEConfig

    sae = StandardSAE(StandardSAEConfig(d_in=w_enc.shape[0], d_sae=w_enc.shape[1]))
    with torch.no_grad():
        for name, value in (("W_enc", w_enc), ("b_enc", b_enc), ("W_dec", w_dec), ("b_dec", b_dec)):
            getattr(sae, name).copy_(value)
    return LoadedSAE(sae)


@pytest.fixture(scope="module")
def frames(demos_dir) -> list[Frame]:
    return list(demo_frames(demos_dir, stride=3))  # the first step of each of the 3 demos


def _manual_act(adapter, frame: Frame, layer: int, value_fn) -> np.ndarray:
    """The ablated action computed independently: a hook written here, on the prefill only."""
    inputs = adapter.build_inputs(frame.instruction, frame.observation)
    idx = select_positions(inputs, "instruction")

    def hook(module, args, output):
        if output.shape[1] != inputs.seq_len:
            return None
        new = output.clone()
        new[0, idx] = value_fn(output[0, idx])
        return new

    handle = adapter.block(layer).register_forward_hook(hook)
    try:
        with torch.no_grad():
            return adapter.act(frame.observation, frame.instruction)
    finally:
        handle.remove()


def test_action_fidelity_brackets_the_sae_between_exact_and_ablated(vla_adapter, frames):
    eye = torch.eye(32)
    exact = _sae(torch.cat([eye, -eye], 1), torch.zeros(64), torch.cat([eye, -eye], 0), torch.zeros(32))
    mean = torch.randn(32, generator=torch.Generator().manual_seed(0))
    report = action_fidelity(vla_adapter, exact, frames, 1, "instruction", mean=mean)
    conditions = report["conditions"]
    # relu(x) - relu(-x) = x: the spliced reconstruction is exact, so actions are unchanged
    assert conditions["sae"]["mean_abs_error"] == 0 and conditions["sae"]["agreement"] == 1
    assert report["recovered_vs_zero"] == 1 and report["frames"] == len(frames) == 3
    reference = np.stack([vla_adapter.act(f.observation, f.instruction) for f in frames])
    zeroed = np.stack([_manual_act(vla_adapter, f, 1, torch.zeros_like) for f in frames])
    meaned = np.stack([_manual_act(vla_adapter, f, 1, lambda x: mean.expand_as(x)) for f in frames])
    assert conditions["zero"]["mean_abs_error"] == pytest.approx(np.abs(zeroed - reference).mean())
    assert conditions["mean"]["mean_abs_error"] == pytest.approx(np.abs(meaned - reference).mean())
    assert conditions["zero"]["mean_abs_error"] > 0  # ablating the instruction changes this policy's actions
    # an SAE with every latent off reconstructs b_dec: splicing it in is mean ablation
    off = _sae(torch.zeros(32, 8), torch.full((8,), -1.0), torch.zeros(8, 32), mean)
    silent = action_fidelity(vla_adapter, off, frames, 1, "instruction", mean=mean)
    assert silent["conditions"]["sae"] == silent["conditions"]["mean"] and silent["recovered_vs_mean"] == 0


def test_block_output_hook_is_removed_even_when_the_body_raises(vla_adapter, frames):
    hooks = vla_adapter.block(0)._forward_hooks
    before = dict(hooks)  # transformers may have installed its own output-capturing hook
    with pytest.raises(RuntimeError), block_output_hook(vla_adapter, 0, lambda h: None):
        assert len(hooks) == len(before) + 1
        raise RuntimeError
    assert dict(hooks) == before


def test_pca_k_is_clipped_to_the_width_and_the_rows_and_the_output_says_so(tmp_path, make_store, capsys):
    """An SAE whose L0 (every one of its 32 latents fires) exceeds an 8-wide store: PCA is scored
    at k = 8, which explains all the variance, and the printed report says k was clipped."""
    from sae_lens import SAE

    from sae.io import save_sae
    from steering.cli import main

    rng = np.random.default_rng(0)
    x = (rng.standard_normal((300, 8)) @ rng.standard_normal((8, 8))).astype(np.float32)
    sae_dir = save_sae(
        _sae(torch.randn(8, 32), torch.full((32,), 100.0), torch.randn(32, 8), torch.zeros(8)).sae, tmp_path / "dense"
    )
    assert SAE.load_from_disk(sae_dir).cfg.d_sae == 32
    for rows, limit, why in ((300, 8, "the residual width d_model=8"), (5, 5, "the 5 rows evaluated")):
        store = make_store(tmp_path / f"x{rows}.h5", x[:rows])
        out = tmp_path / f"eval{rows}.json"
        with pytest.raises(SystemExit) as done:
            main(["sae", "eval", "--sae", str(sae_dir), "--acts", str(store), "--out", str(out)])
        assert done.value.code in (0, None)
        report, printed = json.loads(out.read_text()), capsys.readouterr().out
        pca = report["pca"]
        assert report["metrics"]["l0"] == 32 and pca["l0_k"] == 32 and pca["matched_k"] == limit == pca["max_k"]
        assert all(int(k) <= limit for k in pca["explained_variance"])
        centred = x[:rows].astype(np.float64) - x[:rows].mean(0)
        s2 = np.linalg.svd(centred, compute_uv=False) ** 2
        assert pca["matched_explained_variance"] == pytest.approx(s2[:limit].sum() / s2.sum()) == pytest.approx(1.0)
        assert f"@k={limit} (L0 32, clipped)" in printed and why in printed and "@k=32" not in printed
    with ActivationStore(store) as s:
        assert pca_baseline(s, [2, 40])["clipped"] == {40: 5}
