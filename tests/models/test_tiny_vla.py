"""TinyVLA: module layout, position masks, KV-cache decoding, persistence and its errors."""

from __future__ import annotations

import json
import shutil
from contextlib import nullcontext

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from interp.models.tiny_vla import MODEL_FILES, TinyVLA, load_base_lm, save_base_lm
from vla_steer.errors import ModelError

from .conftest import fake_obs

INSTR = "put the bowl on the plate quickly, lifting it high"


def test_llama_layout_and_untied_head(small_vla):
    lm = small_vla.language_model
    assert type(lm).__name__ == "LlamaForCausalLM"
    mlp = lm.model.layers[1].mlp
    assert {"gate_proj", "up_proj", "down_proj"} <= {n for n, _ in mlp.named_children()}
    assert type(lm.model.norm).__name__ == "LlamaRMSNorm"
    assert lm.lm_head.weight.data_ptr() != lm.model.embed_tokens.weight.data_ptr()


def test_position_masks_count_each_segment(small_vla, tokenizer):
    cfg = small_vla.config
    n_words = len(tokenizer(INSTR)["input_ids"]) - 1  # without <s>
    action = np.array([0.3, -0.2, 0.9, 0, 0, 0, 1.0])
    inputs = small_vla.build_inputs(fake_obs(0), INSTR, action)
    counts = {k: int(v.sum()) for k, v in inputs.masks.items()}
    assert counts == {"image": cfg.n_image_tokens, "instruction": n_words, "state": 1, "action": 7}
    seq = inputs.inputs_embeds.shape[1]
    assert seq == cfg.n_image_tokens + 1 + n_words + 1 + 7
    covered = torch.stack(list(inputs.masks.values())).sum(0)
    assert covered.max() == 1 and int((covered == 0).sum()) == 1  # disjoint; only <s> is in none
    assert inputs.input_ids[0, cfg.n_image_tokens] == tokenizer.bos_token_id
    ids = inputs.input_ids[0]
    assert torch.all(ids[inputs.masks["image"]] == -1) and torch.all(ids[inputs.masks["state"]] == -1)
    np.testing.assert_array_equal(ids[inputs.masks["action"]].numpy(), small_vla.action_to_ids(action[None])[0])
    prefill = small_vla.build_inputs(fake_obs(0), INSTR)
    assert int(prefill.masks["action"].sum()) == 0 and prefill.inputs_embeds.shape[1] == seq - 7


def _full_recompute_decode(model: TinyVLA, obs: dict, instruction: str) -> list[int]:
    """Reference decode: the whole sequence through the LlamaForCausalLM at every step, no cache."""
    inputs = model.build_inputs(obs, instruction)
    embeds, first = inputs.inputs_embeds, model.bins.first_id
    tokens = []
    with torch.no_grad():
        for _ in range(7):
            logits = model.language_model(inputs_embeds=embeds, use_cache=False).logits[0, -1]
            token = int(torch.argmax(logits[first:])) + first
            tokens.append(token)
            embeds = torch.cat([embeds, model.language_model.get_input_embeddings()(torch.tensor([[token]]))], 1)
    return tokens


def test_kv_cache_decode_equals_full_recompute(small_vla):
    for seed in range(4):
        obs = fake_obs(seed)
        embeds, mask, _, _ = small_vla._prefix_for([obs], [INSTR])
        expected = _full_recompute_decode(small_vla, obs, INSTR)
        for speculate in (False, True):
            cached = small_vla.decode_action_ids(embeds, mask, use_cache=True, speculate=speculate)[0].tolist()
            assert cached == expected
        assert all(small_vla.bins.is_action_id(t) for t in cached)


def _count_passes(model, monkeypatch) -> list[int]:
    """The length of every decoder pass the model makes from now on (not a hook: hooks turn
    speculation off)."""
    lengths: list[int] = []
    original = model._decoder_pass

    def counted(embeds, *args, **kwargs):
        lengths.append(embeds.shape[1])
        return original(embeds, *args, **kwargs)

    monkeypatch.setattr(model, "_decoder_pass", counted)
    return lengths


def test_jacobi_decode_gives_the_loops_tokens_in_fewer_passes_and_steps_aside_for_hooks(monkeypatch):
    """On the shipped policy along a closed-loop episode: speculative decoding picks the tokens of
    the one-token-per-pass loop (here bitwise) in fewer passes (the first runs the prefix and
    six guessed tokens); batched rows with padding too (a batch itself decodes one token per pass).
    With a hook on the decoder, the passes are the loop's seven (prefill, six single-token steps),
    which is what hook phases describe."""
    from interp.adapters.tiny_vla import TinyVLAAdapter
    from interp.hooks import Site, capture
    from interp.models import checkpoint_path
    from rollouts.env import TabletopEnv

    model = TinyVLA.from_pretrained(checkpoint_path())
    adapter = TinyVLAAdapter(model)
    env = TabletopEnv("open_drawer", image_size=model.config.image_size)
    adapter.seed_episode(3)
    obs, _ = env.reset(seed=3)
    passes = _count_passes(model, monkeypatch)
    frames, guessed, unguessed = [], [], []
    for _ in range(12):
        embeds, mask, _, _ = model._prefix_for([obs], [env.instruction])
        loop = model.decode_action_ids(embeds, mask, speculate=False)
        del passes[:]
        assert torch.equal(model.decode_action_ids(embeds, mask), loop)  # guess: standing still
        unguessed.append(len(passes))
        del passes[:]
        action = adapter.act(obs, env.instruction)  # guess: its previous action
        np.testing.assert_array_equal(action, model.ids_to_action(loop.numpy())[0])
        assert passes[0] == embeds.shape[1] + 6 and len(passes) <= 7
        guessed.append(len(passes))
        frames.append(obs)
        obs, *_ = env.step(action)
    env.close()
    assert np.mean(guessed) <= 3.0 and np.mean(unguessed) < 7, (guessed, unguessed)
    instructions = [env.instruction, "turn off the stove quickly", "put the bowl on the plate"] * 4
    embeds, mask, _, _ = model._prefix_for(frames, instructions)  # rows of different lengths: padding
    assert not bool(mask.all())
    del passes[:]
    batched = model.decode_action_ids(embeds, mask)
    assert passes[0] == embeds.shape[1] + 6, "a batch speculates too (its rows settle together)"
    assert torch.equal(model.decode_action_ids(embeds, mask, speculate=False), batched)

    del passes[:]
    with capture(adapter, [Site("resid", 1)], positions="last", phase="every_step") as cap:
        hooked_action = adapter.act(frames[-1], env.instruction)
    assert len(passes) == 7 and [r.info.step for r in cap.records] == list(range(7))
    np.testing.assert_array_equal(hooked_action, adapter.act(frames[-1], env.instruction))


def test_prefill_and_position_wise_interventions_keep_speculation_with_the_prefill_pass_alone(monkeypatch):
    """A steering vector added at the prefill (the presets' phase), or at every pass, or neurons set at
    every pass, edit each position from that position alone, so the decoder runs the prefix by itself
    (the pass the hook acts on, exactly the loop's) and then speculates: the tokens are those of the
    one-token-per-pass loop under the same hook, in fewer passes; a capture of every pass (it records
    passes) gives back the loop's seven."""
    from interp.adapters.tiny_vla import TinyVLAAdapter
    from interp.hooks import Site, add_vector, capture, override_neurons
    from interp.models import checkpoint_path
    from rollouts.env import TabletopEnv

    model = TinyVLA.from_pretrained(checkpoint_path())
    adapter = TinyVLAAdapter(model)
    vector = torch.randn(adapter.d_model, generator=torch.Generator().manual_seed(0)) * 3
    interventions = {
        "prefill vector": lambda: add_vector(
            adapter, Site("resid", 0), vector, positions="instruction", phase="prefill"
        ),
        "vector at every pass": lambda: add_vector(adapter, Site("resid", 2), vector / 3, positions="all"),
        "neurons at every pass": lambda: override_neurons(adapter, {1: [3, 5, 7, 11], 2: [40, 41]}, 6.0),
    }
    env = TabletopEnv("stove_on", image_size=model.config.image_size)
    passes = _count_passes(model, monkeypatch)
    for name, intervention in interventions.items():
        obs, _ = env.reset(seed=1)
        adapter.seed_episode(1)
        counts = []
        for _ in range(6):
            with intervention():
                del passes[:]
                action = adapter.act(obs, env.instruction)
                prefix = adapter.last_inputs.seq_len
                assert passes[0] == prefix and passes[1] == 6, (name, passes)
                counts.append(len(passes))
                inputs = adapter.last_inputs
                loop = model.decode_action_ids(inputs.inputs_embeds, inputs.attention_mask, speculate=False)
                np.testing.assert_array_equal(action, model.ids_to_action(loop.numpy())[0], err_msg=name)
                with capture(adapter, [Site("resid", 1)], positions="last", phase="every_step"):
                    del passes[:]
                    np.testing.assert_array_equal(adapter.act(obs, env.instruction), action, err_msg=name)
                    assert passes == [prefix] + [1] * 6
            obs, *_ = env.step(action)
        assert np.mean(counts) < 7, (name, counts)
    env.close()


def test_batched_prediction_with_padding_equals_one_by_one(small_vla):
    obs = [fake_obs(s) for s in range(3)]
    instructions = ["turn on the stove", INSTR, "open the top drawer of the cabinet slowly"]
    batched = small_vla.predict_actions(obs, instructions)
    single = np.stack([small_vla.predict_action(o, i) for o, i in zip(obs, instructions)])
    np.testing.assert_allclose(batched, single, atol=1e-12)
    assert batched.shape == (3, 7) and np.all(np.abs(batched) <= 1.0)


def test_prediction_is_unnormalised_bin_centres(small_vla):
    action = small_vla.predict_action(fake_obs(5), INSTR)
    stats = small_vla.norm_stats
    normalised = 2 * (action - stats.action_q01) / (stats.action_q99 - stats.action_q01) - 1
    normalised[~stats.action_mask] = action[~stats.action_mask]
    centres = small_vla.bins.centers
    assert all(np.min(np.abs(centres - v)) < 1e-9 for v in normalised)


def test_save_load_round_trip_gives_identical_predictions(tmp_path, small_vla):
    small_vla.save_pretrained(tmp_path / "m", {"command": "test", "seed": 0})
    assert sorted(p.name for p in (tmp_path / "m").iterdir() if p.suffix in (".bin", ".pt", ".pkl")) == []
    loaded = TinyVLA.from_pretrained(tmp_path / "m")
    for seed in range(3):
        np.testing.assert_array_equal(
            loaded.predict_action(fake_obs(seed), INSTR), small_vla.predict_action(fake_obs(seed), INSTR)
        )
    weights = load_file(str(tmp_path / "m" / "model.safetensors"))  # read back with safetensors
    assert torch.equal(weights["language_model.lm_head.weight"], small_vla.language_model.lm_head.weight)
    marker = json.loads((tmp_path / "m" / "vla_steer_tiny_vla.json").read_text())
    assert marker["kind"] == "tiny_vla" and marker["provenance"]["seed"] == 0
    norm = json.loads((tmp_path / "m" / "norm_stats.json").read_text())
    assert len(norm["action"]["q01"]) == 7 and norm["action"]["mask"][6] is False


@pytest.fixture(scope="module")
def saved_dir(tmp_path_factory, small_vla):
    return small_vla.save_pretrained(tmp_path_factory.mktemp("saved") / "m")


@pytest.mark.parametrize("missing", MODEL_FILES)
def test_missing_file_error_names_the_file(tmp_path, saved_dir, missing):
    broken = tmp_path / "broken"
    shutil.copytree(saved_dir, broken)
    (broken / missing).unlink()
    with pytest.raises(ModelError, match=missing.replace(".", r"\.")):
        TinyVLA.from_pretrained(broken)


@pytest.mark.parametrize(
    "file,edit",
    [
        ("config.json", lambda d: d.update(vocab_size=d["vocab_size"] + 1)),
        ("config.json", lambda d: d.update(d_model=48)),
        ("norm_stats.json", lambda d: d["action"].update(q01=[0.0] * 6)),
        ("norm_stats.json", lambda d: d["scene"].update(mean=[0.0])),
        ("action_bins.json", lambda d: d.update(vocab_size=7)),
    ],
)
def test_inconsistent_files_raise_model_error_naming_the_file(tmp_path, saved_dir, file, edit):
    broken = tmp_path / "broken"
    shutil.copytree(saved_dir, broken)
    data = json.loads((broken / file).read_text())
    edit(data)
    (broken / file).write_text(json.dumps(data))
    with pytest.raises(ModelError, match=file.replace(".", r"\.")):
        TinyVLA.from_pretrained(broken)


def test_base_lm_is_a_plain_hf_directory(tmp_path, small_vla, tokenizer):
    from transformers import AutoModelForCausalLM

    save_base_lm(small_vla.language_model, tokenizer, tmp_path / "lm", {"seed": 1})
    ids = torch.tensor([tokenizer("turn on the stove")["input_ids"]])
    hf = AutoModelForCausalLM.from_pretrained(tmp_path / "lm", local_files_only=True, use_safetensors=True)
    ours, tok = load_base_lm(tmp_path / "lm")
    with torch.no_grad():
        expected = small_vla.language_model(input_ids=ids).logits
        torch.testing.assert_close(hf(input_ids=ids).logits, expected)
        torch.testing.assert_close(ours(input_ids=ids).logits, expected)
    assert len(tok) == len(tokenizer)
    with pytest.raises(ModelError, match="base_lm"):
        TinyVLA.from_pretrained(tmp_path / "lm")


def test_hooks_see_prefill_then_decode_steps_through_the_adapter(small_vla):
    """act() must run every pass through the decoder module, so the hook tracker can tell the
    prefill from the 6 single-token decode steps (a fast path around it once made every step read
    as a fresh prefill, and instruction-position hooks then failed in closed loop)."""
    from interp.adapters.tiny_vla import TinyVLAAdapter
    from interp.hooks import Site, add_vector, capture

    adapter, obs = TinyVLAAdapter(small_vla), fake_obs(3)
    site = Site("resid", 1)
    with (
        capture(adapter, [site], positions="all", phase="every_step") as every,
        capture(adapter, [site], positions="instruction", phase="every_step") as words,
    ):
        action = adapter.act(obs, "open the drawer quickly")
    phases = [(r.info.phase, r.info.step) for r in every.records]
    assert phases == [("prefill", 0)] + [("decode", k) for k in range(1, 7)]
    prefix = every.records[0].value.shape[1]
    assert [r.info.offset for r in every.records[1:]] == list(range(prefix, prefix + 6))
    assert [r.info.phase for r in words.records] == ["prefill"]
    # A prefill-only vector at the instruction positions changes the prefill, not the KV-cached steps.
    with add_vector(
        adapter, site, torch.ones(small_vla.config.d_model) * 5.0, positions="instruction", phase="prefill"
    ):
        steered = adapter.act(obs, "open the drawer quickly")
    assert steered.shape == action.shape == (7,)


def test_full_range_dims_span_the_action_space_so_fast_actions_survive():
    """Translation binned over [-1, 1] (the default preset): an action beyond the demos' q99 round-trips;
    with q01/q99 it would be clipped there. The other dims keep the demos' quantiles."""
    from interp.models.tiny_vla import NormStats

    rng = np.random.default_rng(0)
    actions = np.concatenate([rng.uniform(-0.6, 0.6, (500, 6)), rng.choice([-1.0, 1.0], (500, 1))], axis=1)
    states = rng.normal(size=(500, 9))
    quantile = NormStats.from_arrays(actions, states)
    full = NormStats.from_arrays(actions, states, full_range_dims=(0, 1, 2))
    np.testing.assert_array_equal(full.action_q01[:3], -1.0)
    np.testing.assert_array_equal(full.action_q99[:3], 1.0)
    np.testing.assert_allclose(full.action_q01[3:], np.quantile(actions, 0.01, axis=0)[3:])
    fast = np.array([0.95, -0.9, 0.8, 0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(full.unnormalize_action(full.normalize_action(fast))[:3], fast[:3], atol=1e-12)
    assert np.all(np.abs(quantile.unnormalize_action(quantile.normalize_action(fast))[:3]) < 0.61)


def test_every_image_encoder_the_config_accepts_has_a_class():
    from interp.models.tiny_vla import ENCODERS, IMAGE_ENCODERS

    assert sorted(ENCODERS) == sorted(IMAGE_ENCODERS)


def test_the_tiny_vla_acts_on_its_weights_device_and_a_run_names_where_it_runs():
    """The GPU path with the CPU standing in: under a default device of "meta", every tensor made
    without naming its device is a meta tensor, so one the batched act made without following the
    weights (e.g. a bare torch.arange) would meet a CPU tensor and raise. It acts, and the same."""
    from interp.adapters.inspect import LoadOptions
    from interp.adapters.loader import load_policy
    from interp.models import checkpoint_path, resolve_model
    from rollouts.env import TabletopEnv

    adapter = load_policy(str(checkpoint_path()), 0, LoadOptions(device="cpu"))
    env = TabletopEnv("stove_on", image_size=adapter.image_size)
    obs, _ = env.reset(seed=0)
    env.close()
    instructions = ["turn on the stove", "turn on the stove quickly", "put the bowl on the plate"]
    expected = adapter.act_batch([obs] * 3, instructions, [adapter.episode_actor() for _ in range(3)])
    episodes = [adapter.episode_actor() for _ in range(3)]
    with torch.device("meta"):
        for _ in range(2):  # the second act guesses from the first's tokens
            np.testing.assert_array_equal(adapter.act_batch([obs] * 3, instructions, episodes), expected)
    with pytest.raises(ModelError, match="no CUDA device") if not torch.cuda.is_available() else nullcontext():
        load_policy(str(checkpoint_path()), 0, LoadOptions(device="cuda"))
    with pytest.raises(ModelError, match="not a torch device"):
        load_policy(str(checkpoint_path()), 0, LoadOptions(device="gpu0"))
    with pytest.raises(ModelError, match="runs on the CPU only"):
        load_policy(str(resolve_model("tiny-pi05-default")), 0, LoadOptions(device="meta"))
