"""An OpenVLA-shaped stand-in whose vision backbone is a tiny timm VisionTransformer (random weights),
featurised as OpenVLA's remote code does it: the patch tokens of the second-to-last block through
``get_intermediate_layers``. Runs where timm is installed (the transformers-4.40.1 profile: timm 0.9.10)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from interp.adapters import OpenVLAAdapter
from interp.adapters.lerobot_compat import seed_torchvision_registrations
from interp.adapters.sanity import INSTRUCTIONS, run_sanity

seed_torchvision_registrations()  # timm imports torchvision, here a CUDA build beside CPU torch
timm = pytest.importorskip("timm", reason="timm is not installed; `make test-profile-transformers-4.40.1` runs this")

STATS = {"q01": [-0.5] * 7, "q99": [0.5] * 7}
DEPTH = 3


class TimmFeaturizer(nn.Module):
    """OpenVLA's featurizer: a timm ViT without a head; features are the un-normed patch tokens
    (prefix tokens dropped) of block ``DEPTH - 2``."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(5)
        self.featurizer = timm.create_model(
            "vit_tiny_patch16_224",
            pretrained=False,
            num_classes=0,
            img_size=32,
            patch_size=8,
            embed_dim=24,
            depth=DEPTH,
            num_heads=2,
        )

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.featurizer.get_intermediate_layers(pixel_values, n={DEPTH - 2})[0]


@pytest.fixture(scope="module")
def adapter(make_openvla, make_tokenizer) -> OpenVLAAdapter:
    tokenizer = make_tokenizer(32000, extra_words=tuple(" ".join(INSTRUCTIONS).split()))
    return OpenVLAAdapter(make_openvla(backbone=TimmFeaturizer()), tokenizer, STATS, image_size=32)


def test_the_backbone_is_timms_vision_transformer(adapter) -> None:
    vit = adapter.module.vision_backbone.featurizer
    assert isinstance(vit, timm.models.vision_transformer.VisionTransformer)
    assert (len(vit.blocks), vit.embed_dim, vit.num_prefix_tokens) == (DEPTH, 24, 1)


def test_image_embeds_are_the_projected_patch_tokens_of_the_second_to_last_block(adapter) -> None:
    frame = {"image": np.random.default_rng(2).integers(0, 256, size=(32, 32, 3), dtype=np.uint8)}
    vit, projector = adapter.module.vision_backbone.featurizer, adapter.module.projector
    pixels = torch.from_numpy(frame["image"]).permute(2, 0, 1).float().unsqueeze(0) / 255.0
    with torch.no_grad():  # the ViT by hand: patches, class token + positions, blocks
        tokens = vit.patch_embed(pixels)
        tokens = torch.cat([vit.cls_token.expand(1, -1, -1), tokens], dim=1) + vit.pos_embed
        for block in vit.blocks[: DEPTH - 1]:
            tokens = block(tokens)
        expected = projector(tokens[:, 1:])
        embeds = adapter.image_embeds(frame)
    assert embeds.shape == (1, 16, 32)
    torch.testing.assert_close(embeds, expected)


def test_the_adapter_and_every_sanity_check_run_on_it(adapter) -> None:
    report = run_sanity(adapter, "timm stand-in")
    assert {r.name: r.status for r in report.results} == dict.fromkeys(
        ["image", "instruction", "cache", "value_vectors", "hooks"], "ok"
    ), report.text()
