"""An SAE knows the model its data came from: the store records the weights digest at collection
(a resume with other weights is refused), the SAE trained on it copies it into cfg.json, and
`vla-steer sae ship` copies an SAE beside its checkpoint stamped with that digest, refusing one
trained on another model. The digest is recomputed here from the weights file with hashlib."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import h5py
import pytest
from typer.testing import CliRunner

from interp.activations import ActivationStoreError, ActivationWriter, StoreSpec
from interp.models import checkpoint_path
from rollouts.collect import CollectJob, collect
from steering.cli import app

MODEL = "tiny-vla-default"


def weights_digest(model_dir: Path) -> str:
    """The model's digest the way model_identity defines it (each weights file by name and SHA-256),
    here for a checkpoint whose only weights are model.safetensors."""
    file_sha = hashlib.sha256((model_dir / "model.safetensors").read_bytes()).hexdigest()
    return hashlib.sha256(f"model.safetensors\0{file_sha}\n".encode()).hexdigest()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("ship")
    demos = collect(CollectJob("stove_off", "", 1, 1, root / "d.hdf5", image_size=64))
    acts, sae = root / "acts.h5", root / "sae"
    runner = CliRunner()
    where = ["--model", MODEL, "--layer", "1", "--positions", "instruction", "--stride", "10", "--quiet"]
    made = runner.invoke(app, ["activations", *where, "--demos", str(demos), "--out", str(acts)])
    assert made.exit_code == 0, made.output
    fit = ["--acts", str(acts), "--out", str(sae), "--d-sae", "32", "--epochs", "1", "--batch-size", "16", "--quiet"]
    fitted = runner.invoke(app, ["sae", "pretrain", *fit])
    assert fitted.exit_code == 0, fitted.output
    return root, acts, sae


def test_the_store_and_its_sae_record_the_model_weights(trained):
    _, acts, sae = trained
    expected = weights_digest(checkpoint_path(MODEL))
    with h5py.File(acts, "r") as f:
        assert json.loads(f.attrs["provenance"])["config"]["weights_sha256"] == expected
    assert json.loads((sae / "cfg.json").read_text())["metadata"]["model_weights_sha256"] == expected


def test_a_store_is_not_resumed_with_other_weights(trained):
    _, acts, _ = trained
    with h5py.File(acts, "r") as f:
        record, rows, width = json.loads(f.attrs["provenance"]), int(f.attrs["n_rows"]), int(f.attrs["d_model"])
        dtype, model, hook, positions = (str(f.attrs[key]) for key in ("dtype", "model", "hook", "positions"))
    spec = StoreSpec(width, dtype, model, 1, hook, positions)
    record["config"]["weights_sha256"] = "0" * 64
    with pytest.raises(ActivationStoreError, match=r"acts\.h5.*provenance.*model weights"):
        ActivationWriter(acts, spec, provenance=record)
    with h5py.File(acts, "r") as f:  # nothing written
        assert int(f.attrs["n_rows"]) == rows


def test_ship_stamps_the_digest_and_refuses_another_model(trained, cli):
    from sae_lens import SAE

    root, _, sae = trained
    out = root / "tiny-vla-default-saes" / "l1-instruction"
    shipped = cli("sae", "ship", "--sae", sae, "--model", MODEL, "--out", out)
    assert shipped.code == 0, shipped.err
    cfg = json.loads((out / "cfg.json").read_text())
    assert cfg["metadata"]["model_weights_sha256"] == weights_digest(checkpoint_path(MODEL))
    assert (out / "sae_weights.safetensors").read_bytes() == (sae / "sae_weights.safetensors").read_bytes()
    loaded = SAE.load_from_disk(str(out))
    assert loaded.cfg.metadata.hook_layer == 1 and loaded.cfg.metadata.positions == "instruction"
    refused = cli("sae", "ship", "--sae", sae, "--model", "tiny-pi05-default", "--out", root / "other")
    assert refused.code == 2 and "cfg.json" in refused.err and "another model" in refused.err
    assert not (root / "other").exists()
    again = cli("sae", "ship", "--sae", sae, "--model", MODEL, "--out", out)
    assert again.code == 2 and "--overwrite" in again.err
    assert json.loads((out / "cfg.json").read_text())["d_sae"] == 32
