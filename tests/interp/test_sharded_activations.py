"""Sharded activation collection: two workers write shard stores, merged without copying rows,
that read back as exactly the store one process writes."""

import json
import os

import h5py
import numpy as np
import pytest
import torch
from tokenizers import Tokenizer, models, pre_tokenizers
from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

from interp.activations import (
    ActivationStore,
    ShardJob,
    collect_activations,
    collect_sharded,
    text_frames,
)
from interp.adapters.inspect import load_adapter

WORDS = "the robot opens closes drawer stove bowl plate quickly slowly up down front behind on off".split()


@pytest.fixture(scope="module")
def model_and_corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("sharded")
    vocab = {w: i for i, w in enumerate(["<unk>", "<s>", "</s>", "<pad>", *WORDS])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=tok, unk_token="<unk>", bos_token="<s>", eos_token="</s>", pad_token="<pad>"
    )
    torch.manual_seed(0)
    config = LlamaConfig(
        vocab_size=len(vocab),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=2,
        max_position_embeddings=64,
    )
    LlamaForCausalLM(config).save_pretrained(root / "lm")
    tokenizer.save_pretrained(root / "lm")
    rng = np.random.default_rng(0)
    lines = [" ".join(rng.choice(WORDS, size=rng.integers(3, 8))) for _ in range(24)]
    (root / "corpus.txt").write_text("\n".join(lines) + "\n")
    return root


def rows_by_key(store: ActivationStore) -> dict:
    acts = store.read(0, store.n_rows)
    keys = zip(store.index("episode"), store.index("position"))
    return {(int(e), int(p)): acts[i] for i, (e, p) in enumerate(keys)}


@pytest.mark.parametrize("executor", ["local", "ray"])
def test_two_shards_merge_into_the_single_process_store(model_and_corpus, executor, request):
    root = model_and_corpus
    if executor == "ray":
        request.getfixturevalue("ray_session")
    adapter = load_adapter(root / "lm")
    single = collect_activations(
        adapter, text_frames(root / "corpus.txt"), 1, "all", root / "single.h5", dtype="float32", tasks=("text",)
    )
    job = ShardJob(
        str(root / "lm"),
        1,
        "all",
        str(root / f"merged_{executor}.h5"),
        n_shards=2,
        text=str(root / "corpus.txt"),
        dtype="float32",
        tasks=("text",),
    )
    merged = collect_sharded(job, executor=executor, workers=2)
    with ActivationStore(single.path) as a, ActivationStore(merged) as b:
        assert b.n_rows == a.n_rows > 0 and b.tasks == a.tasks == ["text"]
        ra, rb = rows_by_key(a), rows_by_key(b)
        assert ra.keys() == rb.keys()
        for key in ra:
            np.testing.assert_allclose(rb[key], ra[key], rtol=1e-5, atol=1e-6)
        # Every row exactly once, shuffled reads included.
        seen = sum(len(batch) for batch in b.iter_batches(16, seed=1))
        assert seen == b.n_rows
    # The merged file holds references, not rows: it is far smaller than the shards it reads.
    shard_bytes = sum(os.path.getsize(job.shard_path(k)) for k in range(2))
    assert os.path.getsize(merged) < shard_bytes / 4
    with h5py.File(merged, "r") as f:
        assert f["activations"].is_virtual
        assert json.loads(f.attrs["provenance"])["merged_from"][0]["n_rows"] > 0


def test_a_shard_rerun_skips_committed_frames(model_and_corpus):
    root = model_and_corpus
    job = ShardJob(
        str(root / "lm"),
        0,
        "last",
        str(root / "again.h5"),
        n_shards=2,
        text=str(root / "corpus.txt"),
        dtype="float32",
        tasks=("text",),
    )
    first = collect_sharded(job, workers=1)
    with ActivationStore(first) as store:
        rows = store.n_rows
    second = collect_sharded(job, workers=1)
    with ActivationStore(second) as store:
        assert store.n_rows == rows == 24  # one row ('last') per corpus line


def test_sharded_collection_merges_into_one_file_and_removes_its_shards(model_and_corpus, tmp_path):
    root = model_and_corpus
    view = ShardJob(
        str(root / "lm"),
        1,
        "all",
        str(tmp_path / "view.h5"),
        n_shards=2,
        text=str(root / "corpus.txt"),
        dtype="float32",
        tasks=("text",),
        provenance_json=json.dumps({"sources": {"c": "1"}}),
    )
    one = ShardJob(**{**view.__dict__, "out": str(tmp_path / "one.h5")})
    collect_sharded(view, workers=1)  # the virtual view, shards kept
    merged = collect_sharded(one, workers=1, keep_shards=False)
    assert not one.shard_path(0).parent.exists()
    with h5py.File(merged, "r") as f:
        assert not f["activations"].is_virtual
    with ActivationStore(view.out) as a, ActivationStore(merged) as b:
        assert b.n_rows == a.n_rows > 0 and b.tasks == a.tasks
        np.testing.assert_array_equal(b.read(0, b.n_rows), a.read(0, a.n_rows))
        for field in ("episode", "step", "position", "task", "token"):
            np.testing.assert_array_equal(b.index(field), a.index(field))
    stamp = os.stat(merged).st_mtime_ns
    assert str(collect_sharded(one, workers=1, keep_shards=False)) == one.out  # done: nothing rerun
    assert os.stat(merged).st_mtime_ns == stamp and not one.shard_path(0).parent.exists()
