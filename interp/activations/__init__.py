"""Residual-stream activations on disk, out of core: :class:`ActivationStore` and collection.

The package is split by role; every public name is re-exported here, so
``from interp.activations import X`` works as it did for the single module:

- :mod:`~interp.activations.store`: :class:`ActivationStore`, its errors, the file layout (see there)
- :mod:`~interp.activations.writer`: :class:`StoreSpec`, :class:`ActivationWriter`
- :mod:`~interp.activations.frames`: :class:`Frame`, :func:`demo_frames`, :func:`text_frames` (and
  :func:`rollouts.datasets.demo_files`, the files a demonstrations path names)
- :mod:`~interp.activations.collection`: block hooks and residuals, :func:`collect_activations`
- :mod:`~interp.activations.shards`: :class:`ShardJob`, :func:`collect_sharded`, merging shard stores
"""

from interp.activations.collection import (
    CollectResult,
    block_output_hook,
    block_residuals,
    collect_activations,
    collection_provenance,
    select_positions,
)
from interp.activations.frames import Frame, demo_frames, text_frames
from interp.activations.shards import (
    ShardJob,
    collect_sharded,
    consolidate_shards,
    merge_shards,
    source_tasks,
)
from interp.activations.store import (
    ACTS,
    CHUNK_BYTES,
    DTYPES,
    INDEX_CHUNK_ROWS,
    INDEX_FIELDS,
    STORE_FORMAT,
    ActivationStore,
    ActivationStoreError,
    NonFiniteActivationsError,
    default_chunk_rows,
)
from interp.activations.writer import ActivationWriter, StoreSpec
from rollouts.datasets import demo_files

__all__ = [
    "ACTS",
    "CHUNK_BYTES",
    "DTYPES",
    "INDEX_CHUNK_ROWS",
    "INDEX_FIELDS",
    "STORE_FORMAT",
    "ActivationStore",
    "ActivationStoreError",
    "NonFiniteActivationsError",
    "default_chunk_rows",
    "ActivationWriter",
    "StoreSpec",
    "Frame",
    "demo_files",
    "demo_frames",
    "text_frames",
    "CollectResult",
    "block_output_hook",
    "block_residuals",
    "collect_activations",
    "collection_provenance",
    "select_positions",
    "ShardJob",
    "collect_sharded",
    "consolidate_shards",
    "merge_shards",
    "source_tasks",
]
