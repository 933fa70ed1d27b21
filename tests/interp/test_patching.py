"""Activation patching on the shipped tiny VLA (frames of real demos collected here) and on real HF
LM classes. The checks are ones a broken patch fails: A's activation everywhere must give A's run
exactly, B's own must change nothing, and the logits patching reads must be the model's."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from interp.hooks import Site
from interp.patching import (
    ContrastPair,
    PatchConfig,
    PatchingError,
    RowBatch,
    Side,
    candidate_ids,
    decode,
    demo_pairs,
    patch_contrast,
    patched,
    source_activations,
    summarize,
    write_patching,
)

QUICK, SLOW = "open the top drawer of the cabinet quickly", "open the top drawer of the cabinet slowly"


@pytest.fixture(scope="module")
def vla():
    from interp.adapters.inspect import load_adapter
    from interp.models import checkpoint_path

    torch.set_num_threads(1)
    return load_adapter(checkpoint_path())


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from rollouts.collect import CollectJob, collect

    path = tmp_path_factory.mktemp("patch_demos") / "open_drawer.hdf5"
    return collect(CollectJob("open_drawer", "", 2, 11, path, image_size=64))


@pytest.fixture(scope="module")
def pairs(demos):
    return demo_pairs(demos, a_style="quickly", b_style="slowly", stride=20)


def _cell(summary, metric, site, layer, column, report_columns):
    return summary["cells"][metric][site][layer][report_columns.index(column)]


def test_pairs_come_from_every_demo_frame_with_the_styled_instruction(pairs):
    assert len(pairs) >= 4
    assert {p.a.instruction for p in pairs} == {QUICK} and {p.b.instruction for p in pairs} == {SLOW}
    assert {p.group for p in pairs} == {"episode 0", "episode 1"}
    assert all(p.a.observation is p.b.observation for p in pairs)


def test_a_everywhere_is_a_and_b_own_activation_changes_nothing(vla, pairs):
    a_rows = RowBatch(vla, [p.a for p in pairs])
    b_rows = RowBatch(vla, [p.b for p in pairs])
    candidates = candidate_ids(vla)
    site = Site("resid", 1)
    clean_a, source_a = source_activations(a_rows, [site], candidates)
    clean_b, source_b = source_activations(b_rows, [site], candidates)
    assert np.any(clean_a.actions != clean_b.actions), "quickly and slowly should decode different actions"
    every = list(range(source_a[site].shape[1]))
    with_a, with_b = patched(b_rows, site, [every, every], source_a[site], candidates)  # two columns, one batch
    torch.testing.assert_close(with_a.logits, clean_a.logits, atol=1e-4, rtol=1e-4)
    np.testing.assert_array_equal(with_a.actions, clean_a.actions)
    (own,) = patched(b_rows, site, [every], source_b[site], candidates)
    torch.testing.assert_close(own.logits, clean_b.logits, atol=1e-5, rtol=1e-5)
    np.testing.assert_array_equal(own.actions, clean_b.actions)


def test_decoded_logits_are_the_policys_own_greedy_choice(vla, pairs):
    rows = RowBatch(vla, [p.b for p in pairs])
    candidates = candidate_ids(vla)
    decoded = decode(rows, candidates)
    ids = candidates[decoded.tokens].numpy()
    np.testing.assert_allclose(vla.model.ids_to_action(ids), decoded.actions)


def test_heatmap_recovers_the_whole_gap_at_every_layer_with_all_positions(vla, pairs, tmp_path):
    config = PatchConfig(sites=("resid", "mlp"), layers=(0, vla.n_layers - 1), singles=True, resamples=200)
    result = patch_contrast(vla, pairs, config)
    report = write_patching(result, config, tmp_path)
    columns = report["columns"]
    for layer in (0, 1):  # the residual stream at every position carries the whole run
        for metric in ("logit_recovered", "action_recovered", "translation_recovered"):
            assert _cell(report, metric, "resid", layer, "all", columns)["mean"] == pytest.approx(1.0, abs=1e-3)
    mlp = _cell(report, "logit_recovered", "mlp", 0, "all", columns)["mean"]
    assert 0.0 < mlp < 1.0, "one layer's MLP output is part of the residual, not all of it"
    # image tokens come before the instruction: at layer 0 they cannot differ between A and B
    for metric in ("logit_recovered", "action_shift"):
        assert _cell(report, metric, "resid", 0, "image", columns)["mean"] == pytest.approx(0.0, abs=1e-6)
    word = _cell(report, "logit_recovered", "resid", 0, "slowly>quickly", columns)
    assert word["mean"] > 0.9, "the speed word's own residual at layer 0 carries the contrast"
    assert word["ci95"] is not None and word["ci95"][0] <= word["mean"] <= word["ci95"][1]
    assert {"a1", "a6", "<s>", "state", "img0"} <= set(columns)
    written = json.loads((tmp_path / "patching.json").read_text())
    assert written["cells"]["logit_recovered"]["resid"][1][columns.index("all")]["mean"] == pytest.approx(1.0, abs=1e-3)
    assert (tmp_path / "patching.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_text_models_patch_through_the_protocol(hf_adapter):
    words = ("fast", "slow", "up", "down", "quick", "rapid", "high", "low")
    pairs = [
        ContrastPair(Side(f"{x} up {y}"), Side(f"{x} up {z}"), str(i))
        for i, (x, y, z) in enumerate(zip(words, words[1:], words[2:]))
    ]
    config = PatchConfig(layers=None, singles=True, n_tokens=2, resamples=100)
    result = patch_contrast(hf_adapter, pairs, config)
    summary = summarize(result, config)
    assert set(summary["cells"]) == {"logit_recovered", "logit_diff"}  # no actions in a text model
    gap = summary["clean"]["logit_diff_a"]["mean"] - summary["clean"]["logit_diff_b"]["mean"]
    assert gap > 0, "A's own tokens must score higher in A's run than B's tokens in B's"
    all_column = result.labels.index("all")
    for layer in range(hf_adapter.n_layers):
        cell = summary["cells"]["logit_recovered"]["resid"][layer][all_column]
        assert cell["mean"] == pytest.approx(1.0, abs=1e-4)
    for site in ("attn", "mlp"):  # the attention and MLP outputs are hooked (and change the run)
        assert np.isfinite(result.ld[result.sites.index(site)]).all()
    # positions align from the end of each prompt; a word that differs across pairs is named by place
    assert {"<s>", "up", "w-1", "t1"} <= set(result.labels)


def test_logits_read_off_the_residual_equal_the_forward_pass(hf_adapter):
    rows = RowBatch(hf_adapter, [Side("fast up slow")])
    decoded = decode(rows, candidate_ids(hf_adapter))
    with torch.no_grad():
        logits = hf_adapter.forward(hf_adapter.build_inputs("fast up slow"))[0, -1]
    torch.testing.assert_close(decoded.logits[0, 0], logits.float(), atol=1e-4, rtol=1e-4)


def test_prompts_of_different_layouts_are_refused_by_name(llama_adapter):
    with pytest.raises(PatchingError, match="'fast up' .* 'fast up slow down'.*same positions"):
        patch_contrast(llama_adapter, [ContrastPair(Side("fast up"), Side("fast up slow down"))])


def test_bad_sites_and_layers_name_the_value(llama_adapter):
    pair = [ContrastPair(Side("fast up"), Side("slow up"))]
    with pytest.raises(PatchingError, match="sites \\['ffn_out'\\].*resid, attn, mlp"):
        patch_contrast(llama_adapter, pair, PatchConfig(sites=("ffn_out",)))
    with pytest.raises(PatchingError, match="layers \\[7\\].*0..1"):
        patch_contrast(llama_adapter, pair, PatchConfig(layers=(7,)))


def test_cli_writes_the_heatmap_and_reports_errors_in_one_line(demos, tmp_path, cli):
    out = tmp_path / "patch"
    code, printed, _ = cli(
        "patch",
        "tiny-vla-default",
        "--demos",
        demos,
        "--a-style",
        "quickly",
        "--b-style",
        "slowly",
        "--out",
        out,
        "--sites",
        "resid",
        "--layers",
        "2",
        "--no-singles",
        "--stride",
        "30",
        "--resamples",
        "50",
        "--quiet",
    )
    assert code == 0
    report = json.loads((out / "patching.json").read_text())
    assert report["columns"] == ["all", "prefill", "instruction", "image", "state", "action"]
    assert report["layers"] == [2] and report["bootstrap"]["groups"] == 2
    assert not math.isnan(report["seconds"]) and "top cells" in printed
    code, _, err = cli(
        "patch",
        "tiny-vla-default",
        "--demos",
        demos,
        "--a",
        "x",
        "--a-style",
        "quickly",
        "--b-style",
        "slowly",
        "--out",
        tmp_path / "bad",
    )
    err = err.strip()
    assert code == 2
    assert err.startswith("error: give each side an instruction or a style") and "\n" not in err
