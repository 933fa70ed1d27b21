"""Prompt and injection tests on the shipped tiny VLA in real MuJoCo episodes. Each check is one a
broken path fails: the words the model embeds must be the prompt's, a self-injection must leave the
episode bit for bit unsteered, another task's activations must change the actions, and the DTW
alignment must agree with a plain recursive definition on hand-built paths."""

from __future__ import annotations

import json
from functools import lru_cache

import numpy as np
import pytest
import torch

from interp.hooks import Site
from interp.prompt_tests import (
    Condition,
    InjectionPolicy,
    PromptedEnv,
    PromptTestConfig,
    PromptTestError,
    alignment_index,
    dtw_distance,
    run_conditions,
    run_prompt_tests,
)
from rollouts.tasks import instruction_for


@pytest.fixture(scope="module")
def vla():
    from interp.adapters.inspect import load_adapter
    from interp.models import checkpoint_path

    torch.set_num_threads(1)
    return load_adapter(checkpoint_path())


def _embedded_words(vla, run):
    """The words of every instruction the model embedded while ``run()`` ran (a hook on the embedding)."""
    seen = []

    def hook(module, args):
        ids = args[0]
        if ids.shape[1] > 1 or not vla.model.bins.is_action_id(int(ids[0, 0])):  # the text, not a fed-back action
            seen.extend(" ".join(vla.describe_token(int(i)).strip() for i in row[1:]) for row in ids)

    handle = vla.model.embed_tokens.register_forward_pre_hook(hook)
    try:
        run()
    finally:
        handle.remove()
    return seen


def test_null_and_wrong_prompts_feed_the_model_the_other_instruction(vla):
    policy = InjectionPolicy(vla, Site("resid", 0), "instruction")
    conditions = [Condition("open_drawer", "wrong", "stove_on"), Condition("open_drawer", "null")]
    words = {}
    for condition in conditions:
        words[condition.prompt] = _embedded_words(vla, lambda: run_conditions(policy, [condition], [3], 2, batch=1))
    assert set(words["wrong"]) == {instruction_for("stove_on")} and len(words["wrong"]) == 2
    assert set(words["null"]) == {""}  # <s> alone: no instruction positions


def test_self_injection_is_bit_identical_to_the_unsteered_episode(vla):
    from rollouts.env import TabletopEnv
    from rollouts.episode import run_episode

    policy = InjectionPolicy(vla, Site("resid", 1), "instruction")
    own, inject = Condition("open_drawer", "own"), Condition("open_drawer", "inject", "open_drawer")
    records = run_conditions(policy, [own, inject], [11, 12], 25, batch=1)
    env = TabletopEnv("open_drawer", image_size=vla.image_size, max_steps=25)
    try:
        for seed in (11, 12):
            plain = run_episode(vla, env, seed, env.instruction)
            injected = next(r for r in records if r["condition"] == inject and r["seed"] == seed)
            assert injected["actions"] == plain["actions"] and injected["eef_positions"] == plain["eef_positions"]
    finally:
        env.close()
    assert policy.replaced[inject] == (7, 7)  # the hook did write every instruction position


@pytest.mark.parametrize("layer, positions", [(0, "instruction"), (2, "state")])
def test_another_tasks_activations_change_the_actions(vla, layer, positions):
    policy = InjectionPolicy(vla, Site("resid", layer), positions)
    own_a, own_b = Condition("stove_on", "own"), Condition("open_drawer", "own")
    inject = Condition("open_drawer", "inject", "stove_on")
    records = run_conditions(policy, [own_a, own_b, inject], [5], 12, batch=4)
    by = {r["condition"]: np.array(r["actions"]) for r in records}
    steps = min(len(by[own_b]), len(by[inject]))
    assert not np.array_equal(by[own_b][:steps], by[inject][:steps])


def _dtw_reference(a, b):
    """The symmetric DTW recursion written out, memoised: another way to the same number."""
    a, b = np.asarray(a, float), np.asarray(b, float)

    @lru_cache(maxsize=None)
    def total(i, j):
        c = float(np.linalg.norm(a[i] - b[j]))
        if i == 0 and j == 0:
            return 2 * c
        options = []
        if i > 0:
            options.append(total(i - 1, j) + c)
        if j > 0:
            options.append(total(i, j - 1) + c)
        if i > 0 and j > 0:
            options.append(total(i - 1, j - 1) + 2 * c)
        return min(options)

    return total(len(a) - 1, len(b) - 1) / (len(a) + len(b))


def test_dtw_agrees_with_the_plain_recursion_and_hand_built_paths():
    rng = np.random.default_rng(0)
    for n, m in ((1, 1), (3, 7), (9, 4), (12, 12)):
        a, b = rng.normal(size=(n, 3)), rng.normal(size=(m, 3))
        assert dtw_distance(a, b) == pytest.approx(_dtw_reference(a, b), rel=1e-12)
    line = np.linspace([0, 0, 0], [0.2, 0, 0], 20)
    slow = np.repeat(line, 3, axis=0)  # the same path at a third of the speed
    assert dtw_distance(line, slow) == pytest.approx(0.0, abs=1e-12)
    assert dtw_distance(line, line + [0, 0, 0.05]) == pytest.approx(0.05)  # offset d scores d
    to_x, to_y = line, np.linspace([0, 0, 0], [0, 0.2, 0], 20)
    assert alignment_index(slow, to_x, to_y)["index"] == pytest.approx(1.0)
    assert alignment_index(to_y, to_x, to_y)["index"] == pytest.approx(0.0)
    halfway = np.linspace([0, 0, 0], [0.1, 0.1, 0], 20)
    assert alignment_index(halfway, to_x, to_y)["index"] == pytest.approx(0.5)


def test_source_goal_is_checked_only_where_it_does_not_already_hold():
    from rollouts.env import TabletopEnv

    cases = {
        ("close_drawer", "open_drawer"): True,
        ("stove_on", "close_drawer"): True,
        ("stove_on", "bowl_on_plate"): False,
        ("open_drawer", "stove_on"): False,
    }
    for (scene, source), holds in cases.items():
        goals = {}
        env = PromptedEnv(TabletopEnv(scene, render_images=False), Condition(scene, "wrong", source), goals)
        env.reset(seed=4)
        env.close()
        assert goals[(Condition(scene, "wrong", source), 4)]["at_reset"] is holds, (scene, source)


@pytest.mark.parametrize(
    "change, fragment",
    [
        ({"tasks": ["open_drawer", "nope"]}, "'nope'"),
        ({"prompts": ["odd"]}, "prompts ['odd']"),
        ({"tasks": ["open_drawer"]}, "need a second task"),
        ({"layer": 4}, "layer 4: the model has layers 0..3"),
        ({"positions": "action"}, "positions 'action'"),
        ({"episodes": 0}, "episodes 0"),
    ],
)
def test_bad_settings_name_the_value(change, fragment):
    from vla_steer.errors import VlaSteerError

    config = PromptTestConfig(**{"tasks": ["open_drawer", "stove_on"], **change})
    with pytest.raises(VlaSteerError) as err:
        config.check(4)
    assert fragment in str(err.value) and "\n" not in str(err.value)
    assert isinstance(err.value, PromptTestError) or "task" in str(err.value)


def test_run_writes_the_matrix_json_and_figure(vla, tmp_path):
    config = PromptTestConfig(["stove_on", "open_drawer"], episodes=2, max_steps=15, batch=8, resamples=50)
    report = run_prompt_tests(vla, config, tmp_path, "tiny-vla-default")
    saved = json.loads((tmp_path / "prompt_tests.json").read_text())
    assert saved["cells"] == json.loads(json.dumps(report["cells"]))
    cells = saved["cells"]["stove_on"]
    assert set(cells) == {"own", "null", "wrong:open_drawer", "inject:open_drawer"}
    assert cells["own"]["success"]["n"] == 2 and "alignment" not in cells["own"]
    assert 0.0 <= cells["wrong:open_drawer"]["alignment"]["mean"] <= 1.0
    assert cells["inject:open_drawer"]["positions_replaced"] == {"k": 4, "of": 4}  # 7 source words, 4 in the scene
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 2 * 8 and (tmp_path / "prompt_tests.png").stat().st_size > 1000


def test_conditions_of_one_scene_share_its_envs():
    from interp.prompt_tests import ScenePool

    pool = ScenePool(64, 10, {})
    try:
        first = pool.acquire(Condition("stove_on", "own"))
        pool.release(Condition("stove_on", "own"), first)
        second = pool.acquire(Condition("stove_on", "wrong", "open_drawer"))
        assert second.env is first.env and second.instruction == instruction_for("open_drawer")
        assert pool.acquire(Condition("open_drawer", "null")).env is not first.env
    finally:
        pool.close()
