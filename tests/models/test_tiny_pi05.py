"""The embedded tiny pi0.5 under lerobot's layout: PI05Adapter finds both experts, captures and steers
the knowledge expert's prefix inside ``act`` (the action expert reads it through the cache), sees the
prefix pass and each denoising step as phases, and a trained and saved model loads by its marker."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from interp.adapters.inspect import load_adapter
from interp.adapters.tiny_vla import pi05_adapter
from interp.hf_compat import map_cache_tensors
from interp.hooks import Site, add_vector, capture, plain_hook, recorder
from interp.models.model_dirs import verify_model_dir
from interp.models.tiny_pi05 import (
    TinyPI05Policy,
    load_pi05,
    save_pi05,
)
from interp.models.train_pi05 import (
    WeightAverage,
    episode_chunks,
    flow_matching_loss,
    knowledge_losses,
    repeated_prefix,
)
from vla_steer.errors import ModelError, VlaSteerError
from vla_steer.threads import torch_threads

from .conftest import drop_cache

TASK = "open the top drawer of the cabinet"
STEPS, CHUNK, STATE_DIM, N_IMAGE = 3, 4, 9, 2 * (32 // 16) ** 2
KNOWLEDGE = "model.paligemma_with_expert.paligemma.model.language_model.layers"
ACTION = "model.paligemma_with_expert.gemma_expert.model.layers"


@pytest.fixture(scope="module")
def policy(micro_pi05) -> TinyPI05Policy:
    return micro_pi05(scene_dim=3)


@pytest.fixture(scope="module")
def observation() -> dict:
    rng = np.random.default_rng(0)
    return {
        "agentview_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "robot_states": rng.uniform(-0.9, 0.9, STATE_DIM),
    }


def _act(adapter, observation, task: str = TASK) -> np.ndarray:
    torch.manual_seed(0)
    return adapter.act(observation, task)


def _positions(policy: TinyPI05Policy, observation: dict, kind: str) -> list[int]:
    """Prefix positions of ``kind``, counted from the tokenizer's own output (not the adapter's masks)."""
    tok = policy.tokenizer
    head = len(tok(f"Task: {TASK}, State: ")["input_ids"])
    prompt = policy.prompt(TASK, policy.normalize_state(observation["robot_states"]))
    state = list(range(N_IMAGE + head, N_IMAGE + head + STATE_DIM))
    return (
        state
        if kind == "state"
        else [i for i in range(N_IMAGE, N_IMAGE + len(tok(prompt)["input_ids"])) if i not in state]
    )


def test_both_experts_are_layer_groups_at_lerobots_paths(policy) -> None:
    adapter = pi05_adapter(policy)
    assert list(adapter.layer_groups) == ["knowledge", "action"]
    for group, path, width in (("knowledge", KNOWLEDGE, 64), ("action", ACTION, 32)):
        spec = adapter.layer_groups[group]
        assert (spec.layers_path, spec.n_layers, spec.d_model) == (path, 2, width)
        assert adapter.block(1, group) is policy.get_submodule(f"{path}.1")
    torch.testing.assert_close(adapter.unembedding(), policy.model.language_model.embed_tokens.weight)


def test_act_is_select_action_on_the_preprocessed_batch(policy, observation) -> None:
    action = _act(pi05_adapter(policy), observation)
    torch.manual_seed(0)
    expected = policy.select_action(policy.preprocess({**observation, "task": [TASK]}))
    assert action.shape == (7,) and np.abs(action).max() <= 1.0
    np.testing.assert_allclose(action, expected[0].numpy(), rtol=0, atol=0)


def test_capture_at_prefix_positions_inside_act_is_the_forward_pass(policy, observation) -> None:
    adapter, site = pi05_adapter(policy), Site("resid", 1, "knowledge")
    manual: list[torch.Tensor] = []
    with capture(adapter, [site], positions="state") as cap:
        _act(adapter, observation)
    with plain_hook(policy.get_submodule(f"{KNOWLEDGE}.1"), recorder(manual)), torch.no_grad():
        adapter.forward(adapter.build_inputs(TASK, observation))  # the knowledge expert alone
    (record,) = cap.records
    positions = _positions(policy, observation, "state")
    assert (record.info.phase, record.info.step) == ("prefill", 0)
    assert record.positions.tolist() == positions
    torch.testing.assert_close(record.value, manual[0][:, positions])


def test_hook_phases_are_the_prefix_pass_and_each_denoising_step(policy, observation) -> None:
    adapter = pi05_adapter(policy)
    prefix_site, action_site = Site("resid", 0, "knowledge"), Site("resid", 1, "action")
    with (
        capture(adapter, [prefix_site, action_site], positions="all", phase="every_step") as every,
        capture(adapter, [action_site], positions="action", phase="every_step") as chunk,
    ):
        _act(adapter, observation)
    prefix_len = adapter.last_inputs.seq_len
    assert [(r.info.phase, r.info.step) for r in every.for_site(prefix_site)] == [("prefill", 0)]
    assert [(r.info.phase, r.info.step) for r in every.for_site(action_site)] == [
        ("decode", k) for k in range(1, STEPS + 1)
    ]
    assert [r.positions.tolist() for r in chunk.records] == [list(range(prefix_len, prefix_len + CHUNK))] * STEPS


def test_steering_the_prefix_reaches_the_action_expert(policy, observation) -> None:
    """The action expert reads each knowledge layer's keys and values: a vector added after layer 0 at
    the instruction positions changes the action, exactly as the same shift in a plain hook does."""
    adapter, site = pi05_adapter(policy), Site("resid", 0, "knowledge")
    vector = torch.randn(64, generator=torch.Generator().manual_seed(7)) * 4.0
    positions = _positions(policy, observation, "instruction")
    baseline = _act(adapter, observation)
    with add_vector(adapter, site, vector, positions="instruction", phase="prefill"):
        steered = _act(adapter, observation)

    def shift(activation: torch.Tensor) -> torch.Tensor:
        new = activation.clone()
        new[:, positions] += vector
        return new

    with plain_hook(policy.get_submodule(f"{KNOWLEDGE}.0"), shift):
        expected = _act(adapter, observation)
    assert np.abs(steered - baseline).max() > 1e-3
    np.testing.assert_allclose(steered, expected, rtol=0, atol=1e-6)
    np.testing.assert_allclose(_act(adapter, observation), baseline, rtol=0, atol=0)


def test_the_action_expert_reads_an_insulated_prefix_equal_to_a_prompt_only_pass(policy) -> None:
    """Training makes one prefix pass (prompt + the first action's bin tokens) for both losses; the
    action expert's view of it, with the bin tokens masked out, must equal a separate pass over the
    images and the prompt alone, and no gradient of the flow loss may reach the knowledge expert."""
    rng = np.random.default_rng(1)
    prompts = [policy.prompt(task, rng.uniform(-1, 1, STATE_DIM)) for task in (TASK, "turn on the stove quickly")]
    batch = {
        "pixels": torch.rand(2, 2, 3, 32, 32) * 2 - 1,
        "prompts": prompts,
        "first_ids": torch.randint(4, policy.config.vocab_size, (2, 7)),
    }
    x_t, t = torch.randn(2, CHUNK, 7), torch.tensor([0.3, 0.8])
    model = policy.model
    with torch.no_grad():
        tokens, masks = policy.tokenize(prompts)  # the prompt alone, its own padding
        alone = model.prefix_pass(
            *model.embed_prefix(batch["pixels"], torch.ones(2, 2, dtype=torch.bool), tokens, masks)[:2]
        )
        expected = model.velocity(alone, x_t, t)
    policy.train()
    try:
        losses, insulated = knowledge_losses(policy, batch)
        velocity = model.velocity(insulated, x_t, t)
        torch.testing.assert_close(velocity, expected, atol=1e-5, rtol=1e-4)
        policy.zero_grad()
        velocity.square().sum().backward()
        knowledge = [p.grad for p in model.paligemma_with_expert.paligemma.parameters()]
        assert all(g is None or not g.any() for g in knowledge), "gradient leaked into the knowledge expert"
        assert any(p.grad is not None and p.grad.any() for p in model.paligemma_with_expert.gemma_expert.parameters())
        losses["tokens"].backward()  # the knowledge expert still trains
        assert any(g is not None and g.any() for g in (p.grad for p in model.language_model.parameters()))
    finally:
        policy.zero_grad()
        policy.eval()


def test_without_insulation_the_action_loss_trains_the_knowledge_expert_on_the_same_view(policy) -> None:
    """The ``uninsulated`` diagnostic keeps the bin-token mask (the action expert never reads the answer)
    and drops only the stop-gradient: same velocity, gradient now in the knowledge expert; and the
    prefix pass's tensors are untouched by the denoising steps that read them."""
    prompts = [policy.prompt(TASK, np.zeros(STATE_DIM))]
    batch = {
        "pixels": torch.rand(1, 2, 3, 32, 32) * 2 - 1,
        "prompts": prompts,
        "first_ids": torch.randint(4, policy.config.vocab_size, (1, 7)),
    }
    x_t, t, model = torch.randn(1, CHUNK, 7), torch.tensor([0.5]), policy.model
    policy.train()
    try:
        _, insulated = knowledge_losses(policy, batch)
        _, uninsulated = knowledge_losses(policy, batch, insulate=False)
        keys = [tensor.clone() for tensor in _cache_tensors(uninsulated.cache)]
        velocity = model.velocity(uninsulated, x_t, t)
        torch.testing.assert_close(velocity, model.velocity(insulated, x_t, t), atol=1e-6, rtol=1e-5)
        after = _cache_tensors(uninsulated.cache)
        assert len(after) == len(keys) and all(torch.equal(a, b) for a, b in zip(keys, after))
        policy.zero_grad()
        velocity.square().sum().backward()
        assert any(p.grad is not None and p.grad.any() for p in model.paligemma_with_expert.paligemma.parameters())
    finally:
        policy.zero_grad()
        policy.eval()


def _cache_tensors(cache) -> list[torch.Tensor]:
    found: list[torch.Tensor] = []
    map_cache_tensors(cache, lambda tensor: found.append(tensor) or tensor)
    return found


def test_several_flow_draws_per_prefix_are_the_loss_of_each_row_repeated(policy) -> None:
    """``flow_samples`` draws (noise, t) K times per prefix by repeating its rows (cache included): the
    velocity of each copy must be its row's, and the loss the one of a batch whose rows are repeated."""
    rng = np.random.default_rng(2)
    prompts = [policy.prompt(task, rng.uniform(-1, 1, STATE_DIM)) for task in (TASK, "turn on the stove quickly")]
    pixels, model = torch.rand(2, 2, 3, 32, 32) * 2 - 1, policy.model
    with torch.no_grad():
        tokens, masks = policy.tokenize(prompts)
        prefix = model.prefix_pass(*model.embed_prefix(pixels, torch.ones(2, 2, dtype=torch.bool), tokens, masks)[:2])
        x_t, t = torch.randn(6, CHUNK, 7), torch.rand(6)
        velocity = model.velocity(repeated_prefix(prefix, 3), x_t, t)
        for row in range(6):
            alone = model.prefix_pass(
                *model.embed_prefix(
                    pixels[row // 3 : row // 3 + 1],
                    torch.ones(1, 2, dtype=torch.bool),
                    tokens[row // 3 : row // 3 + 1],
                    masks[row // 3 : row // 3 + 1],
                )[:2]
            )
            torch.testing.assert_close(
                velocity[row : row + 1],
                model.velocity(alone, x_t[row : row + 1], t[row : row + 1]),
                atol=1e-5,
                rtol=1e-4,
            )
        batch = {
            "chunks": torch.randn(2, CHUNK, 7),
            "chunk_valid": torch.tensor([[True] * CHUNK, [True, True, False, False]]),
        }
        repeated = {key: value.repeat_interleave(3, dim=0) for key, value in batch.items()}
        drawn = flow_matching_loss(policy, batch, torch.Generator().manual_seed(5), prefix, samples=3)
        expected = flow_matching_loss(policy, repeated, torch.Generator().manual_seed(5), repeated_prefix(prefix, 3))
    torch.testing.assert_close(drawn, expected, atol=1e-6, rtol=1e-5)


def test_flow_times_come_from_the_runs_generator_with_pi0s_beta_law() -> None:
    from interp.models.train_pi05 import flow_times

    torch.manual_seed(0)
    before = torch.get_rng_state()
    first = flow_times(20_000, torch.Generator().manual_seed(3))
    torch.manual_seed(1)  # another global stream: same times
    assert torch.equal(first, flow_times(20_000, torch.Generator().manual_seed(3)))
    torch.manual_seed(0)
    flow_times(10, torch.Generator())
    assert torch.equal(torch.get_rng_state(), before)  # the global stream is not drawn from
    beta = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0))
    unscaled = ((first - 0.001) / 0.999).double()
    reference = beta.sample((20_000,)).double()
    assert (
        abs(unscaled.mean().item() - beta.mean.item()) < 0.01
        and abs(unscaled.var().item() - beta.variance.item()) < 0.005
    )
    grid = torch.linspace(0, 1, 101, dtype=torch.float64)
    ecdf = lambda x: (x[None] <= grid[:, None]).double().mean(1)  # two-sample Kolmogorov-Smirnov distance
    assert (ecdf(unscaled) - ecdf(reference)).abs().max().item() < 0.03


def test_the_weight_average_is_the_exponential_moving_average_of_the_steps() -> None:
    layer = torch.nn.Linear(3, 2)
    start = [p.detach().numpy().copy() for p in layer.parameters()]
    average, expected = WeightAverage(layer, 0.9), start
    for step in range(4):
        with torch.no_grad():
            for param in layer.parameters():
                param.add_(float(step + 1))
        average.update()
        expected = [0.9 * e + 0.1 * p.detach().numpy() for e, p in zip(expected, layer.parameters())]
    average.copy_to_model()
    for param, value in zip(layer.parameters(), expected):
        np.testing.assert_allclose(param.detach().numpy(), value, rtol=1e-6)
    untouched = torch.nn.Linear(3, 2)
    before = [p.detach().clone() for p in untouched.parameters()]
    WeightAverage(untouched, 0.0).copy_to_model()  # decay 0: the last step's weights stay
    assert all(torch.equal(a, b) for a, b in zip(before, untouched.parameters()))


def test_saved_policy_loads_by_its_marker_and_acts_the_same(policy, observation, tmp_path) -> None:
    save_pi05(policy, tmp_path / "pi05", {"note": "test"})
    loaded = load_adapter(tmp_path / "pi05")
    assert type(loaded).__name__ == "PI05Adapter"
    np.testing.assert_allclose(_act(loaded, observation), _act(pi05_adapter(policy), observation), rtol=0, atol=0)
    verified = verify_model_dir(tmp_path / "pi05")
    assert verified.startswith(f"verified {tmp_path / 'pi05'}: 6 of 6 golden samples reproduced (tiny_pi05")
    config = json.loads((tmp_path / "pi05" / "tiny_pi05.json").read_text())
    (tmp_path / "pi05" / "tiny_pi05.json").write_text(json.dumps({**config, "widht": 3}))
    with pytest.raises(ModelError, match=r"tiny_pi05.json: unknown keys \['widht'\]"):
        load_pi05(tmp_path / "pi05")


def test_a_policy_saved_under_the_other_siglip_layout_loads_and_reproduces(policy, observation, tmp_path) -> None:
    """transformers 5.6 moved SigLIP's weights out of ``vision_model.``: a policy saved under a release
    on the other side of it (its vision keys rewritten here into that layout) loads, acts as the
    policy and reproduces its golden chunks; the shipped tiny-pi05-default, saved under 5.23, is
    checked under 4.40 and 5.5 by tests/models/test_golden.py."""
    from safetensors.torch import load_file, save_file

    from interp.hf_compat import SIGLIP_FLAT, SIGLIP_WRAPPED

    save_pi05(policy, tmp_path / "pi05")
    weights = tmp_path / "pi05" / "model.safetensors"
    state = load_file(str(weights))
    wrapped = any(SIGLIP_WRAPPED in key for key in state)
    other = {
        (key.replace(SIGLIP_WRAPPED, SIGLIP_FLAT) if wrapped else key.replace(SIGLIP_FLAT, SIGLIP_WRAPPED)): value
        for key, value in state.items()
    }
    assert sum(key not in state for key in other) >= 10  # every vision weight renamed
    save_file(other, str(weights))
    loaded = load_adapter(tmp_path / "pi05")  # golden chunks recomputed on load
    np.testing.assert_allclose(_act(loaded, observation), _act(pi05_adapter(policy), observation), rtol=0, atol=0)
    broken = {key.replace("patch_embedding", "patch_embeding"): value for key, value in other.items()}
    save_file(broken, str(weights))
    with pytest.raises(ModelError, match="missing .*patch_embedding.*unexpected .*patch_embeding"):
        load_pi05(tmp_path / "pi05")


def test_golden_chunks_hold_across_thread_counts_and_catch_a_dropped_cache(policy, tmp_path, monkeypatch):
    """Saving stores action chunks denoised from seeded noise; loading recomputes them. One thread
    instead of two reproduces them (within the tolerance); an action expert that never receives the
    prefix's KV cache (a keyword some transformers release drops) does not."""
    save_pi05(policy, tmp_path / "pi05")
    record = json.loads((tmp_path / "pi05" / "golden.json").read_text())
    assert record["kind"] == "tiny_pi05" and len(record["samples"]) == 6
    assert len({tuple(s["prompt_ids"]) for s in record["samples"]}) > 1
    with torch_threads(1):
        load_pi05(tmp_path / "pi05")
    drop_cache(monkeypatch)
    with pytest.raises(ModelError, match=r"golden.json: sample 0 .*action chunk differs from the stored one by up to"):
        load_pi05(tmp_path / "pi05")


def test_episode_chunks_are_the_next_actions_within_the_episode() -> None:
    actions = np.arange(5 * 7, dtype=float).reshape(5, 7)
    valid = np.array([True, True, False, True, True])
    chunks, ok = episode_chunks(actions, valid, 3)
    for t in range(5):
        for k in range(3):
            source = min(t + k, 4)
            np.testing.assert_array_equal(chunks[t, k], actions[source])
            assert ok[t, k] == (t + k < 5 and valid[source])


@pytest.fixture(scope="module")
def micro_demos(tmp_path_factory) -> Path:
    """Two real demos (LIBERO HDF5 from the scripted expert) at 32 px."""
    from rollouts.collect import CollectJob, collect

    demos = tmp_path_factory.mktemp("micro") / "demos"
    collect(CollectJob("stove_on", "", 2, 11, demos / "stove_on_default.hdf5", image_size=32, perturb_fraction=0.5))
    return demos


def test_micro_training_writes_a_policy_and_its_gemma_base_lm(micro_demos, tmp_path, monkeypatch) -> None:
    """Both stages on two real demos; the results load by marker. The same seed again, with weight
    averaging: its last-step weights are the first run's, bit for bit (a seed fixes the run, and the
    average does not feed back into training)."""
    from interp.models import train_pi05 as module
    from interp.models.train_pi05 import LAST_STEP_DIR, PI05_PRESETS, train_pi05

    demos = micro_demos
    result = train_pi05(demos, tmp_path / "pi05", "micro", seed=0, quiet=True)
    monkeypatch.setitem(
        module.PI05_PRESETS, "micro-ema", replace(PI05_PRESETS["micro"], name="micro-ema", ema_decay=0.9)
    )
    again = train_pi05(demos, tmp_path / "again", "micro-ema", seed=0, quiet=True)
    from safetensors.torch import load_file

    weights, repeat = (
        load_file(tmp_path / "pi05" / "model.safetensors"),
        load_file(tmp_path / "again" / LAST_STEP_DIR / "model.safetensors"),
    )
    assert weights.keys() == repeat.keys() and all(torch.equal(weights[k], repeat[k]) for k in weights)
    assert again.final_losses == result.final_losses
    averaged = load_file(tmp_path / "again" / "model.safetensors")
    assert not torch.equal(averaged["model.action_out_proj.weight"], weights["model.action_out_proj.weight"])
    assert not (tmp_path / "pi05" / LAST_STEP_DIR).exists()  # nothing to pair without averaging
    load_adapter(tmp_path / "again" / LAST_STEP_DIR)  # loads, its golden chunks re-checked
    assert set(result.final_losses) == {"flow", "tokens", "scene"} and all(
        np.isfinite(list(result.final_losses.values()))
    )
    # the scene targets' standardisation is saved with the policy (the readout's native units)
    from interp.models.train_pi05 import load_chunk_frames

    scene = load_chunk_frames(demos, ("agentview", "eye_in_hand"), 4).scene_state
    norm = json.loads((tmp_path / "pi05" / "norm_stats.json").read_text())
    np.testing.assert_allclose(norm["scene_mean"], scene.mean(0), atol=1e-12)
    np.testing.assert_allclose(norm["scene_std"], np.where(scene.std(0) > 1e-6, scene.std(0), 1.0), atol=1e-12)
    adapter = load_adapter(tmp_path / "pi05")
    env_obs = {
        "agentview_image": np.zeros((32, 32, 3), np.uint8),
        "robot0_eye_in_hand_image": np.zeros((32, 32, 3), np.uint8),
        "robot_states": np.zeros(STATE_DIM),
    }
    assert adapter.act(env_obs, TASK).shape == (7,)
    base = load_adapter(tmp_path / "pi05" / "base_lm")  # golden prompts re-checked on load
    assert type(base.module).__name__ == "GemmaForCausalLM"
    assert adapter.module.model.language_model.embed_tokens.weight.shape == base.module.model.embed_tokens.weight.shape


def test_two_workers_train_the_one_process_run_on_shared_batches(micro_demos, tmp_path) -> None:
    """Data-parallel training (two processes, each half of every batch): the workers end with equal
    weights (checked inside the run), a seed fixes the run, it is the one-process run of that seed up
    to float rounding (both stages: each worker keeps its rows of the run's draws, so no worker has a
    random stream of its own), and the saved policy and base LM load."""
    from safetensors.torch import load_file

    from interp.models.io import read_marker
    from interp.models.train_pi05 import train_pi05

    runs = [
        train_pi05(micro_demos, tmp_path / name, "micro", seed=0, quiet=True, workers=w)
        for name, w in (("a", 2), ("b", 2), ("solo", 1))
    ]
    first, second, solo = (load_file(tmp_path / name / "model.safetensors") for name in ("a", "b", "solo"))
    assert all(torch.equal(first[k], second[k]) for k in first)
    assert runs[0].final_losses == runs[1].final_losses and runs[0].workers == 2
    assert max((first[k] - solo[k]).abs().max().item() for k in first) < 1e-3
    assert runs[0].final_losses == pytest.approx(runs[2].final_losses, rel=1e-5)
    lead, alone = (load_file(tmp_path / name / "base_lm" / "model.safetensors") for name in ("a", "solo"))
    assert max((lead[k] - alone[k]).abs().max().item() for k in lead) < 1e-4
    provenance = read_marker(tmp_path / "a")["provenance"]
    assert provenance["workers"] == 2 and provenance["threads"] == 1
    load_adapter(tmp_path / "a"), load_adapter(tmp_path / "a" / "base_lm")  # golden outputs re-checked
    with pytest.raises(VlaSteerError, match="batch size 8 does not split into 3"):
        train_pi05(micro_demos, tmp_path / "uneven", "micro", seed=0, quiet=True, workers=3)
    assert not (tmp_path / "uneven").exists()


def test_every_preset_splits_its_batches_between_its_workers() -> None:
    """A preset whose batches do not split would fail only after its processes start."""
    from interp.models.data_parallel import Team
    from interp.models.train_pi05 import PI05_PRESETS, PI05Preset

    for name, preset in PI05_PRESETS.items():
        team = Team(0, preset.workers)
        assert team.share(preset.schedule.batch_size, name) * preset.workers == preset.schedule.batch_size
        assert team.share(preset.schedule.pretrain_batch, name) * preset.workers == preset.schedule.pretrain_batch
    assert PI05_PRESETS["default"].workers == 2 and PI05_PRESETS["micro"].workers == 1
    with pytest.raises(VlaSteerError, match="workers 0"):
        PI05Preset("none", workers=0)


def test_a_closed_loop_episode_runs_at_the_models_image_size(policy) -> None:
    """The rollout runner renders at the adapter's image_size and acts through select_action."""
    from rollouts.env import TabletopEnv
    from rollouts.episode import run_episode

    adapter = pi05_adapter(policy)
    env = TabletopEnv("stove_on", image_size=adapter.image_size, max_steps=3)
    try:
        record = run_episode(adapter, env, 0, env.instruction)
    finally:
        env.close()
    assert record["error"] is None and record["length"] == 3
    assert np.abs(np.array(record["actions"])).max() <= 1.0


@pytest.fixture(scope="module")
def chunked(policy) -> TinyPI05Policy:
    """The same weights executing 3 actions of each 4-action chunk (lerobot's n_action_steps)."""
    twin = TinyPI05Policy(replace(policy.config, n_action_steps=3), policy.tokenizer, policy.norm)
    twin.load_state_dict(policy.state_dict())
    return twin.eval()


def test_executing_part_of_each_chunk_is_lerobots_action_queue(chunked, observation) -> None:
    """Five acts plan twice (prefix passes at acts 1 and 4) and return lerobot's select_action sequence."""
    adapter = pi05_adapter(chunked)
    adapter.reset()
    torch.manual_seed(0)
    with capture(adapter, [Site("resid", 0, "knowledge")], positions="all") as cap:
        acted = [adapter.act(observation, TASK) for _ in range(5)]
    chunked.reset()
    torch.manual_seed(0)
    batch = chunked.preprocess({**observation, "task": [TASK]})
    expected = [chunked.select_action(batch)[0].numpy() for _ in range(5)]
    assert len(cap.records) == 2
    np.testing.assert_allclose(np.array(acted), np.array(expected), rtol=0, atol=0)
    assert np.abs(acted[1] - acted[0]).max() > 1e-4  # a chunk's actions are not one action repeated


def test_episodes_in_a_lockstep_batch_keep_their_own_plans_and_noise(chunked) -> None:
    """Each row of a batch has its own queue of planned actions and draws its flow noise from its episode
    seed, so every episode is the one run alone (to float summation order: rows plan together), whatever
    ran before or beside it."""
    from rollouts.batched import EpisodeRequest, run_lockstep
    from rollouts.env import TabletopEnv
    from rollouts.episode import run_episode

    adapter = pi05_adapter(chunked)

    def make_env(task):
        return TabletopEnv(task, image_size=adapter.image_size, max_steps=7)

    requests = [EpisodeRequest(5 + i, ("stove_on", "open_drawer", "stove_on")[i], tag=i) for i in range(3)]
    torch.manual_seed(123)
    batched = {f.request.tag: f.record for f in run_lockstep(adapter, requests, make_env, batch=3)}
    for request in reversed(requests):  # another order, another global generator state
        env = make_env(request.env_key)
        try:
            alone = run_episode(adapter, env, request.seed, env.instruction)
        finally:
            env.close()
        assert alone["error"] is None and alone["length"] == 7
        np.testing.assert_allclose(alone["actions"], batched[request.tag]["actions"], rtol=0, atol=1e-5)
    assert batched[0]["actions"] != batched[2]["actions"]  # same task, other seed: other noise and start


def _prefill_rows(adapter) -> tuple[list[int], object]:
    """The batch size of every knowledge-expert prefix pass, recorded by a hook of torch's own."""
    sizes: list[int] = []
    handle = adapter.module.get_submodule(KNOWLEDGE.rsplit(".", 1)[0]).register_forward_pre_hook(
        lambda module, args, kwargs: sizes.append(int(kwargs["inputs_embeds"].shape[0])), with_kwargs=True
    )
    return sizes, handle


def test_episodes_that_plan_together_plan_as_alone_and_keep_their_own_positions(chunked, observation) -> None:
    """plan_together refills three episodes' queues in one prefix pass, each row with its own episode's
    noise: each row's actions are its plan alone; its prefix masks are its own (prompts of three lengths,
    right-padded); a vector added at one row's state positions (restrict_rows) steers that row alone."""
    from interp.hooks import RowScope, restrict_rows

    adapter, site = pi05_adapter(chunked), Site("resid", 0, "knowledge")
    rng = np.random.default_rng(3)
    observations = [observation] + [
        {**observation, "robot_states": rng.uniform(-0.9, 0.9, STATE_DIM)} for _ in range(2)
    ]
    tasks = [TASK, "turn on the stove", "put the bowl on the plate"]
    vector = torch.randn(64, generator=torch.Generator().manual_seed(5)) * 4.0

    def episodes():
        made = [adapter.episode_actor() for _ in tasks]
        for seed, episode in enumerate(made, start=11):
            episode.seed_episode(seed)
        return made

    alone, masks, steered = [], [], []
    for episode, obs, task in zip(episodes(), observations, tasks):
        alone.append([episode.act(obs, task) for _ in range(3)])
        masks.append(adapter.last_inputs.mask("state"))
    for episode, obs, task in zip(episodes(), observations, tasks):
        with add_vector(adapter, site, vector, positions="state", phase="prefill"):
            steered.append(episode.act(obs, task))
    assert len({m.numel() for m in masks}) == 3  # three prompt lengths

    sizes, handle = _prefill_rows(adapter)
    try:
        together = episodes()
        adapter.plan_together(together, observations, tasks)
        assert not any(e.needs_plan for e in together)
        batch_masks = adapter.last_inputs.mask("state")
        planned = [[e.act(o, t) for _ in range(3)] for e, o, t in zip(together, observations, tasks)]
        scope = RowScope([1])
        with restrict_rows(adapter, scope), add_vector(adapter, site, vector, positions="state", phase="prefill"):
            second = episodes()
            adapter.plan_together(second, observations, tasks)
        mixed = [e.act(o, t) for e, o, t in zip(second, observations, tasks)]
    finally:
        handle.remove()
    assert sizes == [3, 3]  # one pass per plan_together, no row alone
    np.testing.assert_allclose(np.array(planned), np.array(alone), rtol=0, atol=1e-5)
    for row, mask in enumerate(masks):
        assert batch_masks[row, : mask.numel()].tolist() == mask.tolist() and not batch_masks[row, mask.numel() :].any()
    np.testing.assert_allclose(mixed[1], steered[1], rtol=0, atol=1e-5)
    assert np.abs(steered[1] - alone[1][0]).max() > 1e-3
    for row in (0, 2):
        np.testing.assert_allclose(mixed[row], alone[row][0], rtol=0, atol=1e-5)


def test_lockstep_rows_plan_in_one_call_where_queues_run_out_together(chunked) -> None:
    """In a lockstep batch the rows whose queues are empty plan in one call; the records match the exact
    mode's (each row planned alone) to float summation order."""
    from rollouts.batched import EpisodeRequest

    tasks = ("stove_on", "open_drawer", "bowl_on_plate")
    requests = [EpisodeRequest(20 + i, tasks[i], tag=i) for i in range(3)]
    sizes = _exact_and_default_lockstep(pi05_adapter(chunked), requests, 3, dict.fromkeys(tasks, 7))
    assert sizes == {True: [1] * 9, False: [3] * 3}  # 7 steps, 3 actions per plan


def _exact_and_default_lockstep(adapter, requests, batch: int, limits: dict[str, int]) -> dict[bool, list[int]]:
    """Run ``requests`` (env key: a task, run for ``limits[task]`` steps) in the exact and the default mode;
    check each record's length and its actions against the exact mode's (within 1e-5); the prefix
    passes' batch sizes by mode."""
    from rollouts.batched import LockstepRunner
    from rollouts.env import TabletopEnv

    def make_env(task):
        return TabletopEnv(task, image_size=adapter.image_size, max_steps=limits[task])

    records, sizes = {}, {}
    for exact in (True, False):
        sizes[exact], handle = _prefill_rows(adapter)
        try:
            with LockstepRunner(adapter, make_env, batch=batch, exact=exact) as runner:
                records[exact] = {f.request.tag: f.record for f in runner.run(requests)}
        finally:
            handle.remove()
    for request in requests:
        default, exact = records[False][request.tag], records[True][request.tag]
        assert default["length"] == exact["length"] == limits[request.env_key]
        np.testing.assert_allclose(default["actions"], exact["actions"], rtol=0, atol=1e-5)
    return sizes


def test_a_freed_row_starts_when_the_others_plan_so_rows_stay_in_phase(chunked) -> None:
    """Batch 2 over episodes of 5, 7, 5, 7 steps, 3 actions per plan: the rows freed at steps 5 and 7
    start at steps 6 and 9, where the running row plans, so every plan serves both rows while two run
    (started at once, the third would plan alone at 5, 8 and the second at 6); the records are those of
    the exact mode."""
    from rollouts.batched import EpisodeRequest

    requests = [EpisodeRequest(30 + i, task, tag=i) for i, task in enumerate(["stove_on", "open_drawer"] * 2)]
    sizes = _exact_and_default_lockstep(pi05_adapter(chunked), requests, 2, {"stove_on": 5, "open_drawer": 7})
    assert sizes[False] == [2, 2, 2, 2, 1, 1]  # steps 0, 3, 6, 9 both rows; 12, 15 the last alone


def test_noise_scale_zero_denoises_one_deterministic_chunk(policy, observation) -> None:
    twin = TinyPI05Policy(replace(policy.config, noise_scale=0.0), policy.tokenizer, policy.norm)
    twin.load_state_dict(policy.state_dict())
    prompt = policy.prompt(TASK, policy.normalize_state(observation["robot_states"]))

    def chunk(model, seed):
        return model.actions([observation], [prompt], torch.Generator().manual_seed(seed))

    torch.testing.assert_close(chunk(twin, 1), chunk(twin, 2), rtol=0, atol=0)
    assert (chunk(policy, 1) - chunk(policy, 2)).abs().max() > 1e-3


@pytest.fixture(scope="module", params=["image_tokens", "keypoints"])
def perceiving(request, policy) -> TinyPI05Policy:
    """The perception path: the scene estimate from the cameras and the state rides in the prompt."""
    torch.manual_seed(1)
    return TinyPI05Policy(
        replace(policy.config, scene_in_state=True, perception=request.param), policy.tokenizer
    ).eval()


def _vision_tower(policy: TinyPI05Policy):
    return policy.model.paligemma_with_expert.paligemma.model.vision_tower


def test_the_perception_paths_estimate_rides_in_the_prompts_state_when_acting_and_training(perceiving, observation):
    """Acting: the state after the robot's 9 entries is the perception path's estimate (clipped to
    +-SCENE_SPAN standard deviations; on the image tokens, those the prefix embeds), and the adapter
    names all of it ``state``. Training builds the same prompt for the same frame, and its perception
    loss trains what the path reads (the vision tower, or only the keypoint encoders) and never the
    knowledge expert's decoder."""
    from interp.models.tiny_pi05 import SCENE_SPAN
    from interp.models.train_pi05 import batch_prompts

    converted, model = perceiving.observation(observation), perceiving.model
    robot = perceiving.normalize_state(observation["robot_states"])
    pixels, states = torch.as_tensor(converted["pixel_values"])[None], torch.as_tensor(robot[None], dtype=torch.float32)
    with torch.no_grad():
        if perceiving.config.perception == "image_tokens":
            tokens, masks = perceiving.tokenize([TASK])
            embeds, _, _ = model.embed_prefix(pixels, torch.ones(1, 2, dtype=torch.bool), tokens, masks)
            estimate = model.scene_encoder(embeds[:, :N_IMAGE], states)
        else:
            keypoints = model.scene_encoder
            estimate = keypoints.head(
                torch.cat([keypoints.encoders[i]((pixels[:, i] + 1) / 2) for i in range(2)], 1), states
            )
    assert converted["state"].shape == (STATE_DIM + 3,)
    np.testing.assert_array_equal(converted["state"][:STATE_DIM], robot)
    np.testing.assert_allclose(
        converted["state"][STATE_DIM:], np.clip(estimate[0].numpy() / SCENE_SPAN, -1, 1), rtol=0, atol=1e-6
    )
    adapter = pi05_adapter(perceiving)
    with capture(adapter, [Site("resid", 0, "knowledge")], positions="state") as cap:
        _act(adapter, observation)
    assert len(cap.records[0].positions) == STATE_DIM + 3

    acting_prompt = perceiving.preprocess({**observation, "task": [TASK]})["task"][0]
    batch = {"pixels": pixels, "states": states, "instructions": [TASK], "scene": torch.zeros(1, 3)}
    perceiving.zero_grad()
    prompts, losses = batch_prompts(perceiving, batch)
    assert prompts == [acting_prompt]
    losses["perception"].backward()
    try:
        tower_trained = any(p.grad is not None and p.grad.any() for p in _vision_tower(perceiving).parameters())
        assert tower_trained == (perceiving.config.perception == "image_tokens")
        assert any(p.grad is not None and p.grad.any() for p in model.scene_encoder.parameters())
        assert all(p.grad is None for p in model.language_model.parameters())
    finally:
        perceiving.zero_grad()


def test_a_saved_perceiving_policy_reloads_and_reproduces_its_golden_chunks(perceiving, observation, tmp_path):
    save_pi05(perceiving, tmp_path / "pi05")
    loaded = load_pi05(tmp_path / "pi05")  # golden chunks recomputed through the estimate
    assert loaded.config.scene_in_state and loaded.model.scene_encoder is not None
    np.testing.assert_allclose(
        _act(pi05_adapter(loaded), observation), _act(pi05_adapter(perceiving), observation), rtol=0, atol=0
    )
    with pytest.raises(ModelError, match="scene_in_state needs scene_dim > 0"):
        replace(perceiving.config, scene_dim=0)


def _ridge_r2(rows: np.ndarray, values: np.ndarray) -> float:
    """Held-out R^2 of a ridge map from rows to values: fitted on the even numbers, scored on the odd."""
    rows = rows / np.linalg.norm(rows, axis=1).mean()
    fit = np.hstack([rows[::2], np.ones((len(rows[::2]), 1))])
    weights = np.linalg.solve(fit.T @ fit + 0.1 * np.eye(fit.shape[1]), fit.T @ values[::2])
    predicted = np.hstack([rows[1::2], np.ones((len(rows[1::2]), 1))]) @ weights
    return 1.0 - ((predicted - values[1::2]) ** 2).sum() / ((values[1::2] - values[1::2].mean()) ** 2).sum()


def test_ordered_number_rows_carry_the_value_to_numbers_never_fitted() -> None:
    from interp.models.train_pi05 import ordered_number_rows

    rows = ordered_number_rows(256, 64, torch.Generator().manual_seed(0)).double().numpy()
    values = np.arange(256) / 255.0
    assert _ridge_r2(rows, values) > 0.99
    control = torch.randn(256, 64, generator=torch.Generator().manual_seed(0)).double().numpy()
    assert _ridge_r2(control, values) < 0.5  # random rows (the default's) carry nothing between
    np.testing.assert_allclose(np.linalg.norm(rows, axis=1), 1.0, atol=1e-6)
    with pytest.raises(Exception, match="do not fit width 16"):
        ordered_number_rows(256, 16, torch.Generator())


def test_ordering_the_number_embeddings_rewrites_the_bin_numbers_rows_only(policy) -> None:
    from transformers import GemmaForCausalLM

    from interp.models.train_pi05 import PI05Preset, order_number_embeddings

    tokenizer = policy.tokenizer
    torch.manual_seed(0)
    model = GemmaForCausalLM(policy.config.gemma())
    before = model.get_input_embeddings().weight.detach().clone()
    order_number_embeddings(model, tokenizer, seed=0)
    after = model.get_input_embeddings().weight.detach()
    numbers = [tokenizer(str(b))["input_ids"][-1] for b in range(256)]  # through the tokenizer, as prompts are
    others = sorted(set(range(len(after))) - set(numbers))
    assert torch.equal(after[others], before[others])
    assert torch.equal(model.lm_head.weight, model.get_input_embeddings().weight)  # tied: one table
    norms = after[numbers].norm(dim=1)
    torch.testing.assert_close(norms, torch.full_like(norms, before[others].norm(dim=1).mean().item()))
    assert _ridge_r2(after[numbers].double().numpy(), np.arange(256) / 255.0) > 0.99
    with pytest.raises(Exception, match="number_embeddings 'sorted'"):
        PI05Preset("x", number_embeddings="sorted")
