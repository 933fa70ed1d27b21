"""Sharded collection: episodes split across workers (:class:`ShardJob`, :func:`collect_sharded`),
shard stores merged without a copy (:func:`merge_shards`) or into one store (:func:`consolidate_shards`)."""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from interp.activations.collection import collect_activations
from interp.activations.frames import demo_frames, text_frames
from interp.activations.store import (
    _LIBVER,
    ACTS,
    INDEX_FIELDS,
    SOURCE_FIELDS,
    ActivationStore,
    _error,
)
from interp.activations.writer import ActivationWriter, StoreSpec
from interp.adapters.inspect import load_adapter
from rollouts.datasets import open_demos
from vla_steer.errors import VlaSteerError
from vla_steer.executors import make_executor
from vla_steer.files import atomic_path

if TYPE_CHECKING:
    from interp.activations.collection import CollectResult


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
    trust_remote_code: bool = False  # --trust-remote-code: each worker builds the model with its code
    sources: tuple[str, ...] = ()  # the demonstration sources, in order (their ids in every shard)
    expert: str | None = None  # another layer group than the model's first (pi0.5's action expert)

    def shard_path(self, k: int) -> Path:
        out = Path(self.out)
        return out.with_name(f"{out.stem}.shards") / f"shard-{k:03d}-of-{self.n_shards:03d}.h5"


def source_tasks(sources: Sequence[Path], text: bool = False) -> list[str]:
    """The task names of a collection, in a fixed order, so every shard numbers them alike."""
    if text:
        return ["text"]
    names: set[str] = set()
    for path in sources:
        with open_demos(path) as demos:
            names.update(demo.task or demo.instruction for demo in demos)
    return sorted(names)


_SHARD_WORKER: dict[str, Any] = {}


def _init_shard_worker(job: ShardJob) -> None:
    _SHARD_WORKER.update(job=job, adapter=load_adapter(Path(job.model), job.trust_remote_code))


def _collect_shard(k: int) -> tuple[int, CollectResult]:
    job, adapter = _SHARD_WORKER["job"], _SHARD_WORKER["adapter"]
    frames = (
        demo_frames(job.demos, job.stride, shard=(k, job.n_shards))
        if job.demos is not None
        else text_frames(job.text, shard=(k, job.n_shards))
    )
    result = collect_activations(
        adapter,
        frames,
        job.layer,
        job.positions,
        job.shard_path(k),
        batch_size=job.batch_size,
        dtype=job.dtype,
        model_name=job.model,
        provenance={**json.loads(job.provenance_json), "shard": [k, job.n_shards]},
        tasks=job.tasks,
        sources=job.sources,
        expert=job.expert,
    )
    return k, result


def collect_sharded(
    job: ShardJob,
    executor: str = "local",
    workers: int = 2,
    address: str | None = None,
    progress: Callable[[int], object] | None = None,
    keep_shards: bool = True,
) -> Path:
    """Collect ``job.n_shards`` shard stores in parallel (each resumable), then merge them.

    A shard is a whole set of episodes (id % n_shards), so a worker that dies loses only its
    uncommitted frames, and a rerun skips every committed one. ``keep_shards``: the store is a
    virtual view of the shard stores (no row copied; they must stay beside it). Otherwise the rows
    are copied into one self-contained store and the shard folder is deleted once that store is
    complete; a rerun of the same collection then finds it done."""
    shard_dir = job.shard_path(0).parent
    if not keep_shards and not shard_dir.exists() and _consolidated_from(Path(job.out), job):
        return Path(job.out)
    paths = {}
    for k, _ in make_executor(executor, workers, address).map_unordered(
        _init_shard_worker, (job,), _collect_shard, range(job.n_shards)
    ):
        paths[k] = job.shard_path(k)
        if progress:
            progress(len(paths))
    shards = [paths[k] for k in sorted(paths)]
    if keep_shards:
        return merge_shards(shards, Path(job.out))
    record = {**json.loads(job.provenance_json), "shards": job.n_shards}
    consolidate_shards(shards, Path(job.out), record)
    for shard in shards:
        shard.unlink(missing_ok=True)
    if shard_dir.is_dir() and not any(shard_dir.iterdir()):
        shard_dir.rmdir()
    return Path(job.out)


def _consolidated_from(out: Path, job: ShardJob) -> bool:
    """Whether ``out`` is the complete, consolidated store of this very collection."""
    if not out.is_file():
        return False
    try:
        with ActivationStore(out) as store:
            record = store.attrs.get("provenance") or {}
    except VlaSteerError:
        return False
    wanted = json.loads(job.provenance_json)
    return (
        record.get("shards") == job.n_shards
        and record.get("complete") is True
        and all(record.get(k) == wanted.get(k) for k in ("sources", "config"))
    )


def consolidate_shards(shards: Sequence[Path], out: Path, provenance: Mapping[str, Any] | None = None) -> Path:
    """One self-contained store holding every shard's rows in order (copied chunk by chunk, written
    atomically), so the shards can be deleted. The shards must agree as for :func:`merge_shards`."""
    out = Path(out)
    view = out.with_name(f".{out.stem}.view-{os.getpid()}.h5")
    try:
        merge_shards(shards, view)
        with ActivationStore(view) as source, atomic_path(out) as tmp:
            spec = StoreSpec(
                source.d_model,
                str(source.dtype),
                str(source.attrs["model"]),
                int(source.attrs["layer"]),
                str(source.attrs["hook"]),
                str(source.attrs["positions"]),
            )
            record = {
                **dict(provenance or {}),
                "merged_from": source.attrs["provenance"]["merged_from"],
                "complete": True,
            }
            with ActivationWriter(tmp, spec, provenance=record, chunk_rows=source.chunk_rows, overwrite=True) as writer:
                for name in source.tasks:
                    writer.task_id(name)
                for where in source.sources:
                    writer.source_id(where["path"])
                fields = INDEX_FIELDS + (SOURCE_FIELDS if source.has_frame_refs else ())
                step = source.chunk_rows
                for start in range(0, source.n_rows, step):
                    stop = min(source.n_rows, start + step)
                    writer.append(
                        source.read(start, stop, check=False),
                        **{field: source.index(field, start, stop) for field in fields},
                    )
    finally:
        view.unlink(missing_ok=True)
    return out


def merge_shards(shards: Sequence[Path], out: Path) -> Path:
    """One store that reads as the concatenation of ``shards``, through HDF5 virtual datasets:
    no row is copied (the shards stay where they are and must be kept beside it)."""
    stores = [ActivationStore(p) for p in shards]
    try:
        first = stores[0]
        for store in stores[1:]:
            for key in ("d_model", "dtype", "model", "layer", "hook", "positions"):
                if store.attrs[key] != first.attrs[key]:
                    raise _error(
                        store.path,
                        key,
                        f"shard has {store.attrs[key]!r} but {first.path} has "
                        f"{first.attrs[key]!r}; shards of one store must agree",
                    )
            if store.tasks[: len(first.tasks)] != first.tasks[: len(store.tasks)]:
                raise _error(store.path, "tasks", "task ids differ between shards; collect with a fixed task list")
            if store.sources[: len(first.sources)] != first.sources[: len(store.sources)]:
                raise _error(
                    store.path, "sources", "source ids differ between shards; collect with a fixed source list"
                )
        tasks = max((s.tasks for s in stores), key=len)
        total = sum(s.n_rows for s in stores)
        with atomic_path(out) as tmp:
            with h5py.File(tmp, "w", libver=_LIBVER) as f:
                _virtual(f, ACTS, stores, (first.d_model,), first.dtype, out)
                with_refs = all(s.has_frame_refs for s in stores)
                for field in INDEX_FIELDS + (SOURCE_FIELDS if with_refs else ()):
                    _virtual(f, f"index/{field}", stores, (), np.int32, out, f"index/{field}")
                f.attrs.update({k: v for k, v in first._h5.attrs.items()})
                f.attrs.update(
                    {
                        "n_rows": total,
                        "tasks": json.dumps(tasks),
                        "sources": json.dumps(max((s.sources for s in stores), key=len)),
                        "store_id": uuid.uuid4().hex,
                        "chunk_rows": first.chunk_rows,
                        "provenance": json.dumps({"merged_from": [s.fingerprint() for s in stores]}, default=str),
                    }
                )
        return out
    finally:
        for store in stores:
            store.close()


def _virtual(
    f: h5py.File,
    name: str,
    stores: Sequence[ActivationStore],
    tail: tuple[int, ...],
    dtype: Any,
    out: Path,
    source_name: str = ACTS,
) -> None:
    total = sum(s.n_rows for s in stores)
    layout = h5py.VirtualLayout(shape=(total, *tail), dtype=dtype)
    start = 0
    for store in stores:
        n = store.n_rows
        if n:
            # Relative paths keep the merged file valid when the folder moves with its shards.
            rel = os.path.relpath(store.path, out.parent)
            source = h5py.VirtualSource(rel, source_name, shape=(store._h5[source_name].shape[0], *tail))
            layout[start : start + n] = source[:n]
        start += n
    f.create_virtual_dataset(name, layout)
