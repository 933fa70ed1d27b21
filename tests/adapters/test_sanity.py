"""interp.adapters.sanity and `vla-steer inspect --sanity`, on OpenVLA-shaped stand-ins built from
HF Llama classes: a sound one passes; one whose image path is cut (pixel_values never reach the
features, what OpenVLA's remote code does on transformers >= 4.50) fails the image check; one whose
decoder drops its KV cache fails the cache check; `evaluate` refuses the cut one before any episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from transformers import LlamaModel

from interp.adapters import OpenVLAAdapter
from interp.adapters.inspect import ADAPTER_LOADERS, AdapterLoader
from interp.adapters.sanity import INSTRUCTIONS, run_sanity, uncached_decode
from steering.cli import main

STATS = {"q01": [-0.5] * 7, "q99": [0.5] * 7}
MARKER = "sanity_stand_in"


class PixelBlindBackbone(nn.Module):
    """The stand-in backbone's conv, run on a fixed grey frame whatever ``pixel_values`` holds:
    the image path is cut."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 24, kernel_size=8, stride=8)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.conv(torch.full_like(pixel_values, 0.5)).flatten(2).transpose(1, 2)


class CacheDroppingLlamaModel(LlamaModel):
    """A Llama decoder that names the KV cache in its signature and then ignores it (and the mask)."""

    def forward(
        self,
        input_ids=None,
        attention_mask=None,
        position_ids=None,
        past_key_values=None,
        inputs_embeds=None,
        use_cache=None,
        **kwargs,
    ):
        return super().forward(input_ids=input_ids, inputs_embeds=inputs_embeds, use_cache=use_cache, **kwargs)


def _adapter(model: nn.Module, tokenizer) -> OpenVLAAdapter:
    return OpenVLAAdapter(model, tokenizer, STATS, image_size=32)


@pytest.fixture(scope="module")
def tokenizer(make_tokenizer):
    return make_tokenizer(32000, extra_words=tuple(" ".join(INSTRUCTIONS).split()))


@pytest.fixture(scope="module")
def sound(make_openvla, tokenizer) -> OpenVLAAdapter:
    return _adapter(make_openvla(), tokenizer)


@pytest.fixture(scope="module")
def pixel_blind(make_openvla, tokenizer) -> OpenVLAAdapter:
    return _adapter(make_openvla(backbone=PixelBlindBackbone()), tokenizer)


def _statuses(report) -> dict[str, str]:
    return {r.name: r.status for r in report.results}


def test_a_sound_stand_in_passes_every_check(sound) -> None:
    report = run_sanity(sound, "sound")
    assert _statuses(report) == dict.fromkeys(["image", "instruction", "cache", "value_vectors", "hooks"], "ok")
    assert report.failed == [] and report.text().endswith("all checks that apply passed")


def test_the_uncached_reference_equals_decoding_with_the_hf_model_itself(sound, make_openvla) -> None:
    inputs = sound.build_inputs(INSTRUCTIONS[0], sound.blank_observation(128))
    lm, seq, expected = sound.module.language_model, inputs.inputs_embeds, []
    with torch.no_grad():
        for _ in range(3):
            expected.append(int(lm(inputs_embeds=seq).logits[0, -1].argmax()))
            seq = torch.cat([seq, lm.model.embed_tokens(torch.tensor([[expected[-1]]]))], dim=1)
    assert uncached_decode(sound, inputs, 3) == expected == sound.greedy_decode(inputs, 3)


def test_the_image_check_fires_when_pixel_values_never_reach_the_model(pixel_blind) -> None:
    black, white = pixel_blind.blank_observation(0), pixel_blind.blank_observation(255)
    assert black["image"].max() == 0 and white["image"].min() == 255
    torch.testing.assert_close(pixel_blind.image_embeds(black), pixel_blind.image_embeds(white))  # truly cut
    np.testing.assert_array_equal(pixel_blind.act(black, INSTRUCTIONS[0]), pixel_blind.act(white, INSTRUCTIONS[0]))
    report = run_sanity(pixel_blind, "pixel-blind")
    assert report.failed == ["image"]
    line = next(r.line() for r in report.results if r.name == "image")
    assert line.startswith("failed   image") and "the model ignores them" in line
    assert "FAILED: image" in report.text()


def test_the_cache_check_fires_when_the_decoder_drops_its_cache(make_llama, make_openvla, tokenizer) -> None:
    lm = make_llama(32064)
    dropping = CacheDroppingLlamaModel(lm.config)
    dropping.load_state_dict(lm.model.state_dict())
    lm.model = dropping.eval()
    adapter = _adapter(make_openvla(language_model=lm), tokenizer)
    inputs = adapter.build_inputs(INSTRUCTIONS[0], adapter.blank_observation(128))
    assert adapter.greedy_decode(inputs, 3) != uncached_decode(adapter, inputs, 3)
    report = run_sanity(adapter, "cache-dropping")
    assert "cache" in report.failed and _statuses(report)["value_vectors"] == "ok"
    assert "KV-cached decoding gives" in next(r.detail for r in report.results if r.name == "cache")


def test_a_text_only_model_skips_the_image_checks(make_llama, small_tokenizer) -> None:
    from interp.adapters import HFCausalLMAdapter

    report = run_sanity(HFCausalLMAdapter(make_llama(128), small_tokenizer), "lm", cheap=True)
    assert _statuses(report) == {"image": "skipped", "instruction": "skipped", "cache": "ok", "value_vectors": "ok"}
    assert report.failed == []


@pytest.fixture()
def registered(tmp_path, monkeypatch, pixel_blind) -> Path:
    """A model directory that a registered loader (the registry's extension point) turns into the
    pixel-blind stand-in."""
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / MARKER).write_text("{}")
    loader = AdapterLoader(lambda p: (p / MARKER).is_file(), lambda p, **options: pixel_blind, "sanity stand-ins")
    monkeypatch.setitem(ADAPTER_LOADERS, "sanity_stand_in", loader)
    return tmp_path / "model"


def _exit_code(argv: list[str]) -> int:
    with pytest.raises(SystemExit) as done:
        main(argv)
    return int(done.value.code or 0)


def test_inspect_sanity_names_the_failed_check_and_exits_2(registered, capsys) -> None:
    assert _exit_code(["inspect", "--sanity", str(registered)]) == 2
    out, err = capsys.readouterr()
    assert f"sanity of {registered}" in out and "failed   image" in out and "ok       cache" in out
    assert err.startswith("error: ") and "fails the sanity checks: image" in err and len(err.splitlines()) == 1


def test_evaluate_refuses_the_model_before_the_first_episode(registered, tmp_path, capsys) -> None:
    out = tmp_path / "run"
    code = _exit_code(
        [
            "evaluate",
            "--model",
            str(registered),
            "--task",
            "open_drawer",
            "--episodes",
            "1",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "fails the sanity check (image)" in err and "inspect --sanity" in err
    assert not (out / "episodes.jsonl").exists()
