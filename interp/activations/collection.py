"""Collection: block hooks and residuals, :func:`select_positions`, :func:`collect_activations`
and :func:`collection_provenance`.

Collection (:func:`collect_activations`) runs an adapter over frames (LIBERO demos, or lines of
a text corpus for a text-only model) and appends the residuals after block ``layer`` at the
chosen positions. The capture goes through :func:`block_output_hook`, the one place here that
touches module hooks, so it can be swapped for the shared capture API of ``interp.hooks``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from interp.activations.store import ActivationStoreError
from interp.activations.writer import ActivationWriter, StoreSpec
from interp.denoising import denoise_frame, is_action_expert
from interp.hooks import Site, capture
from interp.models import resolve_model
from interp.protocol import POSITION_KINDS
from interp.protocol import ModelInputs as MI
from rollouts.datasets import source_sha256
from vla_steer.files import provenance, weights_sha256

if TYPE_CHECKING:
    import torch

    from interp.activations.frames import Frame
    from interp.protocol import ModelInputs, VLAAdapter


@contextmanager
def block_output_hook(
    adapter: VLAAdapter, layer: int, edit: Callable[[torch.Tensor], torch.Tensor | None]
) -> Iterator[None]:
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
    if positions in ("all", "last"):
        return
    if not positions or any(kind.strip() not in POSITION_KINDS for kind in positions.split(",")):
        raise ActivationStoreError(
            f"positions {positions!r}: expected 'all', 'last' or comma-separated kinds from {', '.join(POSITION_KINDS)}"
        )


def _stack(batch: Sequence[ModelInputs]) -> ModelInputs:
    """Inputs of equal layout (same masks) as one batched forward pass."""
    import torch

    first = batch[0]
    return MI(
        torch.cat([b.inputs_embeds for b in batch]),
        torch.cat([b.attention_mask for b in batch]),
        torch.cat([b.input_ids for b in batch]),
        first.masks,
    )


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
    sources: Sequence[Path | str] = (),
    expert: str | None = None,
) -> CollectResult:
    """Run ``adapter`` over ``frames`` and append the residuals after block ``layer`` at
    ``positions`` to the store ``out`` (created, or resumed: committed frames are skipped).

    Frames are batched ``batch_size`` at a time among those with the same position layout;
    ``progress(n_frames)`` is called after each batch. Interrupted runs keep every committed
    frame; rerunning the same call finishes the store without duplicates. ``sources`` (the
    demonstration sources, in order) fixes their ids in the store's ``sources`` attribute, as
    ``tasks`` fixes the task ids, so every shard numbers them alike.

    ``expert``: another layer group of the model (default its first). A flow policy's action expert
    has a residual only while a chunk is denoised: each frame's chunk is denoised from the noise its
    rollout would draw (:func:`interp.denoising.denoise_frame`, the episode id as the seed), and
    its rows are every denoising step's chunk positions (``position``: the chunk position;
    ``positions`` must be ``all``)."""
    _check_positions(positions)
    group = adapter.group(expert)
    denoised = _denoised_expert(adapter, expert, positions)
    spec = StoreSpec(group.d_model, dtype, model_name, int(layer), group.residual_hook(layer), positions)
    adapter.block(layer, expert)  # fail on a bad layer before any file is touched
    done = skipped = 0
    created = overwrite or not Path(out).exists()
    with (
        _empty_store_removed_on_error(Path(out), created),
        ActivationWriter(out, spec, provenance=provenance, chunk_rows=chunk_rows, overwrite=overwrite) as writer,
    ):
        for name in tasks:  # fixed task ids, shared by every shard of a collection
            writer.task_id(name)
        for source in sources:  # fixed source ids likewise
            writer.source_id(str(source))
        start_rows = writer.n_rows
        pending: dict[tuple, list[tuple[Frame, ModelInputs]]] = {}
        for frame in frames:
            if writer.has_frame(frame.episode, frame.step):
                skipped += 1
                continue
            if denoised:
                _capture_denoised(adapter, writer, frame, layer, group.name)
                done += 1
                if progress and done % batch_size == 0:
                    progress(done + skipped)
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


@contextmanager
def _empty_store_removed_on_error(path: Path, created: bool) -> Iterator[None]:
    """Bad input leaves nothing behind: a store this call created is deleted again when the call
    fails before a row was committed (a store with committed rows stays, to be resumed)."""
    try:
        yield
    except BaseException:
        if created and path.is_file():
            try:
                with h5py.File(path, "r") as f:
                    empty = int(f.attrs.get("n_rows", -1)) == 0
            except OSError:
                empty = False
            if empty:
                path.unlink(missing_ok=True)
        raise


def _denoised_expert(adapter: VLAAdapter, expert: str | None, positions: str) -> bool:
    """Whether ``expert`` is ``adapter``'s action expert (rows from denoising), checking ``positions``."""
    if not is_action_expert(adapter, expert):
        return False
    if positions != "all":
        raise ActivationStoreError(
            f"positions {positions!r} with expert {expert!r}: the action expert's residual exists at the "
            "chunk's positions of each denoising step; expected positions 'all'"
        )
    return True


def _capture_denoised(adapter: VLAAdapter, writer: ActivationWriter, frame: Frame, layer: int, expert: str) -> None:
    """One frame's chunk denoised from its rollout's noise; every step's chunk positions appended at once."""
    import torch

    site = Site("resid", layer, expert)
    with torch.no_grad(), capture(adapter, [site], positions="all", phase="every_step") as cap:
        denoise_frame(adapter, frame.instruction, frame.observation, frame.episode, frame.step)
    records = cap.for_site(site)
    if not records:
        raise ActivationStoreError(f"block {layer} of {adapter.name}'s {expert} expert did not run while denoising")
    hidden = torch.cat([r.value[0] for r in records])  # [steps x chunk, d]
    chunk = [np.arange(r.value.shape[1]) for r in records]
    n = len(hidden)
    writer.append(
        hidden,
        episode=np.full(n, frame.episode),
        step=np.full(n, frame.step),
        position=np.concatenate(chunk),
        task=np.full(n, writer.task_id(frame.task)),
        token=np.full(n, -1, dtype=np.int32),
        source=np.full(n, writer.source_id(frame.source)),
        source_episode=np.full(n, frame.source_episode),
    )


def _capture_batch(
    adapter: VLAAdapter, writer: ActivationWriter, batch: list[tuple[Frame, ModelInputs]], layer: int, positions: str
) -> int:
    """One batched forward; append every frame's rows in one call (so they commit together)."""
    import torch

    inputs = _stack([i for _, i in batch])
    idx = select_positions(batch[0][1], positions)
    hidden = block_residuals(adapter, inputs, layer)[:, idx]  # [B, P, d]
    n_pos = len(idx)
    frames = [f for f, _ in batch]
    writer.append(
        hidden.reshape(-1, hidden.shape[-1]),
        episode=np.repeat([f.episode for f in frames], n_pos),
        step=np.repeat([f.step for f in frames], n_pos),
        position=np.tile(idx.numpy(), len(frames)),
        task=np.repeat([writer.task_id(f.task) for f in frames], n_pos),
        token=inputs.input_ids[:, idx].reshape(-1).to(torch.int32).numpy(),
        source=np.repeat([writer.source_id(f.source) for f in frames], n_pos),
        source_episode=np.repeat([f.source_episode for f in frames], n_pos),
    )
    return len(frames)


def collection_provenance(sources: Sequence[Path], **config: Any) -> dict[str, Any]:
    """Provenance of a store: toolkit version, source content hashes, the collection config, and
    the digest of the ``model``'s weights (``weights_sha256``, where the model is a directory or a
    shipped checkpoint's name): what an SAE trained on the store records as its model."""
    if config.get("model") is not None and "weights_sha256" not in config:
        path = resolve_model(config["model"])
        if path.is_dir():
            config["weights_sha256"] = weights_sha256(path)
    record = provenance(config=config)
    record["sources"] = {str(p): source_sha256(p) for p in sources}
    return record
