"""The activation store on disk, out of core: :class:`ActivationStore` (reading), its errors,
the batching helpers behind :meth:`ActivationStore.iter_batches`, and HDF5 open / attribute checks.

File layout (one HDF5 file, chunked, uncompressed so reads run at disk speed)::

    activations           [N, d] float16 or float32, chunks of ``chunk_rows`` rows
    index/episode         [N] int32   episode id (demo order over sorted files; line for text)
    index/step            [N] int32   step within the episode (0 for text)
    index/position        [N] int32   token position within the forward pass
    index/task            [N] int32   index into the ``tasks`` attribute
    index/token           [N] int32   token id at that position, -1 where none (image, state)
    index/source          [N] int32   index into the ``sources`` attribute, -1 where none (text)
    index/source_episode  [N] int32   the episode in its source: v3 episode_index, or N of the
                                      HDF5 demo key demo_N (its frame is index/step: v3
                                      frame_index, HDF5 step)
    attrs                 format, d_model, dtype, model, layer, hook, positions, n_rows,
                          tasks (JSON list), sources (JSON list of {path, format}),
                          provenance (JSON), store_id

Stores written before the source columns existed load as before; :meth:`ActivationStore.frame_ref`
says None for their rows.

Rows ``[0, n_rows)`` are committed: the writer grows the datasets, writes, then sets the
``n_rows`` attribute and flushes. Anything past ``n_rows`` is the remains of an interrupted write;
readers ignore it and a reopening writer truncates it. Commits happen only between ``append``
calls, so a frame's rows are committed together and resuming by ``(episode, step)`` never
duplicates or splits a frame.

Reading never loads the whole file: :meth:`ActivationStore.iter_batches` streams chunk-aligned
blocks in a seeded random order into a fixed-size mixing buffer and emits its rows in a random
order, so memory stays at ``buffer_rows`` rows whatever ``N`` is (10 M x 2048 fp16 = 41 GB).
"""

from __future__ import annotations

import hashlib
import json
from collections import deque
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from rollouts.datasets import frame_ref
from vla_steer.errors import VlaSteerError

if TYPE_CHECKING:
    import torch

STORE_FORMAT = "vla-steer-activations/1"
ACTS = "activations"
INDEX_FIELDS: tuple[str, ...] = ("episode", "step", "position", "task", "token")
#: Where each row's frame came from (optional: absent from older stores).
SOURCE_FIELDS: tuple[str, ...] = ("source", "source_episode")
DTYPES: tuple[str, ...] = ("float16", "float32")
#: One HDF5 chunk is about this many bytes; reads are whole chunks, so this sets the I/O grain.
CHUNK_BYTES = 1 << 20
#: Index arrays use big chunks of their own: they are tiny per row.
INDEX_CHUNK_ROWS = 1 << 16
_LIBVER = ("v108", "v110")  # superblock v2: no "open for writing" flag survives a crash


class ActivationStoreError(VlaSteerError):
    """A store that is missing, malformed, empty, or incompatible with what is asked of it."""


class NonFiniteActivationsError(ActivationStoreError):
    """NaN or Inf activations; ``rows`` holds the (global) row numbers."""

    def __init__(self, path: Path | str, rows: np.ndarray, when: str, detail: str = ""):
        self.rows = np.asarray(rows, dtype=np.int64)
        shown = ", ".join(str(r) for r in self.rows[:10]) + (" ..." if len(self.rows) > 10 else "")
        super().__init__(
            f"{path}: {len(self.rows)} row(s) with NaN/Inf activations {when} "
            f"(rows {shown}){detail}; expected finite values"
        )


def _error(path: Path | str, key: str | None, expected: str) -> ActivationStoreError:
    where = f"{path}" + (f" [{key}]" if key else "")
    return ActivationStoreError(f"{where}: {expected}")


def default_chunk_rows(d_model: int, dtype: str) -> int:
    """Rows per ~1 MiB chunk, a power of two (so read blocks align to whole chunks)."""
    rows = max(1, CHUNK_BYTES // (d_model * np.dtype(dtype).itemsize))
    return 1 << (rows.bit_length() - 1)


#: IEEE layouts: |bits| (sign cleared) >= the all-ones exponent exactly for NaN and Inf.
_IEEE_BITS = {
    np.dtype(np.float16): (np.uint16, 0x7FFF, 0x7C00),
    np.dtype(np.float32): (np.uint32, 0x7FFFFFFF, 0x7F800000),
}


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
def recorded_weights(provenance: Mapping[str, Any] | None) -> str | None:
    """The weights digest of the model a store's rows came from, as its provenance records it
    (``config.weights_sha256``, written at collection); None for a store that records none."""
    return ((provenance or {}).get("config") or {}).get("weights_sha256")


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
        chunks = self._acts.chunks  # None for a merged (virtual) store: use its shards' grain
        return (
            int(chunks[0])
            if chunks
            else int(self.attrs.get("chunk_rows", default_chunk_rows(self.d_model, str(self.dtype))))
        )

    @property
    def tasks(self) -> list[str]:
        return list(self.attrs["tasks"])

    @property
    def weights_sha256(self) -> str | None:
        """The weights digest of the model the rows came from (:func:`recorded_weights`)."""
        return recorded_weights(self.attrs.get("provenance"))

    @property
    def sources(self) -> list[dict[str, str]]:
        """The demonstration sources rows point into (``{"path", "format"}``); [] for older stores."""
        return list(self.attrs.get("sources") or [])

    @property
    def has_frame_refs(self) -> bool:
        return all(isinstance(self._h5.get(f"index/{f}"), h5py.Dataset) for f in SOURCE_FIELDS)

    def frame_ref(self, row: int) -> dict[str, Any] | None:
        """The source frame of ``row``: ``{source, format, episode_index, frame_index}`` for a
        LeRobotDataset v3, ``{source, format, demo, step}`` for LIBERO HDF5; None where the store
        has no source columns or the row none (text)."""
        if not self.has_frame_refs or not 0 <= row < self.n_rows:
            return None
        source = int(self._h5["index/source"][row])
        if source < 0 or source >= len(self.sources):
            return None
        episode, step = int(self._h5["index/source_episode"][row]), int(self._h5["index/step"][row])
        where = self.sources[source]
        return frame_ref(where["path"], where["format"], episode, step)

    def require_rows(self) -> None:
        """Raise unless the store holds at least one committed row."""
        if self.n_rows == 0:
            raise _error(self.path, ACTS, "the store is empty (0 committed rows); collect activations first")

    def require_width(self, d_in: int, what: str) -> None:
        if self.d_model != d_in:
            raise _error(self.path, "d_model", f"rows are {self.d_model} wide but {what} expects d_in={d_in}")

    def index(self, field: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """One index array (``episode``, ``step``, ``position``, ``task``, ``token``, and where the
        store has them ``source``, ``source_episode``), committed rows."""
        fields = INDEX_FIELDS + (SOURCE_FIELDS if self.has_frame_refs else ())
        if field not in fields:
            raise _error(self.path, f"index/{field}", f"no such index; expected one of {', '.join(fields)}")
        stop = self.n_rows if stop is None else min(stop, self.n_rows)
        return self._h5["index"][field][start:stop]

    def fingerprint(self) -> dict[str, Any]:
        """Provenance for artifacts made from this store: identity, shape and a content sample.

        Hashing 41 GB per use is impractical, so the hash covers the first and last chunks."""
        digest = hashlib.sha256()
        n, step = self.n_rows, self.chunk_rows
        for start in sorted({0, max(0, n - step)}):
            digest.update(self.read(start, min(n, start + step), check=False).tobytes())
        return {
            "path": str(self.path),
            "store_id": self.attrs["store_id"],
            "n_rows": n,
            "d_model": self.d_model,
            "dtype": str(self.dtype),
            "model": self.attrs["model"],
            "layer": self.attrs["layer"],
            "hook": self.attrs["hook"],
            "positions": self.attrs["positions"],
            "sample_sha256": digest.hexdigest(),
        }

    # ---- sequential access ------------------------------------------------------------------
    def read(self, start: int, stop: int, check: bool = True) -> np.ndarray:
        """Rows ``[start, stop)`` as stored; NaN/Inf raise with their row numbers when ``check``."""
        start, stop = max(0, start), min(stop, self.n_rows)
        return self.read_into(np.empty((max(0, stop - start), self.d_model), dtype=self.dtype), start, check)

    def read_into(self, out: np.ndarray, start: int, check: bool = True) -> np.ndarray:
        """Fill ``out`` (C-contiguous, the store's dtype) with the rows from ``start`` on."""
        if len(out):
            self._acts.read_direct(out, np.s_[start : start + len(out)])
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

    def iter_chunks(
        self, read_rows: int | None = None, row_range: tuple[int, int] | None = None, max_rows: int | None = None
    ) -> Iterator[tuple[int, np.ndarray]]:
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
        """Endless full batches, epoch after epoch (each reshuffled): a data provider for trainers.

        Checked before the first batch: a store with fewer rows than one batch would never yield."""
        self.require_rows()
        start, stop = kwargs.get("row_range") or (0, self.n_rows)
        if stop - start < batch_size:
            raise _error(
                self.path,
                ACTS,
                f"{stop - start} rows, fewer than one batch of {batch_size}; "
                "expected at least a batch (collect more rows, or lower the batch size)",
            )
        return self._endless_batches(batch_size, seed, start_epoch, kwargs)

    def _endless_batches(
        self, batch_size: int, seed: int, epoch: int, options: dict[str, Any]
    ) -> Iterator[torch.Tensor]:
        while True:
            yield from self.iter_batches(batch_size, seed=seed, epoch=epoch, drop_last=True, **options)
            epoch += 1


def _sequential_batches(
    store: ActivationStore, blocks: list[tuple[int, int]], batch_size: int
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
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


def _mixed_batches(
    store: ActivationStore, blocks: list[tuple[int, int]], capacity: int, batch_size: int, rng: np.random.Generator
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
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
            store.read_into(buffer[fill : fill + stop - start], start)
            fill += stop - start
        perm = rng.permutation(fill)
        whole = fill - fill % batch_size if order else fill
        for i in range(0, whole, batch_size):
            yield buffer, perm[i : min(i + batch_size, whole)]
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
        raise _error(
            path, None, "file not found; expected an activation store (HDF5) written by `vla-steer activations`"
        )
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
    for key in ("tasks", "provenance", "sources"):
        try:
            attrs[key] = json.loads(attrs.get(key, "null"))
        except (TypeError, ValueError):
            raise _error(path, key, f"attribute is {attrs.get(key)!r:.60}; expected JSON text") from None
    _check_numbers(attrs, h5[ACTS].shape[1], path)
    n = attrs["n_rows"]
    if n > h5[ACTS].shape[0] or any(h5[f"index/{f}"].shape[0] < n for f in INDEX_FIELDS):
        raise _error(path, "n_rows", f"{n} committed rows but the datasets are shorter; the file is damaged")
    return attrs


def _check_numbers(attrs: dict[str, Any], width: int, path: Path) -> None:
    """The attributes a reader computes with: whole numbers in range, a known dtype, the rows' width."""
    for key, low in (("n_rows", 0), ("d_model", 1), ("layer", -1)):  # layer -1: a store of no one layer
        value = attrs.get(key, 0 if key == "n_rows" else None)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise _error(path, key, f"attribute is {value!r}; expected a whole number >= {low}")
    attrs.setdefault("n_rows", 0)
    if attrs.get("dtype") not in ("float16", "float32"):
        raise _error(path, "dtype", f"attribute is {attrs.get('dtype')!r}; expected 'float16' or 'float32'")
    if width != attrs["d_model"]:
        raise _error(path, "d_model", f"attribute is {attrs['d_model']} but the rows are {width} wide")
