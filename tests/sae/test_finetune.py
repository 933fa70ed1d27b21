"""Encoder-only fine-tuning: frozen decoder, exact resume, the same objective as sae-lens's
trainer, the three normalisation modes, and bad input."""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from interp.activations import ActivationStore, NonFiniteActivationsError
from sae.finetune import FinetuneConfig, finetune, finetune_encoder
from sae.io import LoadedSAE, SAEFormatError, load_sae
from vla_steer.errors import ModelError, VlaSteerError

FAST = dict(epochs=2, batch_size=128, lr=1e-3, log_every=4)


def _weights(path) -> dict[str, np.ndarray]:
    return load_file(str(path / "sae_weights.safetensors"))


def test_decoder_is_bit_identical_and_the_encoder_learns(tmp_path, base_sae_dir, vla_store):
    out = tmp_path / "ft"
    result = finetune(base_sae_dir, vla_store, out, FinetuneConfig(**FAST), quiet=True)
    before, after = _weights(base_sae_dir), _weights(out)
    for name in ("W_dec", "b_dec"):
        assert after[name].tobytes() == before[name].tobytes()  # bit for bit, read back with safetensors
    assert not np.array_equal(after["W_enc"], before["W_enc"]) and not np.array_equal(after["b_enc"], before["b_enc"])
    history = result.history
    assert history[-1]["mse"] < 0.7 * history[0]["mse"]
    assert [h["step"] for h in history][-1] == result.steps == 2 * 16
    cfg = json.loads((out / "cfg.json").read_text())
    meta = cfg["metadata"]["vla_steer"]
    assert meta["stage"] == "finetune" and meta["seed"] == 0 and meta["config"]["lr"] == 1e-3
    assert (
        meta["base_sae"]["weights_sha256"]
        == hashlib.sha256((base_sae_dir / "sae_weights.safetensors").read_bytes()).hexdigest()
    )
    assert cfg["metadata"]["model_name"] == "tiny-vla" and cfg["normalize_activations"] == "none"
    assert not (tmp_path / "ft.checkpoints").exists()  # removed once the output is written


def test_interrupted_and_resumed_equals_uninterrupted(tmp_path, base_sae_dir, vla_store):
    config = FinetuneConfig(**{**FAST, "checkpoint_every": 5}, keep_checkpoints=True)
    with ActivationStore(vla_store) as store:
        straight = finetune_encoder(load_sae(base_sae_dir, training=True), store, config, quiet=True)

        def stop_at_23(step, entry):
            if step == 23:
                raise KeyboardInterrupt

        ckpt = tmp_path / "ckpt"
        with pytest.raises(KeyboardInterrupt):
            finetune_encoder(
                load_sae(base_sae_dir, training=True),
                store,
                config,
                checkpoint_dir=ckpt,
                callback=stop_at_23,
                quiet=True,
            )
        assert json.loads((ckpt / "latest.json").read_text())["step"] == 20  # mid-epoch 2, batch 4
        suffixes = {p.suffix for p in ckpt.rglob("*") if p.is_file()}
        assert suffixes <= {".json", ".safetensors"}  # no pickles
        resumed = finetune_encoder(
            load_sae(base_sae_dir, training=True), store, config, checkpoint_dir=ckpt, quiet=True
        )
    for name in ("W_enc", "b_enc", "W_dec", "b_dec"):
        assert torch.equal(getattr(resumed.sae, name), getattr(straight.sae, name)), name
    assert resumed.history == straight.history and resumed.steps == straight.steps
    assert torch.equal(resumed.sparsity, straight.sparsity)


def test_same_objective_as_sae_lens_trainer(base_sae_dir, vla_store):
    """One epoch here == sae_lens.SAETrainer on the same batches with the decoder frozen."""
    from sae_lens import SAETrainer
    from sae_lens.config import SAETrainerConfig

    config = FinetuneConfig(epochs=1, batch_size=128, lr=1e-3, l1_coefficient=3e-2)
    with ActivationStore(vla_store) as store:
        ours = finetune_encoder(load_sae(base_sae_dir, training=True), store, config, quiet=True).sae
        theirs = load_sae(base_sae_dir, training=True).sae
        theirs.cfg.l1_coefficient = config.l1_coefficient
        theirs.W_dec.requires_grad_(False)
        theirs.b_dec.requires_grad_(False)
        trainer = SAETrainer(
            SAETrainerConfig(
                total_training_samples=store.n_rows, train_batch_size_samples=128, lr=config.lr, lr_end=config.lr
            ),
            theirs,
            data_provider=store.iter_batches(128, seed=config.seed, epoch=0),
        )
        trainer.fit()
    torch.testing.assert_close(ours.W_enc, theirs.W_enc, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ours.b_enc, theirs.b_enc, rtol=1e-5, atol=1e-6)


def test_l2_mode_is_sae_lens_constant_norm_rescale_with_the_decoder_untouched(
    tmp_path, base_sae_dir, vla_store, vla_data
):
    from sae_lens import SAE

    out = tmp_path / "ft_l2"
    finetune(base_sae_dir, vla_store, out, FinetuneConfig(**FAST, normalization="l2"), quiet=True)
    w, base = _weights(out), _weights(base_sae_dir)
    assert w["W_dec"].tobytes() == base["W_dec"].tobytes() and w["b_dec"].tobytes() == base["b_dec"].tobytes()
    sae = SAE.load_from_disk(out)
    assert sae.cfg.normalize_activations == "constant_norm_rescale"
    x = vla_data[:64]
    c = np.sqrt(x.shape[1]) / np.linalg.norm(x, axis=1, keepdims=True)
    f = np.maximum((x * c - w["b_dec"]) @ w["W_enc"] + w["b_enc"], 0)
    with torch.no_grad():
        np.testing.assert_allclose(sae(torch.from_numpy(x)).numpy(), (f @ w["W_dec"] + w["b_dec"]) / c, atol=1e-4)
        # setting a feature moves the reconstruction by the bare row times |x| / sqrt(d) (what SAEFeature adds)
        change = load_sae(out).feature_change(torch.from_numpy(x), 7, 3.0).numpy()
    np.testing.assert_allclose(change, (3.0 - f[:, 7:8]) * w["W_dec"][7] / c, rtol=1e-4, atol=1e-4)


def test_expected_average_mode_folds_the_scale_so_a_plain_sae_lens_load_reconstructs_raw_inputs(
    tmp_path, base_sae_dir, vla_store, vla_data
):
    from sae_lens import SAE

    out = tmp_path / "ft_ea"
    result = finetune(
        base_sae_dir, vla_store, out, FinetuneConfig(**FAST, normalization="expected_average"), quiet=True
    )
    s = np.sqrt(32) / np.linalg.norm(vla_data.astype(np.float64), axis=1).mean()
    assert result.input_scale == pytest.approx(s, rel=1e-6)
    trained, base = {n: getattr(result.sae, n).detach().numpy() for n in ("W_enc", "b_enc")}, _weights(base_sae_dir)
    x = vla_data[:256]
    # what the toolkit trained: the frozen base decoder, in the scaled space, scaled back
    f = np.maximum((x * s - base["b_dec"]) @ trained["W_enc"] + trained["b_enc"], 0)
    toolkit = (f @ base["W_dec"] + base["b_dec"]) / s
    plain = SAE.load_from_disk(out)  # sae_lens as it is: no activation_scaler.json
    assert plain.cfg.normalize_activations == "none" and not (out / "activation_scaler.json").exists()
    with torch.no_grad():
        np.testing.assert_allclose(plain(torch.from_numpy(x)).numpy(), toolkit, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(plain.encode(torch.from_numpy(x)).numpy(), f, rtol=1e-4, atol=1e-4)
        x_hat, _ = LoadedSAE(result.sae, None, result.input_scale).reconstruct(torch.from_numpy(x))
    np.testing.assert_allclose(x_hat.numpy(), toolkit, rtol=1e-4, atol=1e-4)  # the in-memory SAE is unfolded
    assert load_sae(out).input_scale is None
    w = _weights(out)  # the dictionary: the base's rows, divided by s
    np.testing.assert_allclose(w["W_dec"], base["W_dec"] / s, rtol=1e-6)
    meta = json.loads((out / "cfg.json").read_text())["metadata"]["vla_steer"]
    assert (
        meta["input_scale_folded"] == pytest.approx(s, rel=1e-6) and meta["input_scale"] == meta["input_scale_folded"]
    )


def test_bad_input_fails_clearly_and_leaves_existing_output_alone(
    tmp_path, base_sae_dir, vla_store, make_store, make_codes
):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("earlier result")

    def untouched() -> bool:
        return [p.name for p in out.iterdir()] == ["keep.txt"] and not (tmp_path / "out.checkpoints").exists()

    narrow = make_store(tmp_path / "narrow.h5", make_codes(64, d=16))
    with pytest.raises(VlaSteerError, match=r"narrow.h5.*16 wide but the SAE in .*base_l1 expects d_in=32"):
        finetune(base_sae_dir, narrow, out, FinetuneConfig(**FAST), quiet=True)
    assert untouched()
    nan_data = make_codes(512)
    nan_data[300, 3] = np.nan
    with pytest.raises(NonFiniteActivationsError, match="rows 300"):
        finetune(
            base_sae_dir,
            make_store(tmp_path / "nan.h5", nan_data, chunk_rows=64),
            out,
            FinetuneConfig(**FAST),
            quiet=True,
        )
    assert untouched()
    empty = make_store(tmp_path / "empty.h5", make_codes(0))
    with pytest.raises(VlaSteerError, match="empty"):
        finetune(base_sae_dir, empty, out, FinetuneConfig(**FAST), quiet=True)
    with pytest.raises(SAEFormatError, match="cfg.json is missing"):
        finetune(tmp_path, vla_store, out, FinetuneConfig(**FAST), quiet=True)
    with pytest.raises(VlaSteerError, match="unknown normalization 'layer'"):
        finetune(base_sae_dir, vla_store, out, FinetuneConfig(normalization="layer"), quiet=True)
    with pytest.raises(ModelError, match=r"--amp\) needs a CUDA device; this run is on 'cpu'"):
        finetune(base_sae_dir, vla_store, out, FinetuneConfig(**FAST, amp=True, device="cpu"), quiet=True)
    assert untouched()
    assert (out / "keep.txt").read_text() == "earlier result" and not (out / "cfg.json").exists()


def test_resume_refuses_a_checkpoint_made_with_other_settings(tmp_path, base_sae_dir, vla_store):
    ckpt = tmp_path / "ckpt"
    with ActivationStore(vla_store) as store:
        finetune_encoder(
            load_sae(base_sae_dir, training=True),
            store,
            FinetuneConfig(epochs=1, keep_checkpoints=True),
            checkpoint_dir=ckpt,
            quiet=True,
        )
        with pytest.raises(ModelError, match=r"different config \(lr: 0.0001 -> 0.0003\)"):
            finetune_encoder(
                load_sae(base_sae_dir, training=True),
                store,
                FinetuneConfig(epochs=2, lr=3e-4),
                checkpoint_dir=ckpt,
                quiet=True,
            )
        more = finetune_encoder(
            load_sae(base_sae_dir, training=True), store, FinetuneConfig(epochs=2), checkpoint_dir=ckpt, quiet=True
        )  # more epochs is a valid continuation
    assert more.steps == 2 * 16


# ---- the sparsity coefficient is the architecture's own --------------------------------------
def test_l1_sets_a_jumprelu_saes_l0_coefficient_as_sae_lens_trains_it(other_bases, vla_store):
    """--l1 on a JumpReLU base is its l0_coefficient: the same weights as sae_lens.SAETrainer with
    l0_coefficient set to that value (decoder frozen), not those of its default."""
    from sae_lens import SAETrainer
    from sae_lens.config import SAETrainerConfig

    base = other_bases / "jumprelu"
    config = FinetuneConfig(epochs=1, batch_size=128, lr=1e-3, l1_coefficient=20.0)
    with ActivationStore(vla_store) as store:
        result = finetune_encoder(load_sae(base, training=True), store, config, quiet=True)
        theirs = load_sae(base, training=True).sae
        theirs.cfg.l0_coefficient = 20.0
        theirs.W_dec.requires_grad_(False)
        theirs.b_dec.requires_grad_(False)
        SAETrainer(
            SAETrainerConfig(
                total_training_samples=store.n_rows, train_batch_size_samples=128, lr=config.lr, lr_end=config.lr
            ),
            theirs,
            data_provider=store.iter_batches(128, seed=config.seed, epoch=0),
        ).fit()
        default = finetune_encoder(
            load_sae(base, training=True), store, replace(config, l1_coefficient=None), quiet=True
        )
    for name in ("W_enc", "b_enc", "threshold"):
        torch.testing.assert_close(getattr(result.sae, name), getattr(theirs, name), rtol=1e-5, atol=1e-6)
    assert result.provenance["sparsity_coefficient"] == {
        "term": "l0",
        "field": "l0_coefficient",
        "value": 20.0,
        "source": "l1_coefficient / --l1",
    }
    # left out: the l0_coefficient the base's cfg.json records (2.0), not sae-lens's default (1.0)
    assert default.provenance["sparsity_coefficient"]["value"] == 2.0
    assert not torch.allclose(default.sae.W_enc, result.sae.W_enc, atol=1e-5)


def test_l1_is_refused_for_a_topk_sae_which_has_no_sparsity_coefficient(tmp_path, other_bases, vla_store, capsys):
    from steering.cli import main

    base = other_bases / "topk"
    with ActivationStore(vla_store) as store:
        with pytest.raises(ModelError, match=r"topk SAE: sae-lens trains it with no sparsity coefficient \(k = 4"):
            finetune_encoder(
                load_sae(base, training=True), store, FinetuneConfig(epochs=1, l1_coefficient=1e-4), quiet=True
            )
        ran = finetune_encoder(load_sae(base, training=True), store, FinetuneConfig(epochs=1), quiet=True)
    assert ran.provenance["sparsity_coefficient"]["field"] is None
    out = tmp_path / "ft_topk"
    with pytest.raises(SystemExit) as done:
        main(
            [
                "sae",
                "finetune",
                "--sae",
                str(base),
                "--acts",
                str(vla_store),
                "--out",
                str(out),
                "--l1",
                "1e-4",
                "--quiet",
            ]
        )
    err = capsys.readouterr().err.strip()
    assert done.value.code == 2 and len(err.splitlines()) == 1 and "--l1 0.0001 would be ignored" in err
    assert not out.exists() and not (tmp_path / "ft_topk.checkpoints").exists()
