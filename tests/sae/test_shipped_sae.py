"""The SAE shipped beside the tiny VLA: SAELens format, read by sae_lens itself, and
its metadata names the layer, positions and provenance it was trained with."""

from __future__ import annotations

import hashlib
import json

import torch

from interp.models import checkpoint_path

SHIPPED = checkpoint_path("tiny-vla-default").parent / "tiny-vla-default-saes" / "l2-instruction-topk32"


def test_shipped_sae_loads_with_sae_lens_and_says_where_it_reads():
    from sae_lens import SAE

    sae = SAE.load_from_disk(SHIPPED)
    model = json.loads((checkpoint_path("tiny-vla-default") / "config.json").read_text())
    assert sae.cfg.architecture() == "topk" and sae.cfg.k == 32 and sae.cfg.d_in == model["d_model"]
    meta = json.loads((SHIPPED / "cfg.json").read_text())["metadata"]
    assert meta["hook_layer"] == 2 and meta["positions"] == "instruction"
    assert meta["hook_name"] == "language_model.model.layers.2.output" and 0 <= meta["hook_layer"] < model["n_layers"]
    record = meta["vla_steer"]
    assert record["command"].startswith("vla-steer sae finetune") and record["mode"] == "full"
    assert len(record["store"]["sample_sha256"]) == 64 and record["store_provenance"]["sources"]
    with torch.no_grad():
        z = sae.encode(torch.randn(5, sae.cfg.d_in))
    assert ((z > 0).sum(-1) <= 32).all()
    assert sum(p.stat().st_size for p in SHIPPED.iterdir()) < 3_000_000  # a few MB at most


def _tree_digest(model_dir) -> str:
    """A checkpoint's weights digest recomputed with hashlib: every weights file but the golden
    inputs, by relative name and SHA-256, in name order."""
    files = sorted(p for p in model_dir.rglob("*.safetensors") if p.is_file() and p.name != "golden.safetensors")
    lines = [f"{p.relative_to(model_dir).as_posix()}\0{hashlib.sha256(p.read_bytes()).hexdigest()}\n" for p in files]
    return hashlib.sha256("".join(lines).encode()).hexdigest()


def test_every_shipped_sae_records_the_weights_of_the_checkpoint_beside_it():
    """Each ``<checkpoint>-saes/<name>/`` loads with sae_lens, reads a layer of that checkpoint, and
    its cfg.json records that checkpoint's current weights digest (a retrained policy would leave
    its SAEs stale: this fails until they are retrained or shipped again)."""
    from sae_lens import SAE

    root = checkpoint_path("tiny-vla-default").parent
    shipped = sorted(root.glob("*-saes/*/cfg.json"))
    assert {p.parent.parent.name for p in shipped} == {"tiny-vla-default-saes", "tiny-pi05-default-saes"}
    for cfg in shipped:
        model_dir = root / cfg.parent.parent.name.removesuffix("-saes")
        meta = json.loads(cfg.read_text())["metadata"]
        assert meta["model_weights_sha256"] == _tree_digest(model_dir), cfg
        assert meta["hook_name"].endswith(f"layers.{meta['hook_layer']}.output"), cfg
        sae = SAE.load_from_disk(cfg.parent)
        assert sae.cfg.architecture() == "topk" and sae.cfg.k == 32, cfg
        record = meta["vla_steer"]  # `sae pretrain` (from scratch) recorded no mode or seed of its own before
        mode = record.get("mode", "scratch" if record["stage"] == "pretrain" else None)
        assert mode in ("encoder", "full", "scratch"), cfg
        assert record.get("seed", record["config"].get("seed")) == 0, cfg
