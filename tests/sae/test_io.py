"""SAELens directories: stage-1 output loads in sae_lens and computes the published formulas;
bad directories fail clearly; saving is atomic."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from interp.activations import ActivationStore
from sae.io import LoadedSAE, SAEFormatError, load_sae, read_sae_config, save_sae


def test_stage1_directory_loads_in_sae_lens_and_matches_the_formulas(base_sae_dir, base_store):
    from sae_lens import SAE

    sae = SAE.load_from_disk(base_sae_dir)
    assert sae.cfg.architecture() == "standard" and (sae.cfg.d_in, sae.cfg.d_sae) == (32, 128)
    assert sae.cfg.normalize_activations == "none"  # sae-lens folded the expected-average scale in
    with ActivationStore(base_store) as store:
        x = torch.from_numpy(store.read(0, 512))
        assert sae.cfg.metadata.model_name == "base-lm" and sae.cfg.metadata.hook_name == store.attrs["hook"]
        assert sae.cfg.metadata["vla_steer"]["store"]["store_id"] == store.attrs["store_id"]
    w = load_file(str(base_sae_dir / "sae_weights.safetensors"))  # read with another library
    f = np.maximum((x.numpy() - w["b_dec"]) @ w["W_enc"] + w["b_enc"], 0.0)
    x_hat = f @ w["W_dec"] + w["b_dec"]
    with torch.no_grad():
        np.testing.assert_allclose(sae.encode(x).numpy(), f, atol=1e-4)
        np.testing.assert_allclose(sae.decode(sae.encode(x)).numpy(), x_hat, atol=1e-4)
    explained = 1 - ((x.numpy() - x_hat) ** 2).sum() / ((x.numpy() - x.numpy().mean(0)) ** 2).sum()
    assert explained > 0.5 and 0 < (f > 0).sum(1).mean() < 64  # it learnt something, and sparsely
    sparsity = load_file(str(base_sae_dir / "sparsity.safetensors"))["sparsity"]
    assert sparsity.shape == (128,) and (sparsity <= 0).all()  # log10 of a frequency


def test_topk_stage1_keeps_k_latents(tmp_path, base_store):
    from sae.train import PretrainConfig, pretrain

    out = pretrain(
        base_store,
        tmp_path / "topk",
        PretrainConfig(d_sae=64, architecture="topk", k=4, epochs=1, batch_size=256, normalization="none"),
    )
    loaded = load_sae(out)
    assert loaded.architecture == "topk"
    with ActivationStore(base_store) as store, torch.no_grad():
        feats = loaded.encode(torch.from_numpy(store.read(0, 256)))
    assert ((feats > 0).sum(1) <= 4).all() and (feats > 0).sum(1).float().mean() > 3


def test_pretrain_refuses_a_hyperparameter_its_architecture_would_ignore(tmp_path, base_store, capsys):
    from steering.cli import main

    for args, fragment in (
        (["--architecture", "topk", "--l1", "1"], "topk SAEs have no L1 coefficient"),
        (["--k", "4"], "a standard SAE would ignore it"),
    ):
        with pytest.raises(SystemExit) as done:
            main(["sae", "pretrain", "--acts", str(base_store), "--out", str(tmp_path / "never"), *args])
        err = capsys.readouterr().err.strip()
        assert done.value.code == 2 and fragment in err and len(err.splitlines()) == 1
    assert not (tmp_path / "never").exists()


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_bad_directories_fail_with_the_file_and_what_was_expected(tmp_path, base_sae_dir):
    with pytest.raises(SAEFormatError, match="not a directory"):
        load_sae(tmp_path / "nothing")
    no_cfg = _copy(base_sae_dir, tmp_path / "no_cfg")
    (no_cfg / "cfg.json").unlink()
    with pytest.raises(SAEFormatError, match=r"no_cfg/cfg.json is missing"):
        load_sae(no_cfg)
    unknown = _copy(base_sae_dir, tmp_path / "unknown")
    cfg = json.loads((unknown / "cfg.json").read_text())
    (unknown / "cfg.json").write_text(json.dumps({**cfg, "architecture": "wavelet"}))
    with pytest.raises(
        SAEFormatError, match=r"architecture 'wavelet' is not one that sae-lens knows; expected one of.*standard"
    ):
        load_sae(unknown)
    transcoder = _copy(base_sae_dir, tmp_path / "transcoder")
    (transcoder / "cfg.json").write_text(json.dumps({**cfg, "architecture": "transcoder"}))
    with pytest.raises(SAEFormatError, match="can train"):
        read_sae_config(transcoder, training=True)
    broken = _copy(base_sae_dir, tmp_path / "broken")
    (broken / "cfg.json").write_text("{not json")
    with pytest.raises(SAEFormatError, match="not valid JSON"):
        load_sae(broken)
    no_weights = _copy(base_sae_dir, tmp_path / "no_weights")
    (no_weights / "sae_weights.safetensors").unlink()
    with pytest.raises(SAEFormatError, match="sae_weights.safetensors is missing"):
        load_sae(no_weights)
    wide = _copy(base_sae_dir, tmp_path / "wide")
    (wide / "cfg.json").write_text(json.dumps({**cfg, "d_in": 64}))
    with pytest.raises(SAEFormatError, match="cannot load"):
        load_sae(wide)
    scaled = _copy(base_sae_dir, tmp_path / "scaled")
    (scaled / "cfg.json").write_text(json.dumps({**cfg, "normalize_activations": "expected_average_only_in"}))
    with pytest.raises(SAEFormatError, match="activation_scaler.json"):
        load_sae(scaled)


def test_save_is_atomic_an_existing_directory_survives_a_failed_save(tmp_path, base_sae_dir):
    from sae_lens import SAE

    target = _copy(base_sae_dir, tmp_path / "sae")
    before = {p.name: p.read_bytes() for p in target.iterdir()}
    loaded = load_sae(target)
    with pytest.raises(AttributeError):
        save_sae(loaded.sae, target, sparsity="not a tensor")
    assert {p.name: p.read_bytes() for p in target.iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["sae"]  # no temp directory left behind
    save_sae(loaded.sae, target, input_scale=0.5)  # replaces it, the scale folded into the weights
    again = load_sae(target)
    assert again.input_scale is None and not (target / "activation_scaler.json").exists()
    x = torch.randn(64, 32, generator=torch.Generator().manual_seed(0)) * 4 + 2
    with torch.no_grad():
        expected, _ = LoadedSAE(loaded.sae, None, 0.5).reconstruct(x)
        np.testing.assert_allclose(SAE.load_from_disk(target)(x).numpy(), expected.numpy(), rtol=1e-5, atol=1e-5)
    assert json.loads((target / "cfg.json").read_text())["metadata"]["vla_steer"]["input_scale_folded"] == 0.5


def test_an_unfolded_directory_with_activation_scaler_json_still_loads(tmp_path, base_sae_dir):
    """Directories written before the scale was folded (and SAELens's unfolded checkpoints)."""
    from sae_lens import SAE

    target = _copy(base_sae_dir, tmp_path / "scaled")
    cfg = json.loads((target / "cfg.json").read_text())
    (target / "cfg.json").write_text(json.dumps({**cfg, "normalize_activations": "expected_average_only_in"}))
    (target / "activation_scaler.json").write_text(json.dumps({"scaling_factor": 2.0}))
    loaded = load_sae(target)
    x = torch.randn(16, 32, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        x_hat, feats = loaded.reconstruct(x)
        plain = SAE.load_from_disk(base_sae_dir)
        torch.testing.assert_close(feats, plain.encode(2 * x))
        torch.testing.assert_close(x_hat, plain.decode(plain.encode(2 * x)) / 2)
