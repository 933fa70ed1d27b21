"""collect_activations: residuals of real (small) models into a store, checked against HF's own
hidden states; interrupted collection resumes without duplicates; the CLI command."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from interp.activations import (
    ActivationStore,
    collect_activations,
    demo_frames,
    text_frames,
)

LINES = [
    "open the drawer",
    "",
    "close the drawer quickly",
    "pick up the bowl",
    "open the drawer slowly",
    "pick up bowl",
    "close the drawer",
]


@pytest.fixture
def corpus(tmp_path):
    path = tmp_path / "corpus.txt"
    path.write_text("\n".join(LINES) + "\n")
    return path


def _sorted_rows(path) -> tuple[np.ndarray, np.ndarray]:
    with ActivationStore(path) as store:
        keys = np.stack([store.index("episode"), store.index("step"), store.index("position")], axis=1)
        order = np.lexsort(keys.T[::-1])
        return keys[order], store.read(0, store.n_rows)[order]


def test_text_collection_matches_hf_hidden_states(tmp_path, corpus, text_adapter):
    out = tmp_path / "base.h5"
    result = collect_activations(
        text_adapter, text_frames(corpus), 1, "instruction", out, batch_size=3, dtype="float32", model_name="tiny-llama"
    )
    expected, expected_keys = [], []
    for line_no, line in enumerate(LINES):
        if not line:
            continue
        ids = text_adapter.tokenizer(line)["input_ids"]
        with torch.no_grad():  # hidden_states[L + 1] is the output of block L (not the last block here)
            hidden = text_adapter.module(torch.tensor([ids]), output_hidden_states=True).hidden_states[2][0]
        expected.append(hidden.numpy())
        expected_keys += [(line_no, 0, p) for p in range(len(ids))]
    assert result.rows == len(expected_keys) and result.frames == 6
    keys, rows = _sorted_rows(out)
    np.testing.assert_array_equal(keys, np.array(expected_keys))
    np.testing.assert_allclose(rows, np.concatenate(expected), atol=1e-5)
    with ActivationStore(out) as store:
        assert store.attrs["hook"] == "model.layers.1.output" and store.attrs["model"] == "tiny-llama"
        assert store.tasks == ["text"] and store.index("token")[0] == 1  # BOS counts as instruction


def test_interrupted_collection_resumes_to_the_uninterrupted_store(tmp_path, corpus, text_adapter):
    def run(out, frames):
        return collect_activations(text_adapter, frames, 0, "all", out, batch_size=2, dtype="float32", chunk_rows=4)

    def interrupted(frames, after):
        for i, frame in enumerate(frames):
            if i == after:
                raise KeyboardInterrupt
            yield frame

    full, part = tmp_path / "full.h5", tmp_path / "part.h5"
    run(full, text_frames(corpus))
    with pytest.raises(KeyboardInterrupt):
        run(part, interrupted(text_frames(corpus), 4))
    with ActivationStore(part) as store, ActivationStore(full) as reference:
        assert 0 < store.n_rows < reference.n_rows
    assert run(part, text_frames(corpus)).skipped_frames > 0
    (k_full, r_full), (k_part, r_part) = _sorted_rows(full), _sorted_rows(part)
    np.testing.assert_array_equal(k_part, k_full)  # the same rows, none twice
    np.testing.assert_allclose(r_part, r_full, atol=1e-5)


def test_demo_collection_on_an_openvla_layout_model(tmp_path, demos_dir, vla_adapter):
    out = tmp_path / "vla.h5"
    result = collect_activations(vla_adapter, demo_frames(demos_dir), 0, "instruction,image", out, batch_size=4)
    frames = list(demo_frames(demos_dir))
    assert result.frames == 9 and [f.episode for f in frames] == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    frame = frames[4]  # a.hdf5 demo_1, step 1
    inputs = vla_adapter.build_inputs(frame.instruction, frame.observation)
    keep = (inputs.mask("instruction") | inputs.mask("image")).numpy()
    with torch.no_grad():
        lm = vla_adapter.module.language_model.model
        hidden = lm(inputs_embeds=inputs.inputs_embeds, output_hidden_states=True).hidden_states[1][0]
    with ActivationStore(out) as store:
        assert store.dtype == np.float16 and store.tasks == ["open", "close", "pick"]
        rows = (store.index("episode") == 1) & (store.index("step") == 1)
        np.testing.assert_allclose(
            store.read(0, store.n_rows)[rows].astype(np.float32), hidden[keep].numpy(), atol=2e-3, rtol=2e-3
        )
        assert (store.index("token")[rows] == -1).sum() == int(inputs.mask("image").sum()) == 4  # 16x16 px, 8x8 patches
        assert set(store.index("task")[rows]) == {1}


def test_cli_activations_from_a_saved_text_model(tmp_path, corpus, text_adapter, cli):
    model_dir = tmp_path / "base_lm"
    text_adapter.module.save_pretrained(model_dir)
    text_adapter.tokenizer.save_pretrained(model_dir)
    out = tmp_path / "acts" / "base_l1.h5"
    assert (
        cli(
            "activations",
            model_dir,
            "--text",
            corpus,
            "--layer",
            "1",
            "--positions",
            "instruction",
            "--out",
            out,
            "--quiet",
        ).code
        == 0
    )
    with ActivationStore(out) as store:
        assert store.n_rows == sum(len(text_adapter.tokenizer(line)["input_ids"]) for line in LINES if line)
        assert str(corpus) in store.attrs["provenance"]["sources"]
    code, _, err = cli("activations", model_dir, "--text", corpus, "--demos", tmp_path, "--layer", "1", "--out", out)
    assert code == 2 and err.strip() == "error: give exactly one of --demos or --text"


def test_unknown_positions_fail_before_any_file_is_written(tmp_path, corpus, text_adapter):
    from interp.activations import ActivationStoreError

    with pytest.raises(ActivationStoreError, match="positions 'instructions': expected 'all', 'last' or"):
        collect_activations(text_adapter, text_frames(corpus), 0, "instructions", tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists()
