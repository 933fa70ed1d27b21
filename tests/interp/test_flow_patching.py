"""Patching, probing and steering both experts of a micro tiny pi0.5 (random weights): the patched
chunks are checked against plain PyTorch hooks and the clean runs, the noise against the rollout's,
and the denoising window against the steps and chunk positions it names."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from interp.adapters.tiny_vla import pi05_adapter
from interp.denoising import converted_observation, frame_noise
from interp.flow_patching import (
    FlowPatchConfig,
    denoise_columns,
    flow_patch_contrast,
    prefix_columns,
    summarize_flow,
)
from interp.hooks import Site, capture, plain_hook, recorder
from interp.interventions import DenoisingWindow, VectorAdd, parse_steps
from interp.patching import ContrastPair, PatchingError, Side
from interp.probes import DENOISING_POOLS, denoising_features
from vla_steer.errors import VlaSteerError

STEPS, CHUNK = 3, 4
A, B = "open the top drawer of the cabinet quickly", "open the top drawer of the cabinet slowly"
KNOWLEDGE = "model.paligemma_with_expert.paligemma.model.language_model.layers"
ACTION = "model.paligemma_with_expert.gemma_expert.model.layers"


@pytest.fixture(scope="module")
def adapter(micro_pi05):
    policy = micro_pi05(n_action_steps=2)
    with torch.no_grad():  # random small weights barely respond to the prompt: sharpen the action path
        for parameter in policy.model.action_out_proj.parameters():
            parameter.mul_(4.0)
    return pi05_adapter(policy)


def _observation(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "agentview_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
        "robot_states": rng.uniform(-0.9, 0.9, 9),
    }


@pytest.fixture(scope="module")
def patched(adapter):
    pairs = [ContrastPair(Side(A, _observation(i)), Side(B, _observation(i)), f"episode {i}") for i in range(2)]
    config = FlowPatchConfig(sites=("resid", "kv"), singles=False, resamples=50)
    return pairs, flow_patch_contrast(adapter, pairs, [(i, 2 * i) for i in range(2)], config), config


def _chunk(adapter, observation, instruction, noise) -> np.ndarray:
    return adapter.chunk_rows([converted_observation(adapter, observation)], [instruction], noise)[0].numpy()


def test_every_run_of_a_frame_shares_the_noise_its_rollout_plans_from(adapter, patched) -> None:
    """The clean B chunk's executed actions are what the episode's actor plans at that step."""
    pairs, result, _ = patched
    for i, pair in enumerate(pairs):
        actor = adapter.episode_actor()
        actor.seed_episode(i)  # config.seed 0 + episode i
        actor.plans = (2 * i) // 2  # step 2i of an episode that executes two actions per plan
        executed = np.stack([actor.act(pair.b.observation, B) for _ in range(2)])
        np.testing.assert_allclose(result.chunk_b[i, :2], executed, atol=1e-5)
        assert np.abs(result.chunk_a[i] - result.chunk_b[i]).max() > 1e-4  # the prompts differ in the chunk


def test_patching_the_action_experts_last_residual_at_every_step_gives_as_chunk(patched) -> None:
    _, result, config = patched
    action = result.experts["action"]
    s, l, c = action["sites"].index("resid"), action["layers"].index(1), action["columns"].index("steps")
    np.testing.assert_allclose(action["chunks"][s, l, c], result.chunk_a, atol=1e-5)
    cells = summarize_flow(result, config)["experts"]["action"]["cells"]
    assert cells["chunk"]["resid"][1][c]["mean"] == pytest.approx(1.0, abs=1e-4)
    assert cells["translation"]["resid"][1][c]["mean"] == pytest.approx(1.0, abs=1e-3)


def test_the_knowledge_experts_last_residual_is_read_by_nothing(patched) -> None:
    """The action expert reads keys and values; after the last block nothing reads the prefix."""
    _, result, config = patched
    knowledge = result.experts["knowledge"]
    s, l = knowledge["sites"].index("resid"), knowledge["layers"].index(1)
    np.testing.assert_allclose(knowledge["chunks"][s, l, 0], result.chunk_b, atol=1e-6)
    cells = summarize_flow(result, config)["experts"]["knowledge"]["cells"]
    assert cells["chunk"]["resid"][1][0]["mean"] == pytest.approx(0.0, abs=1e-6)


def test_a_kv_patch_is_a_plain_hook_on_the_key_and_value_projections(adapter, patched) -> None:
    pairs, result, _ = patched
    pair, noise = pairs[0], frame_noise(adapter, 0, 0)
    attention = adapter.module.get_submodule(f"{KNOWLEDGE}.0.self_attn")
    keys, values = [], []
    with plain_hook(attention.k_proj, recorder(keys)), plain_hook(attention.v_proj, recorder(values)):
        _chunk(adapter, pair.a.observation, A, noise)
    prefix = keys[0].shape[1]
    swap = lambda source: lambda out: source[0] if out.shape[1] == prefix else None  # noqa: E731
    with plain_hook(attention.k_proj, swap(keys)), plain_hook(attention.v_proj, swap(values)):
        expected = _chunk(adapter, pair.b.observation, B, noise)
    knowledge = result.experts["knowledge"]
    s, l, c = knowledge["sites"].index("kv"), knowledge["layers"].index(0), knowledge["columns"].index("prefix")
    np.testing.assert_allclose(knowledge["chunks"][s, l, c, 0], expected, atol=1e-5)
    assert np.abs(expected - result.chunk_b[0]).max() > 1e-4


def test_prompts_of_other_lengths_align_by_kind() -> None:
    a = ["image"] * 2 + ["instruction"] * 4 + ["state"] * 2 + ["instruction"]
    b = ["image"] * 2 + ["instruction"] * 3 + ["state"] * 2 + ["instruction"]
    columns = {c.label: c for c in prefix_columns(a, b, singles=True)}
    assert columns["image"].b == columns["image"].a == (0, 1)
    assert columns["state"].b == (5, 6) and columns["state"].a == (6, 7)
    assert columns["instruction"].b == (2, 3, 4, 7) and columns["instruction"].a == (3, 4, 5, 8)
    assert [c.label for c in denoise_columns(2, 2)] == ["steps", "s1", "s2", "a0", "a1"]


def test_directions_are_as_mean_minus_bs_during_denoising(adapter, patched) -> None:
    pairs, result, _ = patched
    site = Site("resid", 0, "action")
    means = []
    for i, pair in enumerate(pairs):
        noise = frame_noise(adapter, i, 2 * i)
        sides = []
        for instruction, observation in ((A, pair.a.observation), (B, pair.b.observation)):
            with capture(adapter, [site], positions="all", phase="every_step") as cap:
                _chunk(adapter, observation, instruction, noise)
            sides.append(torch.cat([r.value[0] for r in cap.records]).mean(0))
        means.append(sides[0] - sides[1])
    np.testing.assert_allclose(result.directions[0], torch.stack(means).mean(0).numpy(), atol=1e-5)


def test_a_vector_in_a_denoising_window_acts_at_those_steps_and_chunk_positions(adapter) -> None:
    observation, noise = _observation(5), frame_noise(adapter, 5, 0)
    site, vector = Site("resid", 0, "action"), torch.randn(32, generator=torch.Generator().manual_seed(3))
    with capture(adapter, [site], positions="all", phase="every_step") as plain:
        _chunk(adapter, observation, A, noise)
    steer = VectorAdd(0, vector, 2.0, positions="action", group="action", window=DenoisingWindow((2,), (1,)))
    with steer.apply(adapter), capture(adapter, [site], positions="all", phase="every_step") as steered:
        _chunk(adapter, observation, A, noise)
    before, after = [[r.value[0] for r in cap.records] for cap in (plain, steered)]
    torch.testing.assert_close(after[0], before[0], rtol=0, atol=0)  # step 1: untouched
    delta = after[1] - before[1]  # step 2: only chunk position 1 moved, by 2 x the vector
    torch.testing.assert_close(delta[1], 2.0 * vector, rtol=0, atol=1e-5)
    assert float(delta[[0, 2, 3]].abs().max()) == 0.0


def test_steps_parse_all_first_k_and_sets_and_refuse_the_rest() -> None:
    assert parse_steps("all") is None and parse_steps(None) is None
    assert parse_steps("first:3", 10) == (1, 2, 3)
    assert parse_steps([4, 2, 2], 10) == (2, 4)
    for bad in ("first:0", "some", [], [0], ["1"]):
        with pytest.raises(VlaSteerError, match="steps"):
            parse_steps(bad, 10)
    with pytest.raises(VlaSteerError, match=r"1\.\.10"):
        parse_steps([11], 10)


def test_denoising_features_are_the_mean_of_each_steps_chunk(adapter) -> None:
    class Frame:
        def __init__(self, episode: int) -> None:
            self.episode, self.step, self.instruction, self.observation = episode, 0, A, _observation(episode)

    frames = [Frame(0), Frame(1)]
    features = denoising_features(adapter, frames, [1], seed=0, batch_size=2)
    assert features.shape == (2, 1, len(DENOISING_POOLS), 32)
    with capture(adapter, [Site("resid", 1, "action")], positions="all", phase="every_step") as cap:
        _chunk(adapter, frames[1].observation, A, frame_noise(adapter, 1, 0))
    steps = torch.stack([r.value[0].mean(0) for r in cap.records])
    expected = torch.stack([steps.mean(0), steps[0], steps[-1]]).numpy()
    np.testing.assert_allclose(features[1, 0], expected, atol=1e-5)


def test_a_policy_without_an_action_expert_is_refused(adapter) -> None:
    with pytest.raises(PatchingError, match="sites"):
        FlowPatchConfig(sites=("nope",)).check(adapter)
    with pytest.raises(PatchingError, match="layers 0..1"):
        FlowPatchConfig(layers=[5]).check(adapter)


def test_injected_keys_and_values_at_every_layer_plan_the_sources_chunk(adapter) -> None:
    """Same observation, two instructions of one length: with the source's keys and values at every
    layer's instruction positions, the whole prefix cache is the source's, so the plan is too."""
    from interp.prompt_tests import ROW_KEY, Condition, PlanningInjectionPolicy, PromptTestConfig, RowTag

    source, scene = "open the top drawer of the cabinet", "close the top drawer of the cabinet"
    observation = _observation(7)
    policy = PlanningInjectionPolicy(
        adapter, PromptTestConfig(["open_drawer"], site="kv").inject_sites(2), "instruction"
    )
    own = RowTag(Condition("open_drawer", "own"), 0, 0)
    inject = RowTag(Condition("close_drawer", "inject", "open_drawer"), 0, 0)

    def plan(tag, instruction):
        torch.manual_seed(0)
        return np.stack(policy.plan({**observation, ROW_KEY: tag}, instruction))

    recorded = plan(own, source)
    injected = plan(inject, scene)
    torch.manual_seed(0)
    plain = np.stack(adapter.plan(observation, scene))
    np.testing.assert_allclose(injected, recorded, atol=1e-5)
    assert np.abs(plain - recorded).max() > 1e-4  # the scene's own prompt plans otherwise
    assert policy.replaced[inject.condition][0] == policy.replaced[inject.condition][1]


def test_the_files_hold_both_experts_maps_and_their_heatmaps(patched, tmp_path) -> None:
    import json

    from PIL import Image

    from interp.flow_patching import write_flow_patching

    _, result, config = patched
    write_flow_patching(result, config, tmp_path)
    report = json.loads((tmp_path / "patching.json").read_text())
    assert list(report["experts"]) == ["knowledge", "action"]
    action = report["experts"]["action"]
    assert action["columns"] == ["steps", "s1", "s2", "s3", "a0", "a1", "a2", "a3"]
    assert len(action["cells"]["translation"]["kv"]) == 2  # layers
    assert report["bootstrap"]["groups"] == 2 and report["observations"] == 2
    for name in ("patching.png", "patching_action.png"):
        assert Image.open(tmp_path / name).size[0] > 100
