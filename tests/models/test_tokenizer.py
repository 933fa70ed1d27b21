"""Tokenizer layout, action-bin mapping and unknown-word handling."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from interp.models.corpus import SYNONYMS, build_corpus, vocabulary_words
from interp.models.tokenizer import (
    N_ACTION_BINS,
    SPECIAL_TOKENS,
    UNK,
    ActionBins,
    InstructionEncoder,
    action_to_token_ids,
    load_tokenizer,
    token_ids_to_action,
)
from rollouts.tasks import TASKS, instruction_for, styles_for


def test_corpus_is_deterministic_and_covers_every_instruction():
    assert build_corpus(3, 300) == build_corpus(3, 300)
    assert build_corpus(3, 300) != build_corpus(4, 300)
    text = set(build_corpus(0, 300))
    for task in TASKS:
        for style in styles_for(task):
            assert instruction_for(task, style) in text
    corpus_words = {w for s in build_corpus(0, 20_000) for w in s.split()}
    for word in SYNONYMS["fast"] + SYNONYMS["slow"] + SYNONYMS["up"]:
        assert word in corpus_words


def test_special_tokens_first_and_action_bins_last(tokenizer):
    size = len(tokenizer)
    assert tokenizer.convert_ids_to_tokens(list(range(4))) == list(SPECIAL_TOKENS)
    names = tokenizer.convert_ids_to_tokens(list(range(size - N_ACTION_BINS, size)))
    # OpenVLA's convention: bin b is id V - 1 - b, so the last id is bin 0.
    assert names == [f"<act_{b:03d}>" for b in reversed(range(N_ACTION_BINS))]
    words = set(tokenizer.convert_ids_to_tokens(list(range(4, size - N_ACTION_BINS))))
    assert not any(w.startswith("<act_") for w in words)
    assert {"quickly", "slowly", "drawer", "stove", "bowl", ","} <= words


def test_text_round_trip(tokenizer):
    text = "put the bowl on the plate quickly, lifting it high"
    ids = tokenizer(text)["input_ids"]
    assert ids[0] == tokenizer.bos_token_id and UNK not in tokenizer.convert_ids_to_tokens(ids)
    assert tokenizer.decode(ids, skip_special_tokens=True) == "put the bowl on the plate quickly , lifting it high"
    assert all(
        tokenizer.convert_tokens_to_ids(w) != tokenizer.unk_token_id
        for w in vocabulary_words()
        if w in {t for s in build_corpus(0, 500) for t in s.split()}
    )


def test_action_ids_match_an_independent_digitisation(tokenizer):
    size = len(tokenizer)
    x = np.concatenate([np.linspace(-1, 1, 1001), [-1.0, 1.0, -2.0, 3.0]])
    ids = action_to_token_ids(x, size)
    # Independent formula: 256 uniform edges on [-1, 1], step 2/255; x == 1 is the last edge.
    clipped = np.clip(x, -1, 1)
    digit = np.where(clipped >= 1.0, 256, np.floor((clipped + 1) / (2 / 255) + 1e-12).astype(int) + 1)
    np.testing.assert_array_equal(ids, size - digit)
    assert ids.min() >= size - 256 and ids.max() <= size - 1
    assert action_to_token_ids(np.array([-1.0]), size)[0] == size - 1  # most negative -> last id
    decoded = token_ids_to_action(ids, size)
    inside = np.abs(x) < 1
    assert np.all(np.abs(decoded[inside] - x[inside]) <= 1 / 255 + 1e-9)  # within half a bin
    below = x < 1  # bin 255 holds only x == +1 and decodes to bin 254's centre
    np.testing.assert_array_equal(action_to_token_ids(decoded[below], size), ids[below])


def test_action_bins_agree_with_the_openvla_codec(tokenizer):
    base = pytest.importorskip("interp.protocol")
    size, x = len(tokenizer), np.random.default_rng(0).uniform(-1, 1, 500)
    codec, bins = base.ActionTokenCodec(vocab_end=size), ActionBins(size)
    np.testing.assert_array_equal(codec.encode(x), bins.encode(x))
    np.testing.assert_allclose(codec.decode(bins.encode(x)), bins.decode(bins.encode(x)))


def test_action_bin_spec_round_trips(tmp_path, tokenizer):
    bins = ActionBins(len(tokenizer))
    bins.save(tmp_path / "action_bins.json")
    import json

    spec = json.loads((tmp_path / "action_bins.json").read_text())
    assert spec["n_bins"] == 256 and (spec["low"], spec["high"]) == (-1.0, 1.0)
    assert spec["token_id_range"] == [len(tokenizer) - 256, len(tokenizer) - 1]
    assert ActionBins.from_json(spec) == bins


def test_unknown_words_warn_once_and_map_to_unk(tokenizer):
    encode = InstructionEncoder(tokenizer)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ids = encode("zorble the drawer quickly flimflam")
        encode("zorble the drawer quickly flimflam")
        encode("open the drawer")
    assert len(caught) == 1
    assert "zorble" in str(caught[0].message) and "flimflam" in str(caught[0].message)
    assert ids.count(tokenizer.unk_token_id) == 2
    assert ids[0] == tokenizer.bos_token_id


def test_saved_tokenizer_loads_with_the_same_ids(tmp_path, tokenizer):
    tokenizer.save_pretrained(str(tmp_path))
    loaded = load_tokenizer(tmp_path)
    text = "turn off the stove slowly"
    assert loaded(text)["input_ids"] == tokenizer(text)["input_ids"]
    assert len(loaded) == len(tokenizer)
