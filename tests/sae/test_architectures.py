"""sae-lens's four architectures for stage 1 and fine-tuning, and the four
fine-tuning modes; every result read back with sae_lens's own loader."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from interp.activations import ActivationStore
from sae.finetune import MODES, FinetuneConfig, finetune, finetune_encoder
from sae.io import LoadedSAE, load_sae
from sae.train import ARCHITECTURES, PretrainConfig, pretrain
from vla_steer.errors import ModelError, VlaSteerError

from .conftest import D_IN, one_thread

D_SAE = 64
#: What sae_lens's loader builds from the saved cfg.json (BatchTopK is saved as JumpReLU).
SAVED_AS = {"standard": "standard", "topk": "topk", "batchtopk": "jumprelu", "jumprelu": "jumprelu"}
STAGE1 = {
    "standard": dict(l1_coefficient=1.0),
    "topk": dict(k=4),
    "batchtopk": dict(k=4),
    "jumprelu": dict(l1_coefficient=0.1),
}
FAST = dict(epochs=1, batch_size=128, lr=1e-3, log_every=2)
#: What each mode must keep bit-identical (written out here, not read from sae.finetune.MODES).
FROZEN = {"encoder": ("W_dec", "b_dec"), "encoder_bdec": ("W_dec",), "full": (), "scratch": ()}


@pytest.fixture(scope="module")
def small_vla_store(tmp_path_factory, make_store, make_codes):
    return make_store(
        tmp_path_factory.mktemp("vla") / "vla.h5", make_codes(512, seed=3, offset=3.0) * 1.5, model="tiny-vla"
    )


@pytest.fixture(scope="module")
def bases(tmp_path_factory, make_store, make_codes):
    """One stage-1 SAE per architecture, trained by sae-lens's SAETrainer (a few steps)."""
    root = tmp_path_factory.mktemp("stage1")
    store = make_store(root / "base.h5", make_codes(1024, seed=0), model="base-lm")
    with one_thread():
        return {
            arch: pretrain(
                store,
                root / arch,
                PretrainConfig(d_sae=D_SAE, architecture=arch, epochs=1, batch_size=128, lr=3e-3, **STAGE1[arch]),
            )
            for arch in ARCHITECTURES
        }


def _sae_lens_load(path):
    from sae_lens import SAE

    return SAE.load_from_disk(path)


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_stage1_architectures_are_sae_lens_classes_and_load_with_sae_lens(bases, arch):
    plain = _sae_lens_load(bases[arch])
    cfg = json.loads((bases[arch] / "cfg.json").read_text())
    assert plain.cfg.architecture() == SAVED_AS[arch] and cfg["metadata"]["training_architecture"] == arch
    assert plain.cfg.d_in == D_IN and plain.cfg.d_sae == D_SAE


def _params(sae) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in sae.named_parameters()}


@pytest.mark.parametrize("mode", list(FROZEN))
@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_each_architecture_and_mode_trains_keeps_its_frozen_parts_and_round_trips(
    tmp_path, bases, small_vla_store, arch, mode
):
    start = load_sae(bases[arch], training=True)
    before = _params(start.sae)
    out = tmp_path / "ft"
    result = finetune(bases[arch], small_vla_store, out, FinetuneConfig(**FAST, mode=mode), quiet=True)
    after = _params(result.sae)
    assert result.sae.cfg.architecture() == arch  # a BatchTopK base fine-tunes as BatchTopK
    assert result.provenance["frozen"] == list(FROZEN[mode]) and result.provenance["mode"] == mode
    for name in ("W_enc", "b_enc", "W_dec", "b_dec"):
        if name in FROZEN[mode]:
            assert torch.equal(after[name], before[name]), name  # bit for bit
        else:
            assert not torch.equal(after[name], before[name]), name  # trained (or, scratch, re-initialised)
    if arch in ("standard", "jumprelu") and FROZEN[mode]:
        saved, base_file = (
            load_file(str(out / "sae_weights.safetensors")),
            load_file(str(bases[arch] / "sae_weights.safetensors")),
        )
        for name in FROZEN[mode]:
            assert saved[name].tobytes() == base_file[name].tobytes(), name  # and in the saved file
    plain = _sae_lens_load(out)  # sae_lens's own loader
    assert plain.cfg.architecture() == SAVED_AS[arch]
    cfg = json.loads((out / "cfg.json").read_text())
    assert cfg["metadata"]["vla_steer"]["mode"] == mode and cfg["metadata"]["vla_steer"]["frozen"] == list(FROZEN[mode])
    with ActivationStore(small_vla_store) as store:
        x = torch.from_numpy(store.read(0, 256))
    with torch.no_grad():
        ours, feats = LoadedSAE(result.sae, None, result.input_scale).reconstruct(x)
        theirs = plain(x)
    if arch == "batchtopk":  # saved as JumpReLU with the learnt threshold: a per-latent cut, not a batch top-k
        assert (plain.encode(x) > 0).sum(-1).float().mean() > 0
    else:
        torch.testing.assert_close(theirs, ours, rtol=1e-4, atol=1e-4)


def test_the_modes_are_the_ones_tested():
    assert set(MODES) == set(FROZEN)


def test_topk_gives_exactly_k_active_latents(tmp_path, bases, small_vla_store):
    out = tmp_path / "k3"
    finetune(bases["topk"], small_vla_store, out, FinetuneConfig(**FAST, mode="full", k=3), quiet=True)
    plain = _sae_lens_load(out)
    assert plain.cfg.k == 3
    with ActivationStore(small_vla_store) as store, torch.no_grad():
        counts = (plain.encode(torch.from_numpy(store.read(0, store.n_rows))) > 0).sum(-1)
    assert counts.tolist() == [3] * len(counts)


def test_another_architecture_starts_from_the_base_dictionary(tmp_path, bases, small_vla_store):
    """A standard (ReLU + L1) stage-1 SAE fine-tuned as TopK with its text decoder frozen."""
    base = load_sae(bases["standard"], training=True)
    result = finetune(
        bases["standard"],
        small_vla_store,
        tmp_path / "as_topk",
        FinetuneConfig(**FAST, architecture="topk", k=4),
        quiet=True,
    )
    assert result.sae.cfg.architecture() == "topk" and result.sae.cfg.k == 4
    assert torch.equal(result.sae.W_dec, base.sae.W_dec) and torch.equal(result.sae.b_dec, base.sae.b_dec)
    assert _sae_lens_load(tmp_path / "as_topk").cfg.architecture() == "topk"


def test_batchtopk_resume_restores_its_threshold(tmp_path, bases, small_vla_store):
    config = FinetuneConfig(epochs=2, batch_size=128, lr=1e-3, checkpoint_every=3, mode="full", keep_checkpoints=True)
    with ActivationStore(small_vla_store) as store:
        straight = finetune_encoder(load_sae(bases["batchtopk"], training=True), store, config, quiet=True)

        def stop(step, entry):
            if step == 5:
                raise KeyboardInterrupt

        ckpt = tmp_path / "ckpt"
        with pytest.raises(KeyboardInterrupt):
            finetune_encoder(
                load_sae(bases["batchtopk"], training=True),
                store,
                config,
                checkpoint_dir=ckpt,
                callback=stop,
                quiet=True,
            )
        resumed = finetune_encoder(
            load_sae(bases["batchtopk"], training=True), store, config, checkpoint_dir=ckpt, quiet=True
        )
    assert float(straight.sae.topk_threshold) > 0
    assert torch.equal(resumed.sae.topk_threshold, straight.sae.topk_threshold)
    for name in ("W_enc", "b_enc", "W_dec", "b_dec"):
        assert torch.equal(getattr(resumed.sae, name), getattr(straight.sae, name)), name


def test_bad_mode_architecture_or_k_fail_clearly(tmp_path, bases, small_vla_store, capsys):
    from steering.cli import main

    with pytest.raises(VlaSteerError, match="unknown fine-tuning mode 'decoder'"):
        finetune(bases["standard"], small_vla_store, tmp_path / "a", FinetuneConfig(mode="decoder"), quiet=True)
    with pytest.raises(ModelError, match=r"k / --k 4 .*standard SAE fine-tuned from .*standard would ignore it"):
        finetune(bases["standard"], small_vla_store, tmp_path / "b", FinetuneConfig(**FAST, k=4), quiet=True)
    with pytest.raises(ModelError, match=r"normalization l2 .* not supported by sae-lens for training topk"):
        finetune(bases["topk"], small_vla_store, tmp_path / "c", FinetuneConfig(**FAST, normalization="l2"), quiet=True)
    with pytest.raises(ModelError, match=r"k / --k is 2.5; a topk SAE keeps a whole number"):
        finetune(bases["topk"], small_vla_store, tmp_path / "d", FinetuneConfig(**FAST, k=2.5), quiet=True)
    capsys.readouterr()
    with pytest.raises(SystemExit) as done:
        main(
            [
                "sae",
                "finetune",
                "--sae",
                str(bases["standard"]),
                "--acts",
                str(small_vla_store),
                "--out",
                str(tmp_path / "e"),
                "--architecture",
                "gated2",
                "--quiet",
            ]
        )
    err = capsys.readouterr().err.strip()
    assert done.value.code == 2 and len(err.splitlines()) == 1 and "unknown architecture 'gated2'" in err
    assert not any(p.name in "abcde" for p in tmp_path.iterdir())


def test_cli_finetune_mode_architecture_k(tmp_path, bases, small_vla_store, capsys):
    from steering.cli import main

    out = tmp_path / "cli"
    with pytest.raises(SystemExit) as done:
        main(
            [
                "sae",
                "finetune",
                "--sae",
                str(bases["jumprelu"]),
                "--acts",
                str(small_vla_store),
                "--out",
                str(out),
                "--epochs",
                "1",
                "--mode",
                "encoder_bdec",
                "--architecture",
                "batchtopk",
                "--k",
                "5",
                "--dead-feature-window",
                "7",
                "--quiet",
            ]
        )
    assert done.value.code in (0, None)
    cfg = json.loads((out / "cfg.json").read_text())
    assert cfg["architecture"] == "jumprelu" and cfg["metadata"]["training_architecture"] == "batchtopk"
    assert cfg["metadata"]["vla_steer"]["config"]["k"] == 5 and cfg["metadata"]["vla_steer"]["frozen"] == ["W_dec"]
    assert cfg["metadata"]["vla_steer"]["config"]["dead_feature_window"] == 7
    assert np.isfinite(load_file(str(out / "sae_weights.safetensors"))["threshold"]).all()
    meta = cfg["metadata"]  # what the store says it holds: layer and `vla-steer activations --positions`
    assert (
        meta["hook_layer"] == 1 and meta["positions"] == "instruction" and meta["hook_name"] == "model.layers.1.output"
    )
    assert meta["vla_steer"]["command"].startswith("vla-steer") and meta["vla_steer"]["store"]["sample_sha256"]
    assert _sae_lens_load(out).cfg.metadata.hook_name == "model.layers.1.output"
