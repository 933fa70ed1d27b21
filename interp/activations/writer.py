"""Writing stores: :class:`StoreSpec`, the append-only, resumable :class:`ActivationWriter`, and
store creation (see :mod:`interp.activations.store` for the file layout and commit rule)."""

from __future__ import annotations

import json
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from interp.activations.store import (
    _LIBVER,
    ACTS,
    DTYPES,
    INDEX_CHUNK_ROWS,
    INDEX_FIELDS,
    SOURCE_FIELDS,
    STORE_FORMAT,
    ActivationStoreError,
    NonFiniteActivationsError,
    _error,
    _nonfinite_rows,
    _open_h5,
    _read_attrs,
    default_chunk_rows,
    recorded_weights,
)
from rollouts.datasets import source_format
from vla_steer.files import atomic_path

if TYPE_CHECKING:
    import torch

#: Metadata attributes a resuming writer requires to match.
_MATCH_ATTRS: tuple[str, ...] = ("d_model", "dtype", "model", "layer", "hook", "positions")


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

    def __init__(
        self,
        path: Path | str,
        spec: StoreSpec,
        *,
        provenance: Mapping[str, Any] | None = None,
        chunk_rows: int | None = None,
        overwrite: bool = False,
    ):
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
                raise _error(
                    self.path,
                    key,
                    f"store has {attrs.get(key)!r} but this run writes {want!r}; "
                    "pass overwrite (--overwrite) to start a new store",
                )
        old_sources = (attrs["provenance"] or {}).get("sources")
        new_sources = (provenance or {}).get("sources")
        if old_sources is not None and new_sources is not None and old_sources != new_sources:
            raise _error(
                self.path,
                "provenance",
                "the source files changed since this store was started; "
                "pass overwrite (--overwrite) to start a new store",
            )
        old_weights, new_weights = recorded_weights(attrs["provenance"]), recorded_weights(provenance)
        if old_weights is not None and new_weights is not None and old_weights != new_weights:
            raise _error(
                self.path,
                "provenance",
                f"its rows came from model weights {old_weights[:12]}..., this run's model has "
                f"{new_weights[:12]}...; pass overwrite (--overwrite) to start a new store",
            )
        self.n_rows = int(attrs["n_rows"])
        self._tasks: list[str] = list(attrs["tasks"])
        self._sources: list[dict[str, str]] = list(attrs.get("sources") or [])
        self._add_source_columns()
        truncated = self._h5[ACTS].shape[0] - self.n_rows
        for ds in self._datasets():
            ds.resize(self.n_rows, axis=0)
        self._done = self._committed_frame_keys()
        return truncated

    def _add_source_columns(self) -> None:
        """A store from before the source columns gets them on resume, -1 for the rows it holds."""
        for field in SOURCE_FIELDS:
            if f"index/{field}" not in self._h5:
                _index_dataset(self._h5, field, self._h5[ACTS].shape[0], fill=-1)

    def _datasets(self) -> list[h5py.Dataset]:
        return [self._h5[ACTS], *(self._h5[f"index/{f}"] for f in INDEX_FIELDS + SOURCE_FIELDS)]

    def _committed_frame_keys(self) -> np.ndarray:
        """Sorted unique ``episode << 32 | step`` keys of committed rows, read in slices."""
        keys, step = [], INDEX_CHUNK_ROWS * 16
        for s in range(0, self.n_rows, step):
            ep = self._h5["index/episode"][s : s + step].astype(np.int64)
            st = self._h5["index/step"][s : s + step].astype(np.int64)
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

    def source_id(self, path: str) -> int:
        """The id of a demonstration source (file, or v3 source as given); -1 for none (text)."""
        if not path:
            return -1
        paths = [s["path"] for s in self._sources]
        if path not in paths:
            self._sources.append({"path": path, "format": source_format(path)})
            paths.append(path)
        return paths.index(path)

    @property
    def total_rows(self) -> int:
        return self.n_rows + self._n_pending

    def append(self, acts: np.ndarray | torch.Tensor, **index: np.ndarray | int) -> None:
        """Queue rows ``[n, d]`` with their index arrays (``episode``, ``step``, ``position``,
        ``task``, ``token``, ``source``, ``source_episode``; scalars broadcast; -1 where not
        given). Rows that are not finite in the store's dtype are rejected (nothing of this call
        is kept). Commits whole chunks as they fill."""
        block = np.asarray(acts.detach().float().cpu().numpy() if hasattr(acts, "detach") else acts)
        if block.ndim != 2 or block.shape[1] != self.spec.d_model:
            raise _error(self.path, ACTS, f"append got shape {block.shape}; expected [n, {self.spec.d_model}]")
        with np.errstate(over="ignore"):
            block = block.astype(self.spec.dtype)
        cols = self._index_columns(index, len(block))
        bad = _nonfinite_rows(block)
        if len(bad):
            frames = sorted({(int(cols["episode"][i]), int(cols["step"][i])) for i in bad})[:5]
            raise NonFiniteActivationsError(
                self.path,
                bad + self.total_rows,
                "when written",
                f" (episode, step) {frames}; in {self.spec.dtype} (overflow counts)",
            )
        self._pending.append((block, cols))
        self._n_pending += len(block)
        if self._n_pending >= self.chunk_rows:
            self.flush()

    def _index_columns(self, index: Mapping[str, Any], n: int) -> dict[str, np.ndarray]:
        fields = INDEX_FIELDS + SOURCE_FIELDS
        unknown = sorted(set(index) - set(fields))
        if unknown:
            raise _error(self.path, "index", f"unknown field(s) {unknown}; expected {', '.join(fields)}")
        cols = {}
        for field in fields:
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
        for field in INDEX_FIELDS + SOURCE_FIELDS:
            self._h5[f"index/{field}"][start:stop] = np.concatenate([c[field] for _, c in self._pending])
        self._h5.attrs["tasks"] = json.dumps(self._tasks)
        self._h5.attrs["sources"] = json.dumps(self._sources)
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
            f.create_dataset(
                ACTS,
                shape=(0, spec.d_model),
                maxshape=(None, spec.d_model),
                dtype=spec.dtype,
                chunks=(chunk_rows, spec.d_model),
            )
            for field in INDEX_FIELDS + SOURCE_FIELDS:
                _index_dataset(f, field, 0)
            f.attrs.update(
                {
                    "format": STORE_FORMAT,
                    "d_model": spec.d_model,
                    "dtype": spec.dtype,
                    "model": spec.model,
                    "layer": spec.layer,
                    "hook": spec.hook,
                    "positions": spec.positions,
                    "n_rows": 0,
                    "tasks": "[]",
                    "sources": "[]",
                    "provenance": json.dumps(dict(provenance), default=str),
                    "store_id": uuid.uuid4().hex,
                }
            )


def _index_dataset(f: h5py.File, field: str, rows: int, fill: int = 0) -> None:
    f.create_dataset(
        f"index/{field}",
        shape=(rows,),
        maxshape=(None,),
        dtype=np.int32,
        chunks=(INDEX_CHUNK_ROWS,),
        fillvalue=fill,
    )
