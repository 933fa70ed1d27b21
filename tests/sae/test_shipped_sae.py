"""The SAE shipped beside the tiny VLA: SAELens format, read by sae_lens itself, and
its metadata names the layer, positions and provenance it was trained with."""

from __future__ import annotations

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
