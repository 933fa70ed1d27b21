"""Interventions as specs that :mod:`interp.hooks` applies, and actions predicted on logged steps.

``NeuronOverride(neurons, alpha)`` is Häon et al.'s steering: the chosen FFN neurons (flat indices,
``layer * d_ffn + neuron``) are set to ``alpha`` at the input of ``down_proj``, at every position
and every forward pass by default (their OpenVLA hook, which under KV-cache decoding also hits each
action-token step); ``phase="prefill"`` is their pi0-FAST variant. ``VectorAdd`` adds a vector to
an activation (the residual stream by default); ``FeedbackVectorAdd`` adds it with a strength set
per episode and step by a controller that watches the episode. ``SAEFeature`` sets one feature of
a loaded SAE.
A spec's ``apply(adapter)`` is a context manager; :func:`apply_interventions` composes several.
:func:`demonstration_steps` / :func:`predict_actions` replay demonstration frames through a policy.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ContextManager, Protocol

import numpy as np
import torch

from interp.hooks import (
    Phase,
    Positions,
    Selection,
    Site,
    StepInfo,
    add_vector,
    compose,
    hook_sites,
    override_neurons,
    site_vector,
    write_positions,
)
from interp.protocol import ActionNormStats, VLAAdapter
from interp.token_space import NeuronCluster
from rollouts.datasets import open_demos
from vla_steer.errors import VlaSteerError

#: The 7-D action's dimensions, in order: end-effector translation, rotation, gripper.
ACTION_AXES: tuple[str, ...] = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


class Intervention(Protocol):
    def apply(self, adapter: VLAAdapter) -> ContextManager[Any]: ...


@dataclass(frozen=True)
class DenoisingWindow:
    """Where an intervention on a flow-matching action expert acts: the denoising steps (1-based, in
    the order the policy runs them; None: every step) and the chunk's positions (0-based; None:
    every position). Each denoising step is a decode pass of :mod:`interp.hooks` whose positions are
    the chunk's, so step k is ``StepInfo.step == k`` and chunk position j is local index j."""

    steps: tuple[int, ...] | None = None
    chunk: tuple[int, ...] | None = None

    def narrow(self, selection: Selection, info: StepInfo, length: int) -> Selection | None:
        """The part of a pass's selection inside the window (None: nothing to do in this pass)."""
        if self.steps is None and self.chunk is None:
            return selection
        if info.phase != "decode" or (self.steps is not None and info.step not in self.steps):
            return None
        if self.chunk is None:
            return selection
        local = torch.arange(length)[selection]
        kept = local[torch.isin(local, torch.as_tensor(self.chunk, dtype=torch.long))]
        return kept if kept.numel() else None


def parse_steps(value: Any, n_steps: int | None = None) -> tuple[int, ...] | None:
    """A spec's ``steps``: ``all`` (None), ``first:K`` (1..K), or a list of steps; VlaSteerError naming
    the value when it is none of these or (given ``n_steps``) a step outside 1..n_steps."""
    if value is None or value == "all":
        return None
    if isinstance(value, str) and value.startswith("first:") and value[6:].isdigit() and int(value[6:]) >= 1:
        chosen = tuple(range(1, int(value[6:]) + 1))
    elif isinstance(value, list) and value and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        chosen = tuple(sorted(set(value)))
    else:
        raise VlaSteerError(
            f"steps {value!r}: expected 'all', 'first:K' (the first K denoising steps) or a list of steps (1-based)"
        )
    if min(chosen) < 1 or (n_steps is not None and max(chosen) > n_steps):
        bound = f"1..{n_steps}" if n_steps is not None else ">= 1"
        raise VlaSteerError(f"steps {value!r}: denoising steps must lie in {bound}")
    return chosen


def _windowed(window: DenoisingWindow | None, callback: Callable) -> Callable:
    if window is None:
        return callback

    def run(site: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> torch.Tensor | None:
        narrowed = window.narrow(selection, info, int(activation.shape[1]))
        return None if narrowed is None else callback(site, activation, narrowed, info)

    return run


@dataclass(frozen=True)
class NeuronOverride:
    """Set FFN neurons (flat indices) to ``alpha`` at ``positions`` in passes of ``phase``."""

    neurons: tuple[int, ...]
    alpha: float
    positions: Positions = "all"
    phase: Phase = "every_step"
    group: str | None = None

    @classmethod
    def from_cluster(
        cls,
        cluster: NeuronCluster,
        alpha: float,
        positions: Positions = "all",
        phase: Phase = "every_step",
        group: str | None = None,
    ) -> NeuronOverride:
        return cls(tuple(cluster.flat_indices), float(alpha), positions, phase, group)

    def by_layer(self, d_ffn: int) -> dict[int, list[int]]:
        out: dict[int, list[int]] = {}
        for flat in self.neurons:
            layer, neuron = divmod(int(flat), d_ffn)
            out.setdefault(layer, []).append(neuron)
        return out

    def apply(self, adapter: VLAAdapter) -> ContextManager[None]:
        spec = adapter.group(self.group)
        bad = [f for f in self.neurons if not 0 <= f < spec.n_layers * spec.d_ffn]
        if bad:
            raise VlaSteerError(
                f"neuron flat index {bad[0]} out of range: the model has {spec.n_layers} layers x {spec.d_ffn} neurons"
            )
        return override_neurons(adapter, self.by_layer(spec.d_ffn), self.alpha, self.positions, self.phase, self.group)


@dataclass(frozen=True)
class VectorAdd:
    """Add ``scale * vector`` to the activation at ``site`` of ``layer`` (default the residual stream)."""

    layer: int
    vector: torch.Tensor | Sequence[float]
    scale: float = 1.0
    site: str = "resid"
    positions: Positions = "all"
    phase: Phase = "every_step"
    group: str | None = None
    window: DenoisingWindow | None = None  # an action expert's denoising steps and chunk positions

    def apply(self, adapter: VLAAdapter) -> ContextManager[None]:
        site = Site(self.site, self.layer, self.group)
        if self.window is None:
            return add_vector(adapter, site, self.vector, self.scale, self.positions, self.phase)
        delta = site_vector(adapter, site, self.vector) * self.scale

        def add(site_: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> torch.Tensor:
            shifted = activation[:, selection] + delta.to(device=activation.device, dtype=activation.dtype)
            return write_positions(activation, selection, shifted)

        return hook_sites(
            adapter, [site], _windowed(self.window, add), self.positions, self.phase, per_row_positions=False
        )


class Controller(Protocol):
    """Sets one episode's steering strength, step by step, from what it observes."""

    def update(self, observation: Mapping[str, Any]) -> float: ...


@dataclass(frozen=True)
class FeedbackVectorAdd:
    """Add ``alpha * vector`` where each episode's ``alpha`` is set before each of its steps by its own
    controller (``controller()`` makes one per episode) from the observation of that step.

    ``apply`` gives a context with the episode hooks of :mod:`rollouts.episode` (``observe``,
    ``bind_rows``, ``end_episode``), which both episode loops call; each batch row gets its episode's
    alpha, a row the loop named no episode for gets none, and the record gains ``alphas`` (one per
    step). An alpha is constant through a policy call, so the edit is position-wise (each position
    from that position alone) and the tiny VLA keeps its speculative decoding, exact as under
    :class:`VectorAdd`. Otherwise as :class:`VectorAdd`."""

    layer: int
    vector: torch.Tensor | Sequence[float]
    controller: Callable[[], Controller]
    site: str = "resid"
    positions: Positions = "all"
    phase: Phase = "every_step"
    group: str | None = None
    window: DenoisingWindow | None = None

    def apply(self, adapter: VLAAdapter) -> FeedbackSteering:
        site = Site(self.site, self.layer, self.group)
        return FeedbackSteering(adapter, self, site, site_vector(adapter, site, self.vector))


class FeedbackSteering:
    """The context of a :class:`FeedbackVectorAdd`: its hooks while entered, and each episode's
    controller and alphas (dropped at the episode's end, or on exit)."""

    def __init__(self, adapter: VLAAdapter, spec: FeedbackVectorAdd, site: Site, vector: torch.Tensor) -> None:
        self.adapter, self.spec, self.site, self.vector = adapter, spec, site, vector.to(torch.float32)
        self._controllers: dict[Hashable, Controller] = {}
        self._alphas: dict[Hashable, list[float]] = {}
        self._row_episodes: dict[int, Hashable] = {}
        self._hooks: ContextManager[Any] | None = None

    # ---- episode hooks (rollouts.episode) --------------------------------------------------
    def observe(self, episode: Hashable, observation: Mapping[str, Any]) -> None:
        """The controller of ``episode`` sets its alpha for the coming step."""
        if episode not in self._controllers:
            self._controllers[episode] = self.spec.controller()
        self._alphas.setdefault(episode, []).append(float(self._controllers[episode].update(observation)))

    def bind_rows(self, rows: Mapping[int, Hashable]) -> None:
        """Which episode each row of the coming policy call holds."""
        self._row_episodes = dict(rows)

    def end_episode(self, episode: Hashable) -> dict[str, Any]:
        """What the episode's record adds: ``alphas``, the strength of each of its steps."""
        self._controllers.pop(episode, None)
        return {"alphas": [round(a, 6) for a in self._alphas.pop(episode, [])]}

    def alpha_of_row(self, row: int) -> float:
        """The alpha of the coming call's batch row ``row`` (0 where no episode, or no step, is known)."""
        alphas = self._alphas.get(self._row_episodes.get(row), None)
        return alphas[-1] if alphas else 0.0

    # ---- the hooks -------------------------------------------------------------------------
    def _add(self, site: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> torch.Tensor | None:
        rows = range(activation.shape[0]) if info.rows is None else info.rows.tolist()
        alphas = torch.tensor([self.alpha_of_row(int(r)) for r in rows], dtype=torch.float32)
        if not bool(alphas.any()):
            return None  # nothing to add: the pass is left exactly as it was
        delta = (alphas[:, None] * self.vector[None, :]).to(device=activation.device, dtype=activation.dtype)
        return write_positions(activation, selection, activation[:, selection] + delta[:, None, :])

    def __enter__(self) -> FeedbackSteering:
        spec = self.spec
        self._hooks = hook_sites(
            self.adapter,
            [self.site],
            _windowed(spec.window, self._add),
            spec.positions,
            spec.phase,
            per_row_positions=False,
            position_wise=True,
        )
        self._hooks.__enter__()
        return self

    def __exit__(self, *exc: Any) -> Any:
        hooks, self._hooks = self._hooks, None
        self._controllers.clear()
        self._alphas.clear()
        self._row_episodes = {}
        return hooks.__exit__(*exc) if hooks is not None else None


@dataclass(frozen=True)
class SAEFeature:
    """Set SAE feature ``feature`` to ``value`` in the residual stream after block ``layer``.

    The residual x is moved by decode(z') - decode(z), z = encode(x), z' = z with z'_k = value:
    exactly the change in the SAE's own reconstruction, including its per-token rescale (for
    ``constant_norm_rescale``, ``(value - z_k) * W_dec[k] * |x| / sqrt(d_in)``), while x's
    reconstruction error is kept (so value = z_k is a no-op). ``group`` / ``window``: another layer
    group (pi0.5's action expert) and its denoising steps and chunk positions, as for :class:`VectorAdd`."""

    layer: int
    sae: Any  # sae.io.LoadedSAE
    feature: int
    value: float
    positions: Positions = "all"
    phase: Phase = "every_step"
    group: str | None = None
    window: DenoisingWindow | None = None

    def apply(self, adapter: VLAAdapter) -> ContextManager[None]:
        if not 0 <= self.feature < self.sae.d_sae:
            raise VlaSteerError(f"SAE feature {self.feature} out of range: the SAE has {self.sae.d_sae} features")
        sae_device = self.sae.sae.W_dec.device

        def set_feature(site: Site, activation: torch.Tensor, selection: Selection, info: StepInfo) -> torch.Tensor:
            selected = activation[:, selection]
            with torch.no_grad():
                step = self.sae.feature_change(selected.to(sae_device, torch.float32), self.feature, self.value)
            return write_positions(activation, selection, selected + step.to(selected.device, selected.dtype))

        site = Site("resid", self.layer, self.group)
        return hook_sites(adapter, [site], _windowed(self.window, set_feature), self.positions, self.phase)


def apply_interventions(adapter: VLAAdapter, specs: Sequence[Intervention]) -> ContextManager[Any]:
    """All ``specs`` at once (entered in order, removed together)."""
    return compose(*(spec.apply(adapter) for spec in specs))


# ---- observations from logged demonstrations -----------------------------------------------
@dataclass(frozen=True)
class LoggedStep:
    demo: str
    step: int
    instruction: str
    observation: dict[str, np.ndarray]


def demonstration_steps(
    path: Path | str, stride: int = 1, max_demos: int | None = None, max_steps: int | None = None
) -> list[LoggedStep]:
    """The env's observations (:meth:`rollouts.datasets.Demo.observations`) of every ``stride``-th
    of the first ``max_steps`` steps of the first ``max_demos`` demonstrations in ``path``."""
    if stride < 1:
        raise VlaSteerError(f"stride must be at least 1; got {stride}")
    out: list[LoggedStep] = []
    with open_demos(path) as demos:
        for index, demo in enumerate(demos):
            if max_demos is not None and index >= max_demos:
                break
            frames = slice(0, max_steps, stride)
            out += [
                LoggedStep(demo.name, t, demo.instruction, obs)
                for t, obs in zip(range(len(demo))[frames], demo.observations(frames))
            ]
    return out


def predict_actions(
    adapter: VLAAdapter,
    steps: Sequence[LoggedStep],
    intervention: Intervention | None = None,
    progress: Callable[[], object] | None = None,
) -> np.ndarray:
    """``[N, 7]``: ``adapter.act`` on each logged step, under ``intervention`` if given."""
    actions = []
    with intervention.apply(adapter) if intervention is not None else nullcontext(), torch.no_grad():
        for step in steps:
            actions.append(np.asarray(adapter.act(step.observation, step.instruction), dtype=np.float64))
            if progress is not None:
                progress()
    return np.stack(actions)


def action_bins(adapter: VLAAdapter, actions: np.ndarray) -> np.ndarray | None:
    """Action-bin token ids ``[N, 7]`` of predicted actions, re-encoded with the adapter's codec
    (an ``action_tokens(actions)`` method where the adapter has one; else OpenVLA-style
    ``action_codec`` + ``norm_stats``); None where the adapter has neither."""
    encode = getattr(adapter, "action_tokens", None)
    if callable(encode):
        return np.asarray(encode(actions), dtype=np.int64)
    stats = getattr(adapter, "norm_stats", None)
    if adapter.action_codec is None or not isinstance(stats, ActionNormStats):
        return None
    return np.asarray(adapter.action_codec.encode(stats.normalize(actions)), dtype=np.int64)
