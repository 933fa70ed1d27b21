"""Hooks on batched passes: per-row positions for instructions of different lengths
(padding), per-row offsets of the KV-cached decode steps, and interventions scoped to some rows.
Each batched capture is checked against the same row run alone (batch 1)."""

from __future__ import annotations

from contextlib import ExitStack

import numpy as np
import pytest
import torch

from interp.hooks import (
    RowScope,
    Site,
    add_vector,
    capture,
    override_neurons,
    replace_activation,
    restrict_rows,
)
from interp.models import checkpoint_path

#: Tasks and styles whose instructions differ in length, so a batch of them is padded.
ROWS = (("open_drawer", ""), ("stove_on", "slowly"), ("bowl_on_plate", "high"), ("open_drawer", "quickly"))
SITE = Site("resid", 2)


@pytest.fixture(scope="module")
def adapter():
    from interp.adapters.inspect import load_adapter

    return load_adapter(checkpoint_path())


@pytest.fixture(scope="module")
def batch(adapter):
    from rollouts.episode import make_env

    observations, instructions = [], []
    for seed, (task, style) in enumerate(ROWS):
        env = make_env("tabletop", task, style, adapter.image_size, 10)
        observations.append(env.reset(seed=seed)[0])
        instructions.append(env.instruction)
        env.close()
    lengths = {len(adapter.model.encode_instruction(text)) for text in instructions}
    assert len(lengths) > 1  # the batch really is padded
    return observations, instructions


def _row_records(cap, row: int) -> list[tuple]:
    """(phase, step, offset, positions, value of this row) of every record holding ``row``."""
    out = []
    for r in cap.records:
        rows = list(range(r.value.shape[0])) if r.rows is None else r.rows.tolist()
        if row in rows:
            out.append((r.info.phase, r.info.step, r.info.offset, r.positions.tolist(), r.value[rows.index(row)]))
    return out


@pytest.mark.parametrize("positions", ["all", "instruction", "state", "last", "action", "image", [0, 25, 31, 34, 40]])
@torch.inference_mode()
def test_batched_capture_equals_each_row_alone(adapter, batch, positions):
    observations, instructions = batch
    with capture(adapter, [SITE], positions=positions, phase="every_step") as together:
        actions = adapter.act_batch(observations, instructions)
    assert adapter.last_inputs.masks["instruction"].shape == adapter.last_inputs.inputs_embeds.shape[:2]
    for row, (obs, text) in enumerate(zip(observations, instructions)):
        with capture(adapter, [SITE], positions=positions, phase="every_step") as alone:
            action = adapter.act(obs, text)
        np.testing.assert_allclose(actions[row], action, atol=1e-6)
        mine, ref = _row_records(together, row), _row_records(alone, 0)
        # the same passes, phases, offsets and absolute positions as in the row's own batch-1 run
        assert [m[:4] for m in mine] == [r[:4] for r in ref]
        for m, r in zip(mine, ref):  # values up to the image encoders' summation order
            torch.testing.assert_close(m[4], r[4], atol=1e-4, rtol=1e-4)


@torch.inference_mode()
def test_padding_is_in_no_position_not_even_all(adapter, batch):
    observations, instructions = batch
    with capture(adapter, [SITE], positions="all", phase="prefill") as cap:
        adapter.act_batch(observations, instructions)
    captured = {row: len(rec[3]) for row in range(len(ROWS)) for rec in _row_records(cap, row)}
    real = adapter.last_inputs.attention_mask.sum(dim=1).tolist()
    assert [captured[row] for row in range(len(ROWS))] == real
    assert len(set(real)) > 1


@torch.inference_mode()
def test_interventions_scoped_to_rows_leave_the_other_rows_alone(adapter, batch):
    observations, instructions = batch
    neurons, steered_rows = {1: [3, 5, 7, 11], 3: [2, 40]}, [1, 3]
    scope = RowScope(steered_rows)
    with ExitStack() as stack:
        with restrict_rows(adapter, scope):  # contexts ENTERED here keep the scope
            stack.enter_context(override_neurons(adapter, neurons, 8.0, positions="instruction", phase="prefill"))
            stack.enter_context(add_vector(adapter, SITE, torch.ones(adapter.d_model) * 3.0))
        together = adapter.act_batch(observations, instructions)
        scope.set([])  # a scope read at every call: none now
        unsteered_batch = adapter.act_batch(observations, instructions)
    with (
        override_neurons(adapter, neurons, 8.0, positions="instruction", phase="prefill"),
        add_vector(adapter, SITE, torch.ones(adapter.d_model) * 3.0),
    ):
        steered = [adapter.act(observations[r], instructions[r]) for r in steered_rows]
    plain = [adapter.act(o, t) for o, t in zip(observations, instructions)]
    for i, row in enumerate(steered_rows):
        np.testing.assert_allclose(together[row], steered[i], atol=1e-6)
    for row in (0, 2):
        np.testing.assert_allclose(together[row], plain[row], atol=1e-6)
    np.testing.assert_allclose(unsteered_batch, np.stack(plain), atol=1e-6)
    assert any(not np.allclose(steered[i], plain[row]) for i, row in enumerate(steered_rows))  # it did steer


@torch.inference_mode()
def test_replacement_function_sees_each_rows_own_offsets(adapter, batch):
    """A decode step of a padded batch: each group of rows gets its own offset (its prompt's real
    length + the step), as the row's batch-1 decode would."""
    observations, instructions = batch
    seen: list[tuple] = []

    def note(selected, info):
        seen.append((info.step, info.offset, info.rows.tolist(), int(selected.shape[0])))
        return selected

    with replace_activation(adapter, SITE, note, positions="action"):
        adapter.act_batch(observations, instructions)
    prompt = adapter.last_inputs.attention_mask.sum(dim=1).tolist()
    steps = sorted({s[0] for s in seen})
    assert steps == list(range(1, 7))  # the prompt holds no action: decode steps only
    for step in steps:
        groups = [s for s in seen if s[0] == step]
        assert sorted(r for g in groups for r in g[2]) == list(range(len(ROWS)))
        for _, offset, rows, n in groups:
            assert n == len(rows) and all(offset == prompt[r] + step - 1 for r in rows)
