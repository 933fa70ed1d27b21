"""ActivationStore: chunked HDF5, resumable writes, NaN/Inf checks, shuffled out-of-core reads
(collection from models is tested in tests/sae/test_collect.py, beside the test models)."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import textwrap
import tracemalloc

import h5py
import numpy as np
import pytest
import torch

from interp.activations import (
    ActivationStore,
    ActivationStoreError,
    ActivationWriter,
    Frame,
    NonFiniteActivationsError,
    StoreSpec,
    demo_frames,
    text_frames,
)
from vla_steer.errors import DatasetError

D = 16


def _rows(n: int, d: int = D, offset: int = 0) -> np.ndarray:
    """Row i carries its own id in column 0, so any read-back can be traced to its row."""
    x = np.random.default_rng(offset).standard_normal((n, d)).astype(np.float32)
    x[:, 0] = np.arange(offset, offset + n)
    return x


def _write(path, x: np.ndarray, chunk_rows: int = 64, dtype: str = "float32", frame_rows: int = 8) -> None:
    spec = StoreSpec(x.shape[1], dtype, "m", 2, "model.layers.2.output", "instruction")
    with ActivationWriter(path, spec, chunk_rows=chunk_rows, overwrite=True) as w:
        for start in range(0, len(x), frame_rows):
            n = len(x[start : start + frame_rows])
            w.append(
                x[start : start + n],
                episode=start // frame_rows,
                step=0,
                position=np.arange(n),
                task=w.task_id(f"task{start // 100}"),
                token=7,
            )


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ---- writing and reading back ----------------------------------------------------------------
@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_round_trip_reads_back_with_plain_h5py(tmp_path, dtype):
    x = _rows(1000)
    x[:, 0] /= 1000  # keep ids exact in float16 too
    path = tmp_path / "acts.h5"
    _write(path, x, dtype=dtype)
    with h5py.File(path, "r") as f:
        assert f["activations"].dtype == np.dtype(dtype)
        assert f["activations"].chunks == (64, D)
        np.testing.assert_array_equal(f["activations"][()], x.astype(dtype))
        np.testing.assert_array_equal(f["index/episode"][()], np.arange(1000) // 8)
        np.testing.assert_array_equal(f["index/position"][()], np.tile(np.arange(8), 125))
        np.testing.assert_array_equal(f["index/token"][()], 7)
        assert f.attrs["n_rows"] == 1000 and f.attrs["layer"] == 2 and f.attrs["dtype"] == dtype
        assert f.attrs["hook"] == "model.layers.2.output" and f.attrs["positions"] == "instruction"
    with ActivationStore(path) as store:
        assert store.tasks == [f"task{i}" for i in range(10)]
        np.testing.assert_array_equal(store.index("task"), np.arange(1000) // 8 * 8 // 100)
        np.testing.assert_array_equal(store.read(100, 300), x[100:300].astype(dtype))


def test_writer_resumes_after_a_hard_crash_and_drops_uncommitted_rows(tmp_path):
    """A process killed mid-write (rows written past the last commit, file never closed)."""
    path = tmp_path / "acts.h5"
    script = textwrap.dedent(f"""
        import os, numpy as np
        from interp.activations import ActivationWriter, StoreSpec
        w = ActivationWriter({str(path)!r}, StoreSpec({D}, "float32", "m", 2, "h", "instruction"), chunk_rows=16)
        x = np.ones((40, {D}), np.float32)
        for i in range(5):
            w.append(x[:8] * i, episode=i, step=0)      # 40 rows, 32 committed (2 chunks), 8 queued
        ds = w._h5["activations"]                      # what a kill inside flush() leaves behind:
        ds.resize(45, axis=0); ds[32:45] = 99.0        # rows written, n_rows not yet advanced
        w._h5.flush()
        os._exit(1)                                    # no close, no final flush
    """)
    subprocess.run([sys.executable, "-c", script], check=False, cwd=str(tmp_path))
    with ActivationStore(path) as store:
        assert store.n_rows == 32
        assert sorted(set(store.index("episode"))) == [0, 1, 2, 3]
    spec = StoreSpec(D, "float32", "m", 2, "h", "instruction")
    with ActivationWriter(path, spec) as w:
        assert w.truncated == 13
        assert w.has_frame(3, 0) and not w.has_frame(4, 0)
        w.append(np.full((8, D), 4.0, np.float32), episode=4, step=0)
    with h5py.File(path, "r") as f:
        assert f["activations"].shape == (40, D) and f.attrs["n_rows"] == 40
        np.testing.assert_array_equal(f["index/episode"][()], np.repeat(np.arange(5), 8))
        np.testing.assert_array_equal(f["activations"][32:, 0], 4.0)


def test_resuming_with_a_different_spec_is_refused_and_the_file_untouched(tmp_path):
    path = tmp_path / "acts.h5"
    _write(path, _rows(100))
    before = _sha(path)
    with pytest.raises(ActivationStoreError, match=r"layer.*store has 2 but this run writes 5"):
        ActivationWriter(path, StoreSpec(D, "float32", "m", 5, "model.layers.2.output", "instruction"))
    assert _sha(path) == before


# ---- NaN / Inf ---------------------------------------------------------------------------------
def test_nonfinite_rows_are_rejected_when_written_and_nothing_committed_is_lost(tmp_path):
    path = tmp_path / "acts.h5"
    spec = StoreSpec(D, "float16", "m", 2, "h", "instruction")
    with ActivationWriter(path, spec, chunk_rows=16, overwrite=True) as w:
        w.append(np.ones((20, D), np.float32), episode=0, step=0)
        bad = np.ones((10, D), np.float32)
        bad[3, 5], bad[7, 0] = np.nan, 1e6  # 1e6 overflows float16 to inf
        with pytest.raises(NonFiniteActivationsError) as err:
            w.append(bad, episode=1, step=2)
        assert err.value.rows.tolist() == [23, 27]
        assert "rows 23, 27" in str(err.value) and "(1, 2)" in str(err.value)
        w.append(np.full((4, D), 2.0, np.float32), episode=2, step=0)
    with ActivationStore(path) as store:
        assert store.n_rows == 24
        np.testing.assert_array_equal(store.index("episode"), [0] * 20 + [2] * 4)


def test_nonfinite_rows_are_detected_when_read_with_their_row_numbers(tmp_path):
    path = tmp_path / "acts.h5"
    _write(path, _rows(500))
    with h5py.File(path, "r+") as f:  # corrupted by something outside the writer
        f["activations"][123, 4] = np.inf
        f["activations"][456, 1] = np.nan
    with ActivationStore(path) as store:
        with pytest.raises(NonFiniteActivationsError, match="rows 123"):
            for _ in store.iter_batches(32, shuffle=False):
                pass
        with pytest.raises(NonFiniteActivationsError) as err:
            store.validate()
        assert err.value.rows.tolist() == [123, 456]


# ---- shuffled reader ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("store") / "acts.h5"
    _write(path, _rows(3000))
    return path


def _ids(batches) -> np.ndarray:
    return np.concatenate([b[:, 0].numpy() for b in batches]).astype(np.int64)


def test_shuffled_epoch_covers_every_row_exactly_once_and_is_seeded(store_path):
    with ActivationStore(store_path) as store:

        def epoch(seed, e, **kw):
            return list(store.iter_batches(128, seed=seed, epoch=e, buffer_rows=512, read_rows=64, **kw))

        first = epoch(0, 0)
        ids = _ids(first)
        assert sorted(ids.tolist()) == list(range(3000))
        assert [len(b) for b in first] == [128] * 23 + [3000 - 23 * 128]
        assert all(b.dtype == torch.float32 for b in first)
        np.testing.assert_array_equal(_ids(epoch(0, 0)), ids)
        assert not np.array_equal(_ids(epoch(0, 1)), ids) and not np.array_equal(_ids(epoch(1, 0)), ids)
        # mixed across blocks: a batch draws from many 64-row blocks, not one
        assert len(np.unique(ids[:128] // 64)) > 4
        np.testing.assert_array_equal(_ids(epoch(0, 0, start_batch=5)), ids[5 * 128 :])
        assert [len(b) for b in epoch(0, 0, drop_last=True)] == [128] * 23
        # the values are the rows themselves
        x = _rows(3000)
        np.testing.assert_array_equal(first[0].numpy(), x[_ids(first[:1])])


def test_unshuffled_reads_file_order_and_row_ranges(store_path):
    with ActivationStore(store_path) as store:
        np.testing.assert_array_equal(_ids(store.iter_batches(100, shuffle=False, read_rows=64)), np.arange(3000))
        ranged = _ids(store.iter_batches(50, seed=3, row_range=(1000, 1500)))
        assert sorted(ranged.tolist()) == list(range(1000, 1500))


def test_reader_memory_is_bounded_by_buffer_and_block_not_file_size(tmp_path):
    path = tmp_path / "big.h5"
    n, d = 40_000, 64
    spec = StoreSpec(d, "float32", "m", 0, "h", "all")
    with ActivationWriter(path, spec, chunk_rows=256, overwrite=True) as w:
        for s in range(0, n, 4000):
            w.append(np.random.default_rng(s).standard_normal((4000, d)).astype(np.float32), episode=s, step=0)
    row_bytes, buffer_rows = d * 4, 2048
    with ActivationStore(path) as store:
        tracemalloc.start()
        count = sum(len(b) for b in store.iter_batches(256, buffer_rows=buffer_rows, read_rows=256))
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert count == n
    file_bytes = n * row_bytes  # 10 MiB
    bound = (buffer_rows + 3 * 256) * row_bytes * 1.5 + 256 * 1024  # buffer + block + batches, slack
    assert peak < bound < file_bytes / 4, (peak, bound, file_bytes)


def test_a_trainers_stream_repeats_epochs_and_refuses_a_store_smaller_than_a_batch(tmp_path):
    """Full batches only, so 40 rows in batches of 16 give 2 per epoch; with 40 rows a batch of 64
    would never come, which is said before any batch rather than waited on forever."""
    path = tmp_path / "small.h5"
    _write(path, _rows(40))
    with ActivationStore(path) as store:
        stream = store.stream(16, seed=1)
        batches = [next(stream) for _ in range(4)]
        assert [len(b) for b in batches] == [16] * 4
        first_epoch = _ids(store.iter_batches(16, seed=1, epoch=0, drop_last=True))
        np.testing.assert_array_equal(_ids(batches[:2]), first_epoch)
        with pytest.raises(ActivationStoreError, match=r"small.h5.*40 rows, fewer than one batch of 64"):
            store.stream(64)
        with pytest.raises(ActivationStoreError, match="10 rows, fewer than one batch of 16"):
            store.stream(16, row_range=(0, 10))


def test_empty_and_malformed_stores_raise_clear_errors(tmp_path):
    path = tmp_path / "empty.h5"
    ActivationWriter(path, StoreSpec(D, "float32"), overwrite=True).close()
    with ActivationStore(path) as store:
        with pytest.raises(ActivationStoreError, match=r"empty.h5.*empty \(0 committed rows\)"):
            next(store.iter_batches(8))
    with pytest.raises(ActivationStoreError, match="nope.h5.*not found"):
        ActivationStore(tmp_path / "nope.h5")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(ActivationStoreError, match="format"):
        ActivationStore(other)


def test_frames_from_a_missing_corpus_or_demo_dir_raise(tmp_path):
    with pytest.raises(ActivationStoreError, match="corpus not found"):
        list(text_frames(tmp_path / "missing.txt"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no .hdf5"):
        list(demo_frames(tmp_path / "empty"))
    assert Frame(0, 0, "t", "x").observation is None
