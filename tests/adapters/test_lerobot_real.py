"""PI05Adapter and SmolVLAAdapter on lerobot 0.6.1's own PI05Policy and SmolVLAPolicy, built at tiny
sizes with random weights and local tokenizers (nothing downloaded). They run where lerobot is
installed: `make test-profile-lerobot-0.6.1` (profiles/lerobot-0.6.1.in); elsewhere they skip."""

from __future__ import annotations

import importlib.util
import os
from dataclasses import replace

import pytest

if importlib.util.find_spec("lerobot") is None:
    pytest.skip("lerobot is not installed; `make test-profile-lerobot-0.6.1` runs these tests", allow_module_level=True)

os.environ.setdefault("HF_HUB_OFFLINE", "1")
from interp.adapters import lerobot_compat  # noqa: E402

lerobot_compat.install()

import numpy as np  # noqa: E402
import torch  # noqa: E402
from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.pi05.configuration_pi05 import PI05Config  # noqa: E402
from lerobot.policies.pi05.modeling_pi05 import PI05Policy  # noqa: E402
from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors  # noqa: E402
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig  # noqa: E402
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy  # noqa: E402
from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors  # noqa: E402
from transformers import (  # noqa: E402
    PreTrainedTokenizerFast,
    SmolVLMConfig,
    SmolVLMImageProcessor,
    SmolVLMProcessor,
    SmolVLMVideoProcessor,
)

from interp.adapters import PI05Adapter, SmolVLAAdapter  # noqa: E402
from interp.denoising import frame_noise  # noqa: E402
from interp.flow_patching import FlowPatchConfig, flow_patch_contrast, prepare_frame  # noqa: E402
from interp.hooks import Site, add_vector, capture  # noqa: E402
from interp.hooks import plain_hook as manual_hook  # noqa: E402
from interp.hooks import recorder as _recorder  # noqa: E402
from interp.interventions import DenoisingWindow, VectorAdd  # noqa: E402
from interp.patching import ContrastPair, Side  # noqa: E402
from interp.prompt_tests import ROW_KEY, Condition, PlanningInjectionPolicy, PromptTestConfig, RowTag  # noqa: E402
from steering.vectors import vectors_from_frames  # noqa: E402

VOCAB, CAM, STATE_DIM, ACTION_DIM, CHUNK, STEPS = 400, "observation.images.cam", 6, 7, 4, 3
TASK = "open the drawer"
SMOL_SPECIALS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}
FEATURES = dict(
    output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    chunk_size=CHUNK,
    n_action_steps=CHUNK,
    device="cpu",
    push_to_hub=False,
)


def _inputs(size: int) -> dict:
    return {
        CAM: PolicyFeature(FeatureType.VISUAL, (3, size, size)),
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
    }


def _stats(dim: int) -> dict:
    """Identity normalisation (mean 0, std 1, quantiles at -1 / 1): a normalised value is the raw one."""
    ones = torch.ones(dim)
    return {"mean": 0 * ones, "std": ones, "min": -ones, "max": ones, "q01": -ones, "q99": ones}


STATS = {"observation.state": _stats(STATE_DIM), "action": _stats(ACTION_DIM)}


def _observation(size: int) -> dict:
    g = torch.Generator().manual_seed(1)
    return {
        CAM: torch.rand(3, size, size, generator=g),
        "observation.state": torch.rand(STATE_DIM, generator=g) * 1.8 - 0.9,
    }


def _tokenizer(make_tokenizer, *extra: str):
    tokenizer = make_tokenizer(VOCAB, ("<pad>", *extra, *(str(i) for i in range(256))))
    tokenizer.pad_token = "<pad>"
    return tokenizer


class Built:
    """One policy, its processors and the adapter on it; ``act`` starts a fresh chunk from seed 0."""

    def __init__(self, adapter_class, policy, pre, post, tokenizer, size: int) -> None:
        self.policy, self.pre, self.post, self.size = policy.eval(), pre, post, size
        self.adapter = adapter_class(policy, tokenizer, preprocessor=pre, postprocessor=post)
        self.observation = _observation(size)

    def act(self, task: str = TASK) -> np.ndarray:
        self.adapter.reset()  # the adapter's queue of planned actions, and the policy's
        torch.manual_seed(0)
        return self.adapter.act(self.observation, task)

    def batch(self, task: str = TASK) -> dict:
        return self.pre({**self.observation, "task": [task]})


@pytest.fixture(scope="module")
def pi05(make_tokenizer) -> Built:
    config = PI05Config(
        input_features=_inputs(56),
        image_resolution=(56, 56),
        tokenizer_max_length=32,
        num_inference_steps=STEPS,
        dtype="float32",
        **FEATURES,
    )
    torch.manual_seed(0)
    with lerobot_compat.tiny_pi05(width=64, expert_width=32, depth=2, vocab_size=VOCAB, patch_size=14):
        policy = PI05Policy(config)
    tokenizer = _tokenizer(make_tokenizer)
    with lerobot_compat.paligemma_tokenizer(tokenizer):
        pre, post = make_pi05_pre_post_processors(config, dataset_stats=STATS)
    return Built(PI05Adapter, policy, pre, post, tokenizer, 56)


@pytest.fixture(scope="module")
def smolvla(make_tokenizer, tmp_path_factory) -> Built:
    """SmolVLA needs only a local VLM directory (config, tokenizer, processor) and load_vlm_weights=False."""
    words = _tokenizer(make_tokenizer, *SMOL_SPECIALS.values())
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=words.backend_tokenizer,
        bos_token="<s>",
        eos_token="</s>",
        unk_token="<unk>",
        pad_token="<pad>",
        extra_special_tokens=SMOL_SPECIALS,
    )
    vlm_dir = tmp_path_factory.mktemp("smolvlm")
    SmolVLMConfig(
        text_config=dict(
            model_type="llama",
            hidden_size=64,
            intermediate_size=128,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=16,
            vocab_size=VOCAB,
            pad_token_id=tokenizer.pad_token_id,
            tie_word_embeddings=False,
        ),
        vision_config=dict(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=1,
            num_attention_heads=2,
            image_size=32,
            patch_size=8,
        ),
        scale_factor=2,
        image_token_id=tokenizer.convert_tokens_to_ids("<image>"),
        tie_word_embeddings=False,
    ).save_pretrained(vlm_dir)
    image_processor = SmolVLMImageProcessor(
        do_resize=False, do_image_splitting=False, size={"longest_edge": 32}, max_image_size={"longest_edge": 32}
    )
    SmolVLMProcessor(
        image_processor=image_processor, tokenizer=tokenizer, video_processor=SmolVLMVideoProcessor(), image_seq_len=4
    ).save_pretrained(vlm_dir)
    config = SmolVLAConfig(
        input_features=_inputs(32),
        vlm_model_name=str(vlm_dir),
        load_vlm_weights=False,
        resize_imgs_with_padding=(32, 32),
        num_steps=STEPS,
        **FEATURES,
    )
    torch.manual_seed(0)
    policy = SmolVLAPolicy(config)
    pre, post = make_smolvla_pre_post_processors(config, dataset_stats=STATS)
    return Built(SmolVLAAdapter, policy, pre, post, tokenizer, 32)


def _layers(built: Built, group: str) -> torch.nn.ModuleList:
    return built.policy.get_submodule(built.adapter.group(group).layers_path)


def _site_module(built: Built, site: Site) -> torch.nn.Module:
    block = _layers(built, site.group)[site.layer]
    return block.mlp.down_proj if site.kind == "ffn" else block


N_IMAGE = {"pi05": (56 // 14) ** 2, "smolvla": (32 // 8) ** 2 // 2**2}  # SigLIP patches; SmolVLM pixel-shuffles by 2


def _expected_positions(which: str, built: Built, kind: str) -> list[int]:
    """Prefix positions of ``kind``, counted from the tokenizer's own output (not the adapter's masks)."""
    tok, n_image = built.adapter.tokenizer, N_IMAGE[which]
    if which == "smolvla":
        n_text = len(tok(f"{TASK}\n")["input_ids"])
        return list(range(n_image, n_image + n_text))
    head = len(tok(f"Task: {TASK}, State: ")["input_ids"])
    n_prompt = len(tok(built.batch()["task"][0])["input_ids"])
    state = list(range(n_image + head, n_image + head + STATE_DIM))
    if kind == "state":
        return state
    return [i for i in range(n_image, n_image + n_prompt) if i not in state]


GROUPS = {
    "pi05": {
        "knowledge": ("model.paligemma_with_expert.paligemma.model.language_model.layers", 64),
        "action": ("model.paligemma_with_expert.gemma_expert.model.layers", 32),
    },
    "smolvla": {
        "vlm": ("model.vlm_with_expert.vlm.model.text_model.layers", 64),
        "expert": ("model.vlm_with_expert.lm_expert.layers", 48),
    },
}
BOTH = pytest.mark.parametrize("which", ["pi05", "smolvla"])


@BOTH
def test_both_experts_are_layer_groups(request, which) -> None:
    built = request.getfixturevalue(which)
    adapter = built.adapter
    assert list(adapter.layer_groups) == list(GROUPS[which])
    for group, (path, width) in GROUPS[which].items():
        spec = adapter.layer_groups[group]
        down = built.policy.get_submodule(f"{path}.0.mlp.down_proj")
        assert (spec.layers_path, spec.n_layers, spec.d_model, spec.d_ffn) == (path, 2, width, down.in_features)
        for layer in range(2):
            assert adapter.block(layer, group) is built.policy.get_submodule(f"{path}.{layer}")
            assert adapter.down_proj(layer, group) is built.policy.get_submodule(f"{path}.{layer}.mlp.down_proj")


@BOTH
def test_value_vectors_of_the_knowledge_expert(request, which) -> None:
    """Row i of the value-vector matrix is what FFN neuron i adds: down_proj(a) == a @ V."""
    adapter = request.getfixturevalue(which).adapter
    for layer in range(adapter.n_layers):
        vectors, down = adapter.value_vector_matrix(layer), adapter.down_proj(layer)
        assert vectors.shape == (adapter.d_ffn, adapter.d_model)
        activation = torch.randn(5, adapter.d_ffn, generator=torch.Generator().manual_seed(layer))
        with torch.no_grad():
            torch.testing.assert_close(down(activation), activation @ vectors)


@BOTH
def test_act_is_select_action_between_the_processors(request, which) -> None:
    built = request.getfixturevalue(which)
    action = built.act()
    built.policy.reset()
    torch.manual_seed(0)
    with torch.no_grad():
        expected = built.post(built.policy.select_action(built.batch()))
    assert action.shape == (ACTION_DIM,)
    np.testing.assert_allclose(action, expected[0].numpy(), rtol=0, atol=1e-6)


@BOTH
def test_act_executes_lerobots_action_queue_and_each_episode_keeps_its_own(request, which) -> None:
    """n_action_steps = CHUNK: the adapter's acts are select_action's sequence (a new chunk after CHUNK
    steps); episodes side by side (episode_actor, as in a lockstep batch) each act as alone, their
    flow noise drawn from their own episode seed."""
    built, steps = request.getfixturevalue(which), CHUNK + 2
    built.adapter.reset()
    torch.manual_seed(0)
    acted = [built.adapter.act(built.observation, TASK) for _ in range(steps)]
    built.policy.reset()
    torch.manual_seed(0)
    with torch.no_grad():
        expected = [built.post(built.policy.select_action(built.batch()))[0].numpy() for _ in range(steps)]
    np.testing.assert_allclose(np.array(acted), np.array(expected), rtol=0, atol=1e-6)

    def actor(seed: int):
        episode = built.adapter.episode_actor()
        episode.seed_episode(seed)
        return episode

    alone = {}
    for seed in (1, 2):
        episode = actor(seed)
        alone[seed] = [episode.act(built.observation, TASK) for _ in range(steps)]
    first, second = actor(1), actor(2)
    together = [(first.act(built.observation, TASK), second.act(built.observation, TASK)) for _ in range(steps)]
    np.testing.assert_array_equal(np.array([a for a, _ in together]), np.array(alone[1]))
    np.testing.assert_array_equal(np.array([b for _, b in together]), np.array(alone[2]))
    assert not np.allclose(alone[1], alone[2])


@BOTH
def test_episodes_that_plan_together_plan_as_alone(request, which) -> None:
    """plan_together refills two episodes' queues with one predict_action_chunk call (lerobot's
    ``noise`` keyword carrying each row's own draw): each row's chunk is its episode's plan alone."""
    built = request.getfixturevalue(which)
    adapter = built.adapter
    other = {**built.observation, "observation.state": built.observation["observation.state"].flip(0)}
    observations, tasks = [built.observation, other], [TASK, "close the drawer slowly"]

    def episodes():
        made = [adapter.episode_actor() for _ in tasks]
        for seed, episode in enumerate(made, start=3):
            episode.seed_episode(seed)
        return made

    alone = [[e.act(o, t) for _ in range(CHUNK)] for e, o, t in zip(episodes(), observations, tasks)]
    calls: list[int] = []
    chunk_fn = built.policy.predict_action_chunk

    def counted(batch, **kwargs):
        calls.append(int(kwargs["noise"].shape[0]))
        return chunk_fn(batch, **kwargs)

    built.policy.predict_action_chunk = counted
    try:
        assert adapter.can_plan_together
        together = episodes()
        adapter.plan_together(together, observations, tasks)
    finally:
        del built.policy.predict_action_chunk
    planned = [[e.act(o, t) for _ in range(CHUNK)] for e, o, t in zip(together, observations, tasks)]
    assert calls == [2]
    np.testing.assert_allclose(np.array(planned), np.array(alone), rtol=0, atol=1e-5)
    assert not np.allclose(alone[0], alone[1])


def test_pi05_prefix_is_lerobots(pi05) -> None:
    policy, batch = pi05.policy, pi05.batch()
    images, image_masks = policy._preprocess_images(batch)
    tokens, masks = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    with torch.no_grad():
        embeds, pad, _ = policy.model.embed_prefix(images, image_masks, tokens, masks)
        inputs = pi05.adapter.build_inputs(TASK, {"pixel_values": images[0][0], "state": batch["observation.state"][0]})
    torch.testing.assert_close(inputs.inputs_embeds[0], embeds[0][pad[0]])
    assert inputs.input_ids[0, N_IMAGE["pi05"] :].tolist() == tokens[0][masks[0]].tolist()
    assert inputs.positions("state").tolist() == _expected_positions("pi05", pi05, "state")


def test_smolvla_prefix_is_lerobots(smolvla) -> None:
    policy, batch = smolvla.policy, smolvla.batch()
    images, image_masks = policy.prepare_images(batch)
    tokens, masks = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    with torch.no_grad():
        state = policy.prepare_state(batch)
        embeds, pad, _ = policy.model.embed_prefix(images, image_masks, tokens, masks, state=state)
        observation = {"pixel_values": images[0][0], "state": batch["observation.state"][0]}
        inputs = smolvla.adapter.build_inputs(TASK, observation)
    torch.testing.assert_close(inputs.inputs_embeds[0], embeds[0][pad[0]])
    assert inputs.positions("instruction").tolist() == _expected_positions("smolvla", smolvla, "instruction")
    assert inputs.positions("state").tolist() == [inputs.seq_len - 1]


#: (site in the knowledge expert's prefix, named positions) per policy. SmolVLA's layers run in
#: parts inside lerobot's joint forward, so there the FFN input is the site that fires.
PREFIX_SITE = {"pi05": (Site("resid", 1, "knowledge"), "state"), "smolvla": (Site("ffn", 1, "vlm"), "instruction")}
ACTION_SITE = {"pi05": Site("resid", 1, "action"), "smolvla": Site("ffn", 1, "expert")}


@BOTH
def test_capture_at_prefix_positions_inside_act(request, which) -> None:
    built = request.getfixturevalue(which)
    site, kind = PREFIX_SITE[which]
    manual: list[torch.Tensor] = []
    with (
        capture(built.adapter, [site], positions=kind) as cap,
        manual_hook(_site_module(built, site), _recorder(manual), on_input=site.kind == "ffn"),
    ):
        built.act()
    positions = _expected_positions(which, built, kind)
    (record,) = cap.records
    assert (record.info.phase, record.info.step) == ("prefill", 0) and len(manual) == 1
    assert record.positions.tolist() == positions
    torch.testing.assert_close(record.value, manual[0][:, positions])


@BOTH
def test_hook_phases_across_the_denoising_loop(request, which) -> None:
    built = request.getfixturevalue(which)
    prefix_site, action_site = PREFIX_SITE[which][0], ACTION_SITE[which]
    manual: list[torch.Tensor] = []
    with (
        capture(built.adapter, [prefix_site, action_site], positions="all", phase="every_step") as every,
        capture(built.adapter, [action_site], positions="action", phase="every_step") as chunk,
        capture(built.adapter, [action_site], positions="all", phase="prefill") as prefill_only,
        manual_hook(_site_module(built, action_site), _recorder(manual), on_input=action_site.kind == "ffn"),
    ):
        built.act()
    prefix_len = built.adapter.last_inputs.seq_len
    assert [(r.info.phase, r.info.step) for r in every.for_site(prefix_site)] == [("prefill", 0)]
    denoising = every.for_site(action_site)
    assert [(r.info.phase, r.info.step, r.info.offset) for r in denoising] == [
        ("decode", k, prefix_len) for k in range(1, STEPS + 1)
    ]
    assert len(manual) == STEPS
    for record, value in zip(denoising, manual):
        torch.testing.assert_close(record.value, value)
    assert [r.positions.tolist() for r in chunk.records] == [list(range(prefix_len, prefix_len + CHUNK))] * STEPS
    assert prefill_only.records == []  # denoising steps read the prefix from the cache: never a prefill


def _shift(positions: list[int] | None, delta: torch.Tensor):
    def edit(activation: torch.Tensor) -> torch.Tensor:
        new = activation.clone()
        if positions is None:
            new += delta
        else:
            new[:, positions] += delta
        return new

    return edit


@pytest.mark.parametrize(
    "which, where", [("pi05", "prefix"), ("pi05", "action"), ("smolvla", "prefix"), ("smolvla", "action")]
)
def test_steering_changes_the_action_as_a_manual_hook_does(request, which, where) -> None:
    built = request.getfixturevalue(which)
    if where == "prefix":  # layer 0: the action expert reads each knowledge layer's keys and values, so
        # the residual after the LAST knowledge layer never reaches it (only the unused prefix output)
        site, positions, phase = replace(PREFIX_SITE[which][0], layer=0), "instruction", "prefill"
        manual_positions = _expected_positions(which, built, "instruction")
    else:
        site, positions, phase, manual_positions = ACTION_SITE[which], "action", "every_step", None
    spec = built.adapter.group(site.group)
    width = spec.d_ffn if site.kind == "ffn" else spec.d_model
    vector = torch.randn(width, generator=torch.Generator().manual_seed(7)) * 4.0
    baseline = built.act()
    with add_vector(built.adapter, site, vector, positions=positions, phase=phase):
        steered = built.act()
    with manual_hook(_site_module(built, site), _shift(manual_positions, vector), on_input=site.kind == "ffn"):
        expected = built.act()
    assert np.abs(steered - baseline).max() > 1e-3
    np.testing.assert_allclose(steered, expected, rtol=0, atol=1e-6)
    np.testing.assert_allclose(built.act(), baseline, rtol=0, atol=1e-6)  # every hook removed on exit


def test_smolvla_runs_its_layers_in_parts(smolvla) -> None:
    """lerobot's SmolVLMWithExpertModel calls each layer's norms, projections and MLP itself, never
    the layer: inside act only ``ffn`` sites fire (docs of interp.adapters.lerobot)."""
    blocks, downs = [], []
    with (
        manual_hook(smolvla.adapter.block(0), _recorder(blocks)),
        manual_hook(smolvla.adapter.down_proj(0), _recorder(downs), on_input=True),
    ):
        smolvla.act()
    assert blocks == [] and len(downs) == 1


# ---- both experts of lerobot's PI05Policy: chunks, patching, denoising windows, KV injection ----------
OTHER_TASK = "close the drawer"  # as many tokens as TASK


def _chunk(built: Built, task: str, noise: torch.Tensor) -> np.ndarray:
    return built.adapter.chunk_rows([built.observation], [task], noise)[0].numpy()


def test_pi05_chunk_rows_is_predict_action_chunk_from_the_noise_given(pi05) -> None:
    noise = torch.randn(1, CHUNK, pi05.policy.config.max_action_dim, generator=torch.Generator().manual_seed(3))
    expected = pi05.policy.predict_action_chunk(pi05.batch(), noise=noise)[0].numpy()
    np.testing.assert_allclose(_chunk(pi05, TASK, noise), expected, rtol=0, atol=1e-6)
    assert pi05.adapter.denoise_steps == STEPS and pi05.adapter.chunk_size == CHUNK


def test_pi05_flow_patching_matches_the_clean_runs_and_a_plain_kv_hook(pi05) -> None:

    adapter = pi05.adapter
    pair = ContrastPair(Side(TASK, pi05.observation), Side(OTHER_TASK, pi05.observation), "episode 0")
    result = flow_patch_contrast(adapter, [pair], [(0, 0)], FlowPatchConfig(sites=("resid", "kv"), singles=False))
    action, knowledge = result.experts["action"], result.experts["knowledge"]
    steps = action["columns"].index("steps")
    np.testing.assert_allclose(action["chunks"][0, 1, steps, 0], result.chunk_a[0], atol=1e-5)  # last resid: A's
    attention = _layers(pi05, "knowledge")[0].self_attn
    noise = frame_noise(adapter, 0, 0)
    keys, values = [], []
    with manual_hook(attention.k_proj, _recorder(keys)), manual_hook(attention.v_proj, _recorder(values)):
        _chunk(pi05, TASK, noise)
    prefix = keys[0].shape[1]
    swap = lambda source: lambda out: source[0] if out.shape[1] == prefix else None  # noqa: E731
    with manual_hook(attention.k_proj, swap(keys)), manual_hook(attention.v_proj, swap(values)):
        expected = _chunk(pi05, OTHER_TASK, noise)
    column = knowledge["columns"].index("prefix")
    np.testing.assert_allclose(knowledge["chunks"][1, 0, column, 0], expected, atol=1e-5)
    assert np.abs(result.chunk_a - result.chunk_b).max() > 1e-4


def test_pi05_a_vector_in_a_denoising_window_acts_there_only(pi05) -> None:

    site = ACTION_SITE["pi05"]
    vector = torch.randn(pi05.adapter.group("action").d_model, generator=torch.Generator().manual_seed(5))
    noise = torch.randn(1, CHUNK, pi05.policy.config.max_action_dim, generator=torch.Generator().manual_seed(4))
    with capture(pi05.adapter, [site], positions="all", phase="every_step") as plain:
        _chunk(pi05, TASK, noise)
    steer = VectorAdd(site.layer, vector, 2.0, positions="action", group="action", window=DenoisingWindow((2,), (1,)))
    with steer.apply(pi05.adapter), capture(pi05.adapter, [site], positions="all", phase="every_step") as steered:
        _chunk(pi05, TASK, noise)
    before, after = [[r.value[0] for r in cap.records] for cap in (plain, steered)]
    torch.testing.assert_close(after[0], before[0], rtol=0, atol=0)
    delta = after[1] - before[1]
    torch.testing.assert_close(delta[1], 2.0 * vector, rtol=0, atol=1e-5)
    assert float(delta[[0, 2, 3]].abs().max()) == 0.0


def test_pi05_injected_keys_and_values_plan_the_sources_chunk(pi05) -> None:

    sites = PromptTestConfig(["open_drawer"], site="kv").inject_sites(pi05.adapter.n_layers)
    policy = PlanningInjectionPolicy(pi05.adapter, sites, "instruction")
    own = RowTag(Condition("open_drawer", "own"), 0, 0)
    inject = RowTag(Condition("close_drawer", "inject", "open_drawer"), 0, 0)

    def plan(tag, task):
        torch.manual_seed(0)
        return np.stack(policy.plan({**pi05.observation, ROW_KEY: tag}, task))

    recorded = plan(own, TASK)
    np.testing.assert_allclose(plan(inject, OTHER_TASK), recorded, atol=1e-5)
    torch.manual_seed(0)
    assert np.abs(np.stack(pi05.adapter.plan(pi05.observation, OTHER_TASK)) - recorded).max() > 1e-4


def test_pi05_action_expert_directions_share_the_noise_of_both_sides(pi05) -> None:
    adapter = pi05.adapter
    frames = lambda task: [[(task, pi05.observation)]]  # noqa: E731  one episode of one frame
    same = vectors_from_frames(adapter, frames(TASK), frames(TASK), "none", 1, {}, expert="action")
    assert not np.any(same.methods["residual"].direction)  # the same noise: identical runs
    vectors = vectors_from_frames(adapter, frames(TASK), frames(OTHER_TASK), "task", 1, {}, expert="action")
    site = Site("resid", 1, "action")
    pair = ContrastPair(Side(TASK, pi05.observation), Side(OTHER_TASK, pi05.observation))
    expected = prepare_frame(adapter, pair, frame_noise(adapter, 0, 0), [site]).difference[site].numpy()
    np.testing.assert_allclose(vectors.methods["residual"].direction, expected, rtol=1e-4, atol=1e-6)
    assert vectors.metadata["expert"] == "action" and expected.shape == (adapter.group("action").d_model,)
