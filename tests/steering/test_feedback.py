"""Steering strength set by feedback (steering.feedback, interp.interventions.FeedbackVectorAdd, the
feedback_vector condition): the controller's arithmetic, the episode hooks of both episode loops on
the real tiny VLA in the real scene, per-row alphas in one batched call, and spec validation."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from interp.adapters.inspect import load_adapter
from interp.adapters.tiny_vla import pi05_adapter
from interp.hooks import Site, capture, row_scoped
from interp.interventions import FeedbackVectorAdd
from interp.models import checkpoint_path
from rollouts.batched import EpisodeRequest, LockstepRunner, run_lockstep
from rollouts.episode import make_env, run_episode
from rollouts.runner import EvalConfig, evaluate, read_episodes
from steering.experiment.conditions import condition_intervention, load_steer_intervention, speed_feedback
from steering.experiment.run import run_experiment
from steering.experiment.spec import SpecError
from steering.experiment.validation import load_steer_spec, parse_spec
from steering.feedback import SpeedFeedback
from steering.vectors import ConceptVectors, MethodVectors, load_vectors, save_vectors

PRESETS = Path(__file__).resolve().parents[2] / "steering" / "presets" / "tiny-vla-default"
FASTER = PRESETS / "faster_L0.safetensors"  # the block-0 direction, the feedback preset's
STEPS = 40


@pytest.fixture(scope="module")
def adapter():

    return load_adapter(checkpoint_path())


def _obs(x: float) -> dict:
    return {"robot0_eef_pos": np.array([x, 0.0, 0.0])}


def test_the_controller_computes_what_the_hand_does() -> None:
    """Window 2, reference 1 cm per step, target 1.4x; positions along x in metres. By hand:
    steps 0-1 warm up (alpha_init 1); step 2: speed 0.01, error 0.4, raw 1 + 4 + 0.8 = 5.8 -> 5
    (clamped, the integral stays 0); step 3: speed 0.015, error -0.1, derivative -0.5,
    raw 1 - 1 - 0.2 - 0.5 = -0.7 (integral -0.1); step 4: speed 0.01, error 0.4, derivative 0.5,
    raw 1 + 4 + 0.6 + 0.5 = 6.1 -> 5 (integral stays -0.1); step 5: standing still, error 1.4,
    derivative 1.0, raw 1 + 14 + 2.6 + 1 = 18.6 -> 5."""
    settings = SpeedFeedback(
        reference=0.01, target_ratio=1.4, alpha_max=5.0, kp=10.0, ki=2.0, kd=1.0, window=2, alpha_init=1.0
    )
    controller = settings.controller()
    alphas = [controller.update(_obs(x)) for x in (0.0, 0.01, 0.02, 0.04, 0.04, 0.04)]
    assert alphas == pytest.approx([1.0, 1.0, 5.0, -0.7, 5.0, 5.0])
    assert controller.integral == pytest.approx(-0.1)
    # too fast for a 0.5x target: 2 cm per step is error -1.5, raw -15 - 3 = -18 -> -5 (no windup)
    slow = SpeedFeedback(reference=0.01, target_ratio=0.5, alpha_max=5.0, kp=10.0, ki=2.0, window=1).controller()
    assert [slow.update(_obs(x)) for x in (0.0, 0.02, 0.04)] == pytest.approx([0.0, -5.0, -5.0])
    assert slow.integral == 0.0


def test_every_holds_the_alpha_between_updates() -> None:
    """every 2, window 2, kp 10: by hand, steps 0-1 warm up (alpha_init 1); step 2 reads 1 cm per step
    (error 0.4, raw 5); step 3 holds it; step 4 reads 2 cm per step (error -0.6, raw -5); step 5
    holds it. Updated every step, step 3 reads 1.5 cm (error -0.1, raw 0) and step 5 1 cm (raw 5)."""
    positions = (0.0, 0.01, 0.02, 0.04, 0.06, 0.06)
    held = SpeedFeedback(reference=0.01, target_ratio=1.4, alpha_max=5.0, kp=10.0, ki=0.0, window=2, alpha_init=1.0)
    per_plan = replace(held, every=2).controller()
    assert [per_plan.update(_obs(x)) for x in positions] == pytest.approx([1.0, 1.0, 5.0, 5.0, -5.0, -5.0])
    per_step = held.controller()
    assert [per_step.update(_obs(x)) for x in positions] == pytest.approx([1.0, 1.0, 5.0, 0.0, -5.0, 5.0])


def test_the_gate_switches_the_push_off_while_the_robot_moves_slowly() -> None:
    """gate 0.5, reference 1 cm per step, window 1. A fixed alpha (kp, ki 0; alpha_init 4): pushed at
    1 cm per step, off at 0.3 cm, on again at 0.6 cm. Under PID (kp 10, ki 2, target 1.4, alpha_init
    0), by hand: 1 cm reads error 0.4, raw 4 + 0.8 = 4.8 (integral 0.4); 0.2 cm is gated (alpha 0,
    the integral kept at 0.4); 1 cm again reads error 0.4, raw 4 + 1.6 = 5.6 (integral 0.8)."""
    fixed = SpeedFeedback(reference=0.01, target_ratio=1.0, alpha_max=8.0, kp=0.0, ki=0.0, window=1, alpha_init=4.0)
    controller = replace(fixed, gate=0.5).controller()
    alphas = [controller.update(_obs(x)) for x in (0.0, 0.01, 0.013, 0.019, 0.029)]
    assert alphas == pytest.approx([4.0, 4.0, 0.0, 4.0, 4.0])
    assert [fixed.controller().update(_obs(x)) for x in (0.0, 0.01, 0.013)] == pytest.approx([4.0] * 3)
    pid = SpeedFeedback(reference=0.01, target_ratio=1.4, alpha_max=8.0, kp=10.0, ki=2.0, window=1, gate=0.5)
    controller = pid.controller()
    assert [controller.update(_obs(x)) for x in (0.0, 0.01, 0.012, 0.022)] == pytest.approx([0.0, 4.8, 0.0, 5.6])
    assert controller.integral == pytest.approx(0.8)


class Recorder:
    """A row-scoped context with episode hooks that records what the loop shows it."""

    def __init__(self) -> None:
        self.seen: dict = {}  # episode -> the eef positions observed, step by step
        self.bound: dict = {}
        self.rows = None

    def set_rows(self, rows) -> None:
        self.rows = list(rows)

    def observe(self, episode, observation) -> None:
        self.seen.setdefault(episode, []).append(np.round(observation["robot0_eef_pos"], 5).tolist())

    def bind_rows(self, rows) -> None:
        self.bound = dict(rows)

    def end_episode(self, episode) -> dict:
        return {"observed": self.seen.pop(episode)}

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None


class CheckedPolicy:
    """The tiny VLA, checking at each batched call that the recorder's bound rows hold the
    observations the call gets (its latest observe of each row's episode)."""

    def __init__(self, adapter, recorder: Recorder) -> None:
        self.adapter, self.recorder, self.calls = adapter, recorder, 0

    def act(self, observation, instruction):
        return self.adapter.act(observation, instruction)

    def act_batch(self, observations, instructions):
        bound = self.recorder.bound
        assert sorted(bound) == list(range(len(observations)))
        for row, observation in enumerate(observations):
            assert self.recorder.seen[bound[row]][-1] == np.round(observation["robot0_eef_pos"], 5).tolist()
        self.calls += 1
        return self.adapter.act_batch(observations, instructions)


def test_both_loops_show_each_episode_its_observations_before_each_step(adapter) -> None:
    make = lambda key: make_env("tabletop", key, "", adapter.image_size, 12)  # noqa: E731
    env = make("stove_on")
    try:
        recorder = Recorder()
        context = row_scoped(adapter, lambda _: recorder)(None)  # the hooks pass through its row scope
        with context:
            record = run_episode(adapter, env, 5, env.instruction, observer=context)
    finally:
        env.close()
    assert record["observed"] == record["eef_positions"][:-1] and len(record["observed"]) == record["length"]

    recorder = Recorder()
    policy = CheckedPolicy(adapter, recorder)
    requests = [EpisodeRequest(5 + i % 2, ("stove_on", "open_drawer")[i // 2], condition="c", tag=i) for i in range(4)]
    with LockstepRunner(policy, make, batch=4, pipeline=False, intervention=lambda _: recorder) as runner:
        finished = list(runner.run(requests))
    assert runner.batched and policy.calls == 12
    for f in finished:
        assert f.record["observed"] == f.record["eef_positions"][:-1], f.request
    assert not recorder.seen  # every episode's state was handed back at its end


class Constant:
    """A controller that always sets one alpha."""

    def __init__(self, alpha: float) -> None:
        self.alpha = alpha

    def update(self, observation) -> float:
        return self.alpha


@torch.no_grad()
def test_each_row_of_a_batched_call_gets_its_own_episodes_alpha(adapter) -> None:
    """Rows with alphas 6, 0 and -3 in one act_batch: each row's residual after the steered layer
    is its own batch-1 pass's, and the alpha-0 row is unsteered."""
    direction = torch.as_tensor(load_vectors(FASTER).methods["residual"].direction, dtype=torch.float32)
    env = make_env("tabletop", "stove_on", "", adapter.image_size, 5)
    try:
        observation, _ = env.reset(seed=3)
    finally:
        env.close()
    site = Site("resid", 1)

    def residual(alphas: list[float]) -> torch.Tensor:
        controllers = iter(map(Constant, alphas))
        steering = FeedbackVectorAdd(1, direction, lambda: next(controllers)).apply(adapter)
        with steering, capture(adapter, [site], positions="instruction", phase="prefill") as cap:
            for row in range(len(alphas)):
                steering.observe(f"episode {row}", observation)
            steering.bind_rows({row: f"episode {row}" for row in range(len(alphas))})
            if len(alphas) > 1:
                adapter.act_batch([observation] * len(alphas), ["turn on the stove"] * len(alphas))
            else:
                adapter.act(observation, "turn on the stove")
        return cap.stack(site).reshape(len(alphas), -1, adapter.d_model)

    batched = residual([6.0, 0.0, -3.0])
    for row, alpha in enumerate([6.0, 0.0, -3.0]):
        torch.testing.assert_close(batched[row], residual([alpha])[0], rtol=1e-5, atol=1e-5)
    with capture(adapter, [site], positions="instruction", phase="prefill") as cap:
        adapter.act(observation, "turn on the stove")
    unsteered = cap.stack(site)
    torch.testing.assert_close(batched[1], unsteered, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(batched[0], unsteered, atol=1e-3)


def _feedback(**changes) -> dict:
    condition = {
        "name": "feedback",
        "type": "feedback_vector",
        "vectors": str(FASTER),
        "layer": 0,
        "positions": "instruction",
        "phase": "prefill",
        "reference": 0.004,
        "target_ratio": 1.4,
        "alpha_max": 16.0,
        "kp": 20.0,
        "ki": 4.0,
        "window": 3,
    }
    return {**condition, **changes}


def _spec(tmp_path: Path, conditions: list, **changes):
    raw = {
        "name": "feedback",
        "model": str(checkpoint_path()),
        "tasks": ["stove_on", "open_drawer"],
        "episodes": 2,
        "seed": 30,
        "max_steps": STEPS,
        "gifs": 0,
        "conditions": conditions,
        **changes,
    }
    return parse_spec(raw, tmp_path / "spec.yaml")


def test_a_feedback_condition_runs_alike_in_both_loops_and_at_zero_is_unsteered(tmp_path: Path) -> None:
    spec = _spec(
        tmp_path,
        [
            {"name": "unsteered", "type": "unsteered"},
            _feedback(name="held", target_ratio=1.0, alpha_max=0.0),
            _feedback(),
        ],
    )
    run_experiment(spec, tmp_path / "one", quiet=True)
    run_experiment(spec, tmp_path / "batch", quiet=True, batch=6, exact=True)
    key = lambda e: (e["condition"], e["task"], e["episode"])  # noqa: E731
    one, batch = (sorted(read_episodes(tmp_path / d), key=key) for d in ("one", "batch"))
    assert len(one) == 12 and batch == one
    by = {key(e): e for e in one}
    motion = ("seed", "success", "length", "actions", "eef_positions", "metrics")
    for task in spec.tasks:
        for episode in range(2):
            unsteered, held, steered = (by[(c, task, episode)] for c in ("unsteered", "held", "feedback"))
            assert {k: held[k] for k in motion} == {k: unsteered[k] for k in motion}
            assert held["alphas"] == [0.0] * held["length"]
            assert len(steered["alphas"]) == steered["length"] and max(map(abs, steered["alphas"])) <= 16.0
            assert steered["alphas"][:3] == [0.0, 0.0, 0.0]  # warming up: the window is 3 steps
            assert steered["actions"] != unsteered["actions"]  # the controller did steer


def test_the_batched_default_mode_steers_each_row_as_alone(tmp_path: Path, adapter) -> None:
    """One batched call per step (not exact mode): each row's alphas and actions are its episode's
    alone, up to the image encoders' float summation order (a near-tie may part them)."""

    spec = _spec(tmp_path, [_feedback()])
    (point,) = spec.grid()
    make = lambda key: make_env("tabletop", key, "", adapter.image_size, STEPS)  # noqa: E731
    intervention = row_scoped(adapter, lambda _: condition_intervention(adapter, point, spec.resolve))
    requests = [EpisodeRequest(30 + i % 2, spec.tasks[i // 2], condition="fb", tag=i) for i in range(4)]
    finished = run_lockstep(adapter, requests, make, batch=4, intervention=intervention)
    identical = 0
    for f in finished:
        env = make(f.request.env_key)
        try:
            context = intervention("fb")
            with context:
                alone = run_episode(adapter, env, f.request.seed, env.instruction, observer=context)
        finally:
            env.close()
        identical += f.record == alone
    assert identical >= 3, identical


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"gain": 1.0}, "unknown key\\(s\\) 'gain'"),
        ({"kp": -1.0}, "key 'kp' is -1.0; expected a proportional gain >= 0"),
        ({"gate": -0.5}, "key 'gate' is -0.5; expected the speed, as a ratio of 'reference', below which"),
        ({"ki": -1.0}, "key 'ki' is -1.0; expected an integral gain >= 0"),
        ({"reference": None}, "missing key\\(s\\) 'reference'"),
        ({"reference": -0.004}, "key 'reference' is -0.004; expected the unsteered displacement per step"),
        ({"target_ratio": 0}, "key 'target_ratio' is 0; expected the target speed as a ratio"),
        ({"target_ratio": "fast"}, "key 'target_ratio' is 'fast'"),
        ({"window": 0}, "key 'window' is 0; expected the steps the speed is averaged over"),
        ({"every": 0}, "key 'every' is 0; expected the steps between the controller's updates"),
        ({"every": "chunk"}, "key 'every' is 'chunk'; expected .*or 'plan'"),
        ({"alpha_init": 20.0}, "key 'alpha_init' is 20.0; expected a number within \\+-alpha_max \\(16.0\\)"),
        ({"alpha": 4.0}, "unknown key\\(s\\) 'alpha'"),
    ],
)
def test_a_bad_feedback_key_is_refused_naming_it(tmp_path: Path, changes: dict, message: str) -> None:
    condition = {k: v for k, v in _feedback(**changes).items() if v is not None}
    with pytest.raises(SpecError, match=message) as err:
        _spec(tmp_path, [condition])
    assert "conditions[0] ('feedback')" in str(err.value)


def test_a_steering_spec_file_may_hold_a_feedback_condition(tmp_path: Path) -> None:

    good = {k: v for k, v in _feedback().items() if k != "name"}
    (tmp_path / "fb.yaml").write_text(yaml.safe_dump(good))
    assert load_steer_spec(tmp_path / "fb.yaml")["target_ratio"] == 1.4
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump({**good, "kd": -2.0}))
    with pytest.raises(SpecError, match="bad.yaml key 'kd' is -2.0; expected a derivative gain >= 0"):
        load_steer_spec(tmp_path / "bad.yaml")


def test_evaluate_runs_the_shipped_feedback_preset_alike_one_by_one_and_batched(tmp_path: Path, adapter) -> None:

    intervention, identity = load_steer_intervention(PRESETS / "feedback_speed.yaml", adapter, str(checkpoint_path()))
    config = EvalConfig(task="stove_on", episodes=2, seed=30000, max_steps=15, gifs=0)
    for out, batch in (("one", 1), ("batch", 2)):
        evaluate(adapter, config, tmp_path / out, quiet=True, batch=batch, exact=True, intervention=intervention)
    one, batch = (sorted(read_episodes(tmp_path / d), key=lambda e: e["episode"]) for d in ("one", "batch"))
    assert one == batch
    for record in one:
        assert len(record["alphas"]) == record["length"] and record["alphas"][:3] == [8.0] * 3  # alpha_init


def test_every_plan_updates_once_per_planned_chunk(tmp_path: Path, micro_pi05, adapter) -> None:
    """``every: plan`` is the policy's n_action_steps: on a pi0.5 that executes 2 actions per chunk,
    steered in its action expert in the real scene, each episode's alpha changes only at the steps
    it plans; on the tiny VLA (no chunks) it updates every step."""
    pi05 = pi05_adapter(micro_pi05(n_action_steps=2))
    direction = np.random.default_rng(3).normal(size=32).astype(np.float32)  # the action expert's width
    save_vectors(ConceptVectors("fast", 1, {"residual": MethodVectors(direction, "residual")}), tmp_path / "v.st")
    condition = _feedback(vectors=str(tmp_path / "v.st"), expert="action", layer=1, positions="all", phase="every_step")
    condition.update(reference=0.002, target_ratio=1.5, alpha_max=3.0, kp=0.05, ki=0.0, window=2, every="plan")
    (point,) = _spec(tmp_path, [condition]).grid()
    assert speed_feedback(point, pi05).every == 2 and speed_feedback(point, adapter).every == 1
    env = make_env("tabletop", "stove_on", "", pi05.image_size, 12)
    try:
        context = row_scoped(pi05, lambda _: condition_intervention(pi05, point, str))(None)
        with context:
            record = run_episode(pi05, env, 7, env.instruction, observer=context)
    finally:
        env.close()
    alphas = record["alphas"]
    assert len(alphas) == record["length"] == 12
    assert all(alphas[step] == alphas[step + 1] for step in range(0, 12, 2)), alphas
    assert len(set(alphas[2:])) > 1, alphas  # the controller did act on what it measured


def test_the_shipped_pi05_feedback_preset_holds_its_alpha_through_each_chunk(tmp_path: Path) -> None:
    """tiny-pi05-default executes 4 actions per plan: evaluate with its feedback preset (batched) gives
    alpha_init through the first chunk (the 4-step window fills), then one alpha per chunk."""
    model = checkpoint_path("tiny-pi05-default")
    pi05 = load_adapter(model)
    preset = PRESETS.parent / "tiny-pi05-default" / "feedback_speed.yaml"
    intervention, _ = load_steer_intervention(preset, pi05, str(model))
    config = EvalConfig(task="close_drawer", episodes=2, seed=20000, max_steps=13, gifs=0)
    evaluate(pi05, config, tmp_path / "run", quiet=True, batch=2, intervention=intervention)
    for record in read_episodes(tmp_path / "run"):
        alphas = record["alphas"]
        assert len(alphas) == record["length"] == 13 and alphas[:4] == [1.0] * 4
        assert all(alphas[step] == alphas[step - step % 4] for step in range(13)), alphas
        assert all(abs(alpha) <= 2.0 for alpha in alphas)
