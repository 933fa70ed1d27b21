"""Residual-stream activations on disk, out of core: :class:`ActivationStore` and collection.

File layout (one HDF5 file, chunked, uncompressed so reads run at disk speed)::

    activations           [N, d] float16 or float32, chunks of ``chunk_rows`` rows
    index/episode         [N] int32   episode id (demo order over sorted files; line for text)
    index/step            [N] int32   step within the episode (0 for text)
    index/position        [N] int32   token position within the forward pass
    index/task            [N] int32   index into the ``tasks`` attribute
    index/token           [N] int32   token id at that position, -1 where none (image, state)
    attrs                 format, d_model, dtype, model, layer, hook, positions, n_rows,
                          tasks (JSON list), provenance (JSON), store_id

Rows ``[0, n_rows)`` are committed: the writer grows the datasets, writes, then sets the
``n_rows`` attribute and flushes. Anything past ``n_rows`` is the remains of an interrupted write;
readers ignore it and a reopening writer truncates it. Commits happen only between ``append``
calls, so a frame's rows are committed together and resuming by ``(episode, step)`` never
duplicates or splits a frame.

Reading never loads the whole file: :meth:`ActivationStore.iter_batches` streams chunk-aligned
blocks in a seeded random order into a fixed-size mixing buffer and emits its rows in a random
order, so memory stays at ``buffer_rows`` rows whatever ``N`` is (10 M x 2048 fp16 = 41 GB).

Collection (:func:`collect_activations`) runs an adapter over frames (LIBERO demos, or lines of
a text corpus for a text-only model) and appends the residuals after block ``layer`` at the
chosen positions. The capture goes through :func:`block_output_hook`, the one place here that
touches module hooks, so it can be swapped for the shared capture API of ``interp.hooks``.
"""
from __future__ import annotations

import hashlib
import json
import os
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from steering.errors import VlaSteerError
from steering.files import atomic_path

if TYPE_CHECKING:
    import torch

    from interp.adapters.base import ModelInputs, VLAAdapter

STORE_FORMAT = "vla-steer-activations/1"
ACTS = "activations"
INDEX_FIELDS: tuple[str, ...] = ("episode", "step", "position", "task", "token")
DTYPES: tuple[str, ...] = ("float16", "float32")
#: One HDF5 chunk is about this many bytes; reads are whole chunks, so this sets the I/O grain.
CHUNK_BYTES = 1 << 20
#: Index arrays use big chunks of their own: they are tiny per row.
INDEX_CHUNK_ROWS = 1 << 16
#: Metadata attributes a resuming writer requires to match.
_MATCH_ATTRS: tuple[str, ...] = ("d_model", "dtype", "model", "layer", "hook", "positions")
_LIBVER = ("v108", "v110")  # superblock v2: no "open for writing" flag survives a crash


class ActivationStoreError(VlaSteerError):
    """A store that is missing, malformed, empty, or incompatible with what is asked of it."""


class NonFiniteActivationsError(ActivationStoreError):
    """NaN or Inf activations; ``rows`` holds the (global) row numbers."""

    def __init__(self, path: Path | str, rows: np.ndarray, when: str, detail: str = ""):
        self.rows = np.asarray(rows, dtype=np.int64)
        shown = ", ".join(str(r) for r in self.rows[:10]) + (" ..." if len(self.rows) > 10 else "")
        super().__init__(f"{path}: {len(self.rows)} row(s) with NaN/Inf activations {when} "
                         f"(rows {shown}){detail}; expected finite values")


def _error(path: Path | str, key: str | None, expected: str) -> ActivationStoreError:
    where = f"{path}" + (f" [{key}]" if key else "")
    return ActivationStoreError(f"{where}: {expected}")


def default_chunk_rows(d_model: int, dtype: str) -> int:
    """Rows per ~1 MiB chunk, a power of two (so read blocks align to whole chunks)."""
    rows = max(1, CHUNK_BYTES // (d_model * np.dtype(dtype).itemsize))
    return 1 << (rows.bit_length() - 1)


#: IEEE layouts: |bits| (sign cleared) >= the all-ones exponent exactly for NaN and Inf.
_IEEE_BITS = {np.dtype(np.float16): (np.uint16, 0x7FFF, 0x7C00), np.dtype(np.float32): (np.uint32, 0x7FFFFFFF, 0x7F800000)}


def _nonfinite_rows(block: np.ndarray) -> np.ndarray:
    """Rows holding NaN or Inf. Integer bit tests, one block-wide max first (the common, clean
    case): numpy's float16 ``isfinite`` is several times slower."""
    if block.dtype not in _IEEE_BITS or not block.flags.c_contiguous:
        return np.flatnonzero(~np.isfinite(block).all(axis=1))
    uint, magnitude, exponent = _IEEE_BITS[block.dtype]
    bits = block.view(uint) & uint(magnitude)
    if bits.size == 0 or bits.max() < exponent:
        return np.empty(0, dtype=np.int64)
    return np.flatnonzero(bits.max(axis=1) >= exponent)


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------
class ActivationStore:
    """Read-only view of a store. Only committed rows (``n_rows``) are visible."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self._h5 = _open_h5(self.path, "r")
        try:
            self.attrs = _read_attrs(self._h5, self.path)
            self._acts: h5py.Dataset = self._h5[ACTS]
        except BaseException:
            self._h5.close()
            raise

    # ---- metadata ---------------------------------------------------------------------------
    def __enter__(self) -> ActivationStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._h5.close()

    def __len__(self) -> int:
        return self.n_rows

    def __repr__(self) -> str:
        return f"ActivationStore({str(self.path)!r}, rows={self.n_rows}, d={self.d_model}, {self.dtype})"

    @property
    def n_rows(self) -> int:
        return int(self.attrs["n_rows"])

    @property
    def d_model(self) -> int:
        return int(self.attrs["d_model"])

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(self.attrs["dtype"])

    @property
    def chunk_rows(self) -> int:
        chunks = self._acts.chunks          # None for a merged (virtual) store: use its shards' grain
        return int(chunks[0]) if chunks else int(self.attrs.get("chunk_rows", default_chunk_rows(self.d_model, str(self.dtype))))

    @property
    def tasks(self) -> list[str]:
        return list(self.attrs["tasks"])

    def require_rows(self) -> None:
        """Raise unless the store holds at least one committed row."""
        if self.n_rows == 0:
            raise _error(self.path, ACTS, "the store is empty (0 committed rows); collect activations first")

    def require_width(self, d_in: int, what: str) -> None:
        if self.d_model != d_in:
            raise _error(self.path, "d_model", f"rows are {self.d_model} wide but {what} expects d_in={d_in}")

    def index(self, field: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """One index array (``episode``, ``step``, ``position``, ``task`` or ``token``), committed rows."""
        if field not in INDEX_FIELDS:
            raise _error(self.path, f"index/{field}", f"no such index; expected one of {', '.join(INDEX_FIELDS)}")
        stop = self.n_rows if stop is None else min(stop, self.n_rows)
        return self._h5["index"][field][start:stop]

    def fingerprint(self) -> dict[str, Any]:
        """Provenance for artifacts made from this store: identity, shape and a content sample.

        Hashing 41 GB per use is impractical, so the hash covers the first and last chunks."""
        digest = hashlib.sha256()
        n, step = self.n_rows, self.chunk_rows
        for start in sorted({0, max(0, n - step)}):
            digest.update(self.read(start, min(n, start + step), check=False).tobytes())
        return {"path": str(self.path), "store_id": self.attrs["store_id"], "n_rows": n,
                "d_model": self.d_model, "dtype": str(self.dtype), "model": self.attrs["model"],
                "layer": self.attrs["layer"], "hook": self.attrs["hook"],
                "positions": self.attrs["positions"], "sample_sha256": digest.hexdigest()}

    # ---- sequential access ------------------------------------------------------------------
    def read(self, start: int, stop: int, check: bool = True) -> np.ndarray:
        """Rows ``[start, stop)`` as stored; NaN/Inf raise with their row numbers when ``check``."""
        start, stop = max(0, start), min(stop, self.n_rows)
        return self.read_into(np.empty((max(0, stop - start), self.d_model), dtype=self.dtype), start, check)

    def read_into(self, out: np.ndarray, start: int, check: bool = True) -> np.ndarray:
        """Fill ``out`` (C-contiguous, the store's dtype) with the rows from ``start`` on."""
        if len(out):
            self._acts.read_direct(out, np.s_[start: start + len(out)])
            if check:
                self._check(out, start)
        return out

    def _check(self, block: np.ndarray, start: int) -> None:
        bad = _nonfinite_rows(block)
        if len(bad):
            raise NonFiniteActivationsError(self.path, bad + start, "when read")

    def _blocks(self, read_rows: int, row_range: tuple[int, int] | None) -> list[tuple[int, int]]:
        lo, hi = (0, self.n_rows) if row_range is None else (max(0, row_range[0]), min(row_range[1], self.n_rows))
        return [(s, min(s + read_rows, hi)) for s in range(lo, hi, read_rows)]

    def _read_rows(self, read_rows: int | None) -> int:
        """Whole chunks per read (about 4 MiB by default)."""
        if read_rows is None:
            return self.chunk_rows * 4
        return max(self.chunk_rows, -(-read_rows // self.chunk_rows) * self.chunk_rows)

    def iter_chunks(self, read_rows: int | None = None, row_range: tuple[int, int] | None = None,
                    max_rows: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """``(first_row, block)`` in file order, each block checked for NaN/Inf."""
        remaining = self.n_rows if max_rows is None else max_rows
        for start, stop in self._blocks(self._read_rows(read_rows), row_range):
            if remaining <= 0:
                return
            stop = min(stop, start + remaining)
            remaining -= stop - start
            yield start, self.read(start, stop)

    def validate(self) -> int:
        """Scan every committed row (chunk by chunk); raise listing all NaN/Inf rows; return N."""
        bad = [_nonfinite_rows(self.read(s, e, check=False)) + s for s, e in self._blocks(self._read_rows(None), None)]
        rows = np.concatenate(bad) if bad else np.empty(0, np.int64)
        if len(rows):
            raise NonFiniteActivationsError(self.path, rows, "in the store")
        return self.n_rows

    def mean_and_norm(self, max_rows: int | None = None) -> tuple[np.ndarray, float]:
        """Mean row (float64) and mean row L2 norm, streamed over (up to ``max_rows``) rows."""
        self.require_rows()
        total, norm_sum, count = np.zeros(self.d_model), 0.0, 0
        for _, block in self.iter_chunks(max_rows=max_rows):
            block = block.astype(np.float64)
            total += block.sum(axis=0)
            norm_sum += float(np.linalg.norm(block, axis=1).sum())
            count += len(block)
        return total / count, norm_sum / count

    # ---- shuffled batches -------------------------------------------------------------------
    def iter_batches(
        self,
        batch_size: int,
        *,
        shuffle: bool = True,
        seed: int = 0,
        epoch: int = 0,
        buffer_rows: int | None = None,
        read_rows: int | None = None,
        drop_last: bool = False,
        start_batch: int = 0,
        row_range: tuple[int, int] | None = None,
        device: str | torch.device | None = None,
        dtype: torch.dtype | None = None,
    ) -> Iterator[torch.Tensor]:
        """One epoch of ``[batch_size, d]`` tensors; every row exactly once (the last batch may
        be short unless ``drop_last``).

        Shuffling: the chunk-aligned blocks are read in an order drawn from ``(seed, epoch)``
        into a mixing buffer of ``buffer_rows`` rows (default 32 blocks, so each batch draws on 32
        places of the file); each full buffer is emitted in a random order of its rows, the
        remainder below one batch carried into the next fill. ``start_batch`` skips that many
        batches (they are still read, but not materialised) so a resumed run sees the same
        sequence. ``dtype`` defaults to float32 (cast on the device when it is a GPU, where
        batches go through a pinned staging ring)."""
        import torch

        if batch_size < 1:
            raise _error(self.path, None, f"batch_size must be >= 1, got {batch_size}")
        self.require_rows()
        rows = self._read_rows(read_rows)
        blocks = self._blocks(rows, row_range)
        rng = np.random.default_rng([seed, epoch])
        if shuffle:
            # room for a block beside a leftover partial batch, whatever buffer_rows says
            capacity = max(rows + batch_size, buffer_rows if buffer_rows is not None else 32 * rows)
            capacity = min(capacity, sum(b - a for a, b in blocks) + batch_size)  # small stores: no more
            indices = _mixed_batches(self, blocks, capacity, batch_size, rng)
        else:
            indices = _sequential_batches(self, blocks, batch_size)
        sink = _BatchSink(self.d_model, batch_size, torch.device(device or "cpu"), dtype or torch.float32)
        for i, (buffer, take) in enumerate(indices):
            if drop_last and len(take) < batch_size:
                return
            if i >= start_batch:
                yield sink(buffer, take)

    def stream(self, batch_size: int, *, seed: int = 0, start_epoch: int = 0, **kwargs: Any) -> Iterator[torch.Tensor]:
        """Endless full batches, epoch after epoch (each reshuffled): a data provider for trainers."""
        epoch = start_epoch
        while True:
            yield from self.iter_batches(batch_size, seed=seed, epoch=epoch, drop_last=True, **kwargs)
            epoch += 1


def _sequential_batches(store: ActivationStore, blocks: list[tuple[int, int]],
                        batch_size: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """File-order batches: blocks are appended to a small carry buffer and sliced off."""
    carry = np.empty((0, store.d_model), dtype=store.dtype)
    for start, stop in blocks:
        carry = np.concatenate([carry, store.read(start, stop)])
        full = len(carry) - len(carry) % batch_size
        for i in range(0, full, batch_size):
            yield carry, np.arange(i, i + batch_size)
        carry = carry[full:]
    if len(carry):
        yield carry, np.arange(len(carry))


def _mixed_batches(store: ActivationStore, blocks: list[tuple[int, int]], capacity: int, batch_size: int,
                   rng: np.random.Generator) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """The mixing buffer: yields ``(buffer, rows)`` pairs; the buffer's ``rows`` form one batch.

    Blocks, in a random order, are read straight into the buffer (contiguous reads, no scatter)
    until it is full; its rows are then emitted in a random order as whole batches, and the few
    left over (less than a batch) move to the front and mix with the next fill. Every row
    enters once and leaves once."""
    order = deque(blocks[i] for i in rng.permutation(len(blocks)))
    buffer = np.empty((capacity, store.d_model), dtype=store.dtype)
    fill = 0
    while order:
        while order and fill + (order[0][1] - order[0][0]) <= capacity:
            start, stop = order.popleft()
            store.read_into(buffer[fill: fill + stop - start], start)
            fill += stop - start
        perm = rng.permutation(fill)
        whole = fill - fill % batch_size if order else fill
        for i in range(0, whole, batch_size):
            yield buffer, perm[i: min(i + batch_size, whole)]
        buffer[: fill - whole] = buffer[perm[whole:]]  # the remainder (a copy: the slices overlap)
        fill -= whole


class _BatchSink:
    """Gathers buffer rows into a batch tensor on the target device.

    CPU: a fresh float tensor per batch (callers may keep it). GPU: rows are gathered in the
    store's dtype into pinned host buffers (a ring of three, each reused only after its copy
    finished), copied asynchronously, and cast on the device."""

    RING = 3

    def __init__(self, d_model: int, batch_size: int, device: torch.device, dtype: torch.dtype):
        self.device, self.dtype = device, dtype
        self._ring: list[tuple[torch.Tensor, Any]] = []
        self._next = 0
        self._shape = (batch_size, d_model)

    def __call__(self, buffer: np.ndarray, take: np.ndarray) -> torch.Tensor:
        import torch

        if self.device.type != "cuda":  # torch's float16 -> float32 cast is faster than numpy's
            return torch.from_numpy(np.take(buffer, take, axis=0)).to(self.dtype)
        if not self._ring:
            dtype = _torch_dtype(buffer.dtype)
            self._ring = [(torch.empty(self._shape, dtype=dtype, pin_memory=True), None) for _ in range(self.RING)]
        host, event = self._ring[self._next]
        if event is not None:
            event.synchronize()
        view = host[: len(take)]
        np.take(buffer, take, axis=0, out=view.numpy(), mode="clip")  # "raise" would buffer the output
        batch = view.to(self.device, non_blocking=True)
        done = torch.cuda.Event()
        done.record()
        self._ring[self._next] = (host, done)
        self._next = (self._next + 1) % self.RING
        return batch.to(self.dtype)


def _torch_dtype(dtype: np.dtype) -> torch.dtype:
    import torch

    return {np.dtype("float16"): torch.float16, np.dtype("float32"): torch.float32}[np.dtype(dtype)]


def _open_h5(path: Path, mode: str) -> h5py.File:
    if not path.is_file():
        raise _error(path, None, "file not found; expected an activation store (HDF5) written by `vla-steer activations`")
    try:
        return h5py.File(path, mode, libver=_LIBVER) if mode != "r" else h5py.File(path, "r")
    except OSError as exc:
        raise _error(path, None, f"cannot open as HDF5 ({exc}); expected an activation store") from None


def _read_attrs(h5: h5py.File, path: Path) -> dict[str, Any]:
    """Validated attributes (JSON ones decoded); errors name the missing key."""
    if h5.attrs.get("format") != STORE_FORMAT:
        raise _error(path, "format", f"attribute is {h5.attrs.get('format')!r}; expected {STORE_FORMAT!r}")
    if not isinstance(h5.get(ACTS), h5py.Dataset) or h5[ACTS].ndim != 2:
        raise _error(path, ACTS, "missing or not 2-D; expected an [N, d] dataset")
    missing = [f for f in INDEX_FIELDS if not isinstance(h5.get(f"index/{f}"), h5py.Dataset)]
    if missing:
        raise _error(path, f"index/{missing[0]}", "missing index dataset")
    attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in h5.attrs.items()}
    for key in ("tasks", "provenance"):
        attrs[key] = json.loads(attrs.get(key, "null"))
    n = int(attrs.get("n_rows", 0))
    if n > h5[ACTS].shape[0] or any(h5[f"index/{f}"].shape[0] < n for f in INDEX_FIELDS):
        raise _error(path, "n_rows", f"{n} committed rows but the datasets are shorter; the file is damaged")
    return attrs


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class StoreSpec:
    """What a store holds; a resuming writer requires these to match the file's attributes."""

    d_model: int
    dtype: str = "float16"
    model: str = ""
    layer: int = -1
    hook: str = ""
    positions: str = ""

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ActivationStoreError(f"store dtype {self.dtype!r}: expected one of {', '.join(DTYPES)}")
        if self.d_model < 1:
            raise ActivationStoreError(f"store d_model {self.d_model}: expected a positive width")


class ActivationWriter:
    """Append-only, resumable writer. Use as a context manager; see the module docstring.

    ``overwrite=False`` and an existing file: resume it (its spec must match; rows past the last
    commit are truncated). ``overwrite=True``: start afresh (the old file is replaced only once
    the new, empty store exists)."""

    def __init__(self, path: Path | str, spec: StoreSpec, *, provenance: Mapping[str, Any] | None = None,
                 chunk_rows: int | None = None, overwrite: bool = False):
        self.path, self.spec = Path(path), spec
        if overwrite or not self.path.exists():
            _create_store(self.path, spec, provenance or {}, chunk_rows or default_chunk_rows(spec.d_model, spec.dtype))
        self._h5 = _open_h5(self.path, "r+")
        try:
            self.truncated = self._resume(provenance)
        except BaseException:
            self._h5.close()
            raise
        self._pending: list[tuple[np.ndarray, dict[str, np.ndarray]]] = []
        self._n_pending = 0
        self.chunk_rows = int(self._h5[ACTS].chunks[0])

    def _resume(self, provenance: Mapping[str, Any] | None) -> int:
        attrs = _read_attrs(self._h5, self.path)
        for key in _MATCH_ATTRS:
            want = getattr(self.spec, key)
            if attrs.get(key) != want:
                raise _error(self.path, key, f"store has {attrs.get(key)!r} but this run writes {want!r}; "
                             "pass overwrite (--overwrite) to start a new store")
        old_sources = (attrs["provenance"] or {}).get("sources")
        new_sources = (provenance or {}).get("sources")
        if old_sources is not None and new_sources is not None and old_sources != new_sources:
            raise _error(self.path, "provenance", "the source files changed since this store was started; "
                         "pass overwrite (--overwrite) to start a new store")
        self.n_rows = int(attrs["n_rows"])
        self._tasks: list[str] = list(attrs["tasks"])
        truncated = self._h5[ACTS].shape[0] - self.n_rows
        for ds in self._datasets():
            ds.resize(self.n_rows, axis=0)
        self._done = self._committed_frame_keys()
        return truncated

    def _datasets(self) -> list[h5py.Dataset]:
        return [self._h5[ACTS], *(self._h5[f"index/{f}"] for f in INDEX_FIELDS)]

    def _committed_frame_keys(self) -> np.ndarray:
        """Sorted unique ``episode << 32 | step`` keys of committed rows, read in slices."""
        keys, step = [], INDEX_CHUNK_ROWS * 16
        for s in range(0, self.n_rows, step):
            ep = self._h5["index/episode"][s: s + step].astype(np.int64)
            st = self._h5["index/step"][s: s + step].astype(np.int64)
            keys.append(np.unique((ep << 32) | (st & 0xFFFFFFFF)))
        return np.unique(np.concatenate(keys)) if keys else np.empty(0, np.int64)

    # ---- API ---------------------------------------------------------------------------------
    def __enter__(self) -> ActivationWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def has_frame(self, episode: int, step: int) -> bool:
        """Whether a previous (interrupted) run already committed this frame."""
        key = (int(episode) << 32) | (int(step) & 0xFFFFFFFF)
        i = np.searchsorted(self._done, key)
        return bool(i < len(self._done) and self._done[i] == key)

    def task_id(self, name: str) -> int:
        if name not in self._tasks:
            self._tasks.append(name)
        return self._tasks.index(name)

    @property
    def total_rows(self) -> int:
        return self.n_rows + self._n_pending

    def append(self, acts: np.ndarray | torch.Tensor, **index: np.ndarray | int) -> None:
        """Queue rows ``[n, d]`` with their index arrays (``episode``, ``step``, ``position``,
        ``task``, ``token``; scalars broadcast). Rows that are not finite in the store's dtype
        are rejected (nothing of this call is kept). Commits whole chunks as they fill."""
        block = np.asarray(acts.detach().float().cpu().numpy() if hasattr(acts, "detach") else acts)
        if block.ndim != 2 or block.shape[1] != self.spec.d_model:
            raise _error(self.path, ACTS, f"append got shape {block.shape}; expected [n, {self.spec.d_model}]")
        with np.errstate(over="ignore"):
            block = block.astype(self.spec.dtype)
        cols = self._index_columns(index, len(block))
        bad = _nonfinite_rows(block)
        if len(bad):
            frames = sorted({(int(cols["episode"][i]), int(cols["step"][i])) for i in bad})[:5]
            raise NonFiniteActivationsError(self.path, bad + self.total_rows, "when written",
                                            f" (episode, step) {frames}; in {self.spec.dtype} (overflow counts)")
        self._pending.append((block, cols))
        self._n_pending += len(block)
        if self._n_pending >= self.chunk_rows:
            self.flush()

    def _index_columns(self, index: Mapping[str, Any], n: int) -> dict[str, np.ndarray]:
        unknown = sorted(set(index) - set(INDEX_FIELDS))
        if unknown:
            raise _error(self.path, "index", f"unknown field(s) {unknown}; expected {', '.join(INDEX_FIELDS)}")
        cols = {}
        for field in INDEX_FIELDS:
            col = np.broadcast_to(np.asarray(index.get(field, -1), dtype=np.int32), (n,))
            cols[field] = col
        return cols

    def flush(self) -> None:
        """Commit queued rows: grow, write, then advance ``n_rows`` (the commit) and flush."""
        if not self._pending:
            return
        block = np.concatenate([b for b, _ in self._pending])
        start, stop = self.n_rows, self.n_rows + len(block)
        for ds in self._datasets():
            ds.resize(stop, axis=0)
        self._h5[ACTS][start:stop] = block
        for field in INDEX_FIELDS:
            self._h5[f"index/{field}"][start:stop] = np.concatenate([c[field] for _, c in self._pending])
        self._h5.attrs["tasks"] = json.dumps(self._tasks)
        self._h5.attrs["n_rows"] = stop
        self._h5.flush()
        self.n_rows, self._pending, self._n_pending = stop, [], 0

    def close(self) -> None:
        if self._h5.id.valid:
            try:
                self.flush()
            finally:
                self._h5.close()


def _create_store(path: Path, spec: StoreSpec, provenance: Mapping[str, Any], chunk_rows: int) -> None:
    """An empty store, written to a temp file and renamed into place (never half-created)."""
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w", libver=_LIBVER) as f:
            f.create_dataset(ACTS, shape=(0, spec.d_model), maxshape=(None, spec.d_model),
                             dtype=spec.dtype, chunks=(chunk_rows, spec.d_model))
            for field in INDEX_FIELDS:
                f.create_dataset(f"index/{field}", shape=(0,), maxshape=(None,), dtype=np.int32,
                                 chunks=(INDEX_CHUNK_ROWS,))
            f.attrs.update({
                "format": STORE_FORMAT, "d_model": spec.d_model, "dtype": spec.dtype, "model": spec.model,
                "layer": spec.layer, "hook": spec.hook, "positions": spec.positions, "n_rows": 0,
                "tasks": "[]", "provenance": json.dumps(dict(provenance), default=str), "store_id": uuid.uuid4().hex,
            })


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Frame:
    """One forward pass to capture: where it comes from, and the model's inputs."""

    episode: int
    step: int
    task: str
    instruction: str
    observation: Mapping[str, Any] | None = None


def demo_files(path: Path | str) -> list[Path]:
    """A LIBERO HDF5 file, or the ``*.hdf5`` / ``*.h5`` files of a directory, sorted."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix in (".hdf5", ".h5") and p.is_file())
        if not files:
            raise _error(path, None, "directory holds no .hdf5/.h5 demo files")
        return files
    if not path.is_file():
        raise _error(path, None, "not found; expected a LIBERO-format HDF5 file or a directory of them")
    return [path]


def demo_frames(path: Path | str, stride: int = 1, shard: tuple[int, int] | None = None) -> Iterator[Frame]:
    """Every ``stride``-th step of every demo, with env-named observations (upright images).

    Episode ids count demos in file order (sorted files, then demo order), so they are stable
    across runs and a resumed collection skips exactly what was committed. ``shard=(k, n)`` keeps
    the episodes with id % n == k (their images are never read by the other shards)."""
    from rollouts.datasets import open_demos

    episode = 0
    for file in demo_files(path):
        with open_demos(file) as demos:
            for demo in demos:
                if shard is None or episode % shard[1] == shard[0]:
                    yield from _demo_steps(demo, episode, stride)
                episode += 1


def _demo_steps(demo: Any, episode: int, stride: int) -> Iterator[Frame]:
    agentview = demo.images("agentview_rgb", upright=True)
    eye = demo.images("eye_in_hand_rgb", upright=True) if "eye_in_hand_rgb" in demo.obs_keys else None
    states = demo.robot_states
    task = demo.task or demo.instruction
    for t in range(0, len(demo), stride):
        obs = {"agentview_image": agentview[t], "robot_states": states[t]}
        if eye is not None:
            obs["robot0_eye_in_hand_image"] = eye[t]
        yield Frame(episode, t, task, demo.instruction, obs)


def text_frames(path: Path | str, shard: tuple[int, int] | None = None) -> Iterator[Frame]:
    """One frame per non-empty line of a text corpus (episode = line number, step 0)."""
    path = Path(path)
    if not path.is_file():
        raise _error(path, None, "text corpus not found; expected a UTF-8 file with one sequence per line")
    with open(path, encoding="utf-8") as f:
        for line_no, line in enumerate(f):
            text = line.strip()
            if text and (shard is None or line_no % shard[1] == shard[0]):
                yield Frame(line_no, 0, "text", text, None)


# --------------------------------------------------------------------------------------------
# Capture
# --------------------------------------------------------------------------------------------
@contextmanager
def block_output_hook(adapter: VLAAdapter, layer: int,
                      edit: Callable[[torch.Tensor], torch.Tensor | None]) -> Iterator[None]:
    """Call ``edit(hidden)`` on the residual stream after block ``layer`` ([B, T, d]); a tensor
    it returns replaces that output. Removed on exit, even when the body raises.

    A bare forward hook, with none of ``interp.hooks``' pass tracking or position resolution: its
    users edit one full-length pass (collection's batched forward; action fidelity's prefill,
    which ``edit`` recognises by its length), where that machinery is not needed."""
    def hook(module: Any, args: Any, output: Any) -> Any:
        hidden = output[0] if isinstance(output, tuple) else output
        new = edit(hidden)
        if new is None:
            return None
        return (new, *output[1:]) if isinstance(output, tuple) else new

    handle = adapter.block(layer).register_forward_hook(hook)
    try:
        yield
    finally:
        handle.remove()


class _Captured(Exception):
    """Raised from the hook once the block output is held: later layers need not run."""


def block_residuals(adapter: VLAAdapter, inputs: ModelInputs, layer: int) -> torch.Tensor:
    """The residual stream after block ``layer`` for ``inputs``: ``[B, T, d_model]``."""
    import torch

    held: list[torch.Tensor] = []

    def grab(hidden: torch.Tensor) -> None:
        held.append(hidden.detach())
        raise _Captured

    with torch.no_grad(), block_output_hook(adapter, layer, grab):
        try:
            adapter.forward(inputs)
        except _Captured:
            pass
    if not held:
        raise ActivationStoreError(f"block {layer} of {adapter.name} did not run during forward()")
    return held[0]


def select_positions(inputs: ModelInputs, positions: str) -> torch.Tensor:
    """Indices of ``positions``: ``all``, ``last``, or comma-separated kinds (``instruction``,
    ``image``, ``state``, ``action``) that the input has."""
    import torch

    T = inputs.seq_len
    if positions == "all":
        return torch.arange(T)
    if positions == "last":
        return torch.tensor([T - 1])
    mask = torch.zeros(T, dtype=torch.bool)
    for kind in positions.split(","):
        mask |= inputs.mask(kind.strip())
    return torch.nonzero(mask, as_tuple=False).flatten()


def _check_positions(positions: str) -> None:
    from interp.adapters.base import POSITION_KINDS

    if positions in ("all", "last"):
        return
    if not positions or any(kind.strip() not in POSITION_KINDS for kind in positions.split(",")):
        raise ActivationStoreError(f"positions {positions!r}: expected 'all', 'last' or comma-separated kinds "
                                   f"from {', '.join(POSITION_KINDS)}")


def _stack(batch: Sequence[ModelInputs]) -> ModelInputs:
    """Inputs of equal layout (same masks) as one batched forward pass."""
    import torch

    from interp.adapters.base import ModelInputs as MI

    first = batch[0]
    return MI(torch.cat([b.inputs_embeds for b in batch]), torch.cat([b.attention_mask for b in batch]),
              torch.cat([b.input_ids for b in batch]), first.masks)


def _layout_key(inputs: ModelInputs) -> tuple:
    return (inputs.seq_len, *sorted((k, m.numpy().tobytes()) for k, m in inputs.masks.items()))


@dataclass
class CollectResult:
    path: Path
    rows: int
    new_rows: int
    frames: int
    skipped_frames: int


def collect_activations(
    adapter: VLAAdapter,
    frames: Iterable[Frame],
    layer: int,
    positions: str,
    out: Path | str,
    *,
    batch_size: int = 8,
    dtype: str = "float16",
    model_name: str = "",
    provenance: Mapping[str, Any] | None = None,
    chunk_rows: int | None = None,
    overwrite: bool = False,
    progress: Callable[[int], object] | None = None,
    tasks: Sequence[str] = (),
) -> CollectResult:
    """Run ``adapter`` over ``frames`` and append the residuals after block ``layer`` at
    ``positions`` to the store ``out`` (created, or resumed: committed frames are skipped).

    Frames are batched ``batch_size`` at a time among those with the same position layout;
    ``progress(n_frames)`` is called after each batch. Interrupted runs keep every committed
    frame; rerunning the same call finishes the store without duplicates."""
    _check_positions(positions)
    group = adapter.group()
    spec = StoreSpec(adapter.d_model, dtype, model_name, int(layer),
                     f"{group.layers_path}.{layer}.output", positions)
    adapter.block(layer)  # fail on a bad layer before any file is touched
    done = skipped = 0
    with ActivationWriter(out, spec, provenance=provenance, chunk_rows=chunk_rows, overwrite=overwrite) as writer:
        for name in tasks:                  # fixed task ids, shared by every shard of a collection
            writer.task_id(name)
        start_rows = writer.n_rows
        pending: dict[tuple, list[tuple[Frame, ModelInputs]]] = {}
        for frame in frames:
            if writer.has_frame(frame.episode, frame.step):
                skipped += 1
                continue
            inputs = adapter.build_inputs(frame.instruction, frame.observation)
            group_frames = pending.setdefault(_layout_key(inputs), [])
            group_frames.append((frame, inputs))
            if len(group_frames) >= batch_size:
                done += _capture_batch(adapter, writer, pending.pop(_layout_key(inputs)), layer, positions)
                if progress:
                    progress(done + skipped)
        for group_frames in pending.values():
            done += _capture_batch(adapter, writer, group_frames, layer, positions)
        if progress:
            progress(done + skipped)
        writer.flush()
        return CollectResult(Path(out), writer.n_rows, writer.n_rows - start_rows, done, skipped)


def _capture_batch(adapter: VLAAdapter, writer: ActivationWriter, batch: list[tuple[Frame, ModelInputs]],
                   layer: int, positions: str) -> int:
    """One batched forward; append every frame's rows in one call (so they commit together)."""
    import torch

    inputs = _stack([i for _, i in batch])
    idx = select_positions(batch[0][1], positions)
    hidden = block_residuals(adapter, inputs, layer)[:, idx]          # [B, P, d]
    n_pos = len(idx)
    frames = [f for f, _ in batch]
    writer.append(
        hidden.reshape(-1, hidden.shape[-1]),
        episode=np.repeat([f.episode for f in frames], n_pos),
        step=np.repeat([f.step for f in frames], n_pos),
        position=np.tile(idx.numpy(), len(frames)),
        task=np.repeat([writer.task_id(f.task) for f in frames], n_pos),
        token=inputs.input_ids[:, idx].reshape(-1).to(torch.int32).numpy(),
    )
    return len(frames)


def collection_provenance(sources: Sequence[Path], **config: Any) -> dict[str, Any]:
    """Provenance of a store: toolkit version, source content hashes, the collection config."""
    from steering.files import provenance

    return provenance(list(sources), config=config)



# --------------------------------------------------------------------------------------------
# Sharded collection: episodes split across workers, shard stores merged without a copy
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ShardJob:
    """What every worker of a sharded collection needs; only the shard index differs."""

    model: str
    layer: int
    positions: str
    out: str
    n_shards: int
    demos: str | None = None
    text: str | None = None
    stride: int = 1
    batch_size: int = 8
    dtype: str = "float16"
    tasks: tuple[str, ...] = ()
    provenance_json: str = "{}"

    def shard_path(self, k: int) -> Path:
        out = Path(self.out)
        return out.with_name(f"{out.stem}.shards") / f"shard-{k:03d}-of-{self.n_shards:03d}.h5"


def source_tasks(sources: Sequence[Path], text: bool = False) -> list[str]:
    """The task names of a collection, in a fixed order, so every shard numbers them alike."""
    if text:
        return ["text"]
    from rollouts.datasets import open_demos

    names: set[str] = set()
    for path in sources:
        with open_demos(path) as demos:
            names.update(demo.task or demo.instruction for demo in demos)
    return sorted(names)


_SHARD_WORKER: dict[str, Any] = {}


def _init_shard_worker(job: ShardJob) -> None:
    from interp.adapters.inspect import load_adapter

    _SHARD_WORKER.update(job=job, adapter=load_adapter(Path(job.model)))


def _collect_shard(k: int) -> tuple[int, CollectResult]:
    job, adapter = _SHARD_WORKER["job"], _SHARD_WORKER["adapter"]
    frames = (demo_frames(job.demos, job.stride, shard=(k, job.n_shards)) if job.demos is not None
              else text_frames(job.text, shard=(k, job.n_shards)))
    result = collect_activations(adapter, frames, job.layer, job.positions, job.shard_path(k),
                                 batch_size=job.batch_size, dtype=job.dtype, model_name=job.model,
                                 provenance={**json.loads(job.provenance_json), "shard": [k, job.n_shards]},
                                 tasks=job.tasks)
    return k, result


def collect_sharded(job: ShardJob, executor: str = "local", workers: int = 2, address: str | None = None,
                    progress: Callable[[int], object] | None = None) -> Path:
    """Collect ``job.n_shards`` shard stores in parallel (each resumable), then merge them.

    A shard is a whole set of episodes (id % n_shards), so a worker that dies loses only its
    uncommitted frames, and a rerun skips every committed one."""
    from steering.executors import make_executor

    paths = {}
    for k, _ in make_executor(executor, workers, address).map_unordered(
            _init_shard_worker, (job,), _collect_shard, range(job.n_shards)):
        paths[k] = job.shard_path(k)
        if progress:
            progress(len(paths))
    return merge_shards([paths[k] for k in sorted(paths)], Path(job.out))


def merge_shards(shards: Sequence[Path], out: Path) -> Path:
    """One store that reads as the concatenation of ``shards``, through HDF5 virtual datasets:
    no row is copied (the shards stay where they are and must be kept beside it)."""
    stores = [ActivationStore(p) for p in shards]
    try:
        first = stores[0]
        for store in stores[1:]:
            for key in ("d_model", "dtype", "model", "layer", "hook", "positions"):
                if store.attrs[key] != first.attrs[key]:
                    raise _error(store.path, key, f"shard has {store.attrs[key]!r} but {first.path} has "
                                 f"{first.attrs[key]!r}; shards of one store must agree")
            if store.tasks[:len(first.tasks)] != first.tasks[:len(store.tasks)]:
                raise _error(store.path, "tasks", "task ids differ between shards; collect with a fixed task list")
        tasks = max((s.tasks for s in stores), key=len)
        total = sum(s.n_rows for s in stores)
        with atomic_path(out) as tmp:
            with h5py.File(tmp, "w", libver=_LIBVER) as f:
                _virtual(f, ACTS, stores, (first.d_model,), first.dtype, out)
                for field in INDEX_FIELDS:
                    _virtual(f, f"index/{field}", stores, (), np.int32, out, f"index/{field}")
                f.attrs.update({k: v for k, v in first._h5.attrs.items()})
                f.attrs.update({"n_rows": total, "tasks": json.dumps(tasks), "store_id": uuid.uuid4().hex,
                                "chunk_rows": first.chunk_rows,
                                "provenance": json.dumps({"merged_from": [s.fingerprint() for s in stores]},
                                                         default=str)})
        return out
    finally:
        for store in stores:
            store.close()


def _virtual(f: h5py.File, name: str, stores: Sequence[ActivationStore], tail: tuple[int, ...], dtype: Any,
             out: Path, source_name: str = ACTS) -> None:
    total = sum(s.n_rows for s in stores)
    layout = h5py.VirtualLayout(shape=(total, *tail), dtype=dtype)
    start = 0
    for store in stores:
        n = store.n_rows
        if n:
            # Relative paths keep the merged file valid when the folder moves with its shards.
            rel = os.path.relpath(store.path, out.parent)
            source = h5py.VirtualSource(rel, source_name, shape=(store._h5[source_name].shape[0], *tail))
            layout[start:start + n] = source[:n]
        start += n
    f.create_virtual_dataset(name, layout)
