"""The tiny VLA's normalisation statistics (:class:`NormStats`, saved as norm_stats.json): actions
to [-1, 1] by the demos' q01/q99 (OpenVLA's scheme), the robot state and the scene head's targets
standardised."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from interp.models.io import STATE_KEY
from interp.models.tiny_vla.configuration import NORM_STATS_FILE
from vla_steer.errors import ModelError


@dataclass
class NormStats:
    """Action q01/q99 (OpenVLA's scheme; ``action_mask`` False = passed through, the gripper) and
    state mean/std, computed from the training demos."""

    action_q01: np.ndarray
    action_q99: np.ndarray
    action_mask: np.ndarray
    state_mean: np.ndarray
    state_std: np.ndarray
    source: dict[str, Any] = field(default_factory=dict)
    scene_names: list[str] = field(default_factory=list)  # the scene head's targets, if any
    scene_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))
    scene_std: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def from_arrays(
        cls,
        actions: np.ndarray,
        states: np.ndarray,
        gripper_dims: Sequence[int] = (6,),
        source: dict[str, Any] | None = None,
        full_range_dims: Sequence[int] = (),
    ) -> NormStats:
        """q01/q99 per action dim; ``full_range_dims`` span the action space's whole [-1, 1] instead
        (a style whose actions sit beyond the quantiles, "quickly", is then not clipped)."""
        mask = np.ones(actions.shape[1], dtype=bool)
        mask[list(gripper_dims)] = False
        low, high = np.quantile(actions, 0.01, axis=0), np.quantile(actions, 0.99, axis=0)
        low[list(full_range_dims)], high[list(full_range_dims)] = -1.0, 1.0
        std = states.std(axis=0)
        return cls(low, high, mask, states.mean(axis=0), np.where(std > 1e-6, std, 1.0), dict(source or {}))

    def with_scene(self, names: Sequence[str], scene_state: np.ndarray) -> NormStats:
        std = scene_state.std(axis=0)
        return replace(
            self, scene_names=list(names), scene_mean=scene_state.mean(axis=0), scene_std=np.where(std > 1e-6, std, 1.0)
        )

    def normalize_scene(self, scene_state: np.ndarray) -> np.ndarray:
        return (np.asarray(scene_state) - self.scene_mean) / self.scene_std

    @classmethod
    def identity(cls, action_dim: int, state_dim: int) -> NormStats:
        return cls(
            -np.ones(action_dim),
            np.ones(action_dim),
            np.ones(action_dim, dtype=bool),
            np.zeros(state_dim),
            np.ones(state_dim),
        )

    def normalize_action(self, action: np.ndarray) -> np.ndarray:
        span = np.where(self.action_q99 > self.action_q01, self.action_q99 - self.action_q01, 1.0)
        scaled = np.clip(2.0 * (np.asarray(action) - self.action_q01) / span - 1.0, -1.0, 1.0)
        return np.where(self.action_mask, scaled, np.clip(action, -1.0, 1.0))

    def unnormalize_action(self, normalized: np.ndarray) -> np.ndarray:
        scaled = 0.5 * (np.asarray(normalized) + 1.0) * (self.action_q99 - self.action_q01) + self.action_q01
        return np.where(self.action_mask, scaled, normalized)

    def normalize_state(self, state: np.ndarray) -> np.ndarray:
        return (np.asarray(state) - self.state_mean) / self.state_std

    def to_json(self) -> dict[str, Any]:
        return {
            "action": {
                "q01": self.action_q01.tolist(),
                "q99": self.action_q99.tolist(),
                "mask": self.action_mask.tolist(),
            },
            "state": {"key": STATE_KEY, "mean": self.state_mean.tolist(), "std": self.state_std.tolist()},
            "scene": {"names": self.scene_names, "mean": self.scene_mean.tolist(), "std": self.scene_std.tolist()},
            "source": self.source,
        }

    @classmethod
    def from_json(
        cls, data: Mapping[str, Any], action_dim: int, state_dim: int, scene_dim: int = 0, source: str = NORM_STATS_FILE
    ) -> NormStats:
        try:
            act, st = data["action"], data["state"]
            scene = data.get("scene", {"names": [], "mean": [], "std": []})
            stats = cls(
                np.asarray(act["q01"], float),
                np.asarray(act["q99"], float),
                np.asarray(act["mask"], bool),
                np.asarray(st["mean"], float),
                np.asarray(st["std"], float),
                dict(data.get("source", {})),
                list(scene["names"]),
                np.asarray(scene["mean"], float),
                np.asarray(scene["std"], float),
            )
        except (KeyError, TypeError, ValueError) as err:
            raise ModelError(f"{source}: expected action.q01/q99/mask and state.mean/std ({err!r})") from err
        shapes = {
            "action": (stats.action_q01.shape, stats.action_q99.shape, stats.action_mask.shape),
            "state": (stats.state_mean.shape, stats.state_std.shape),
            "scene": (stats.scene_mean.shape, stats.scene_std.shape, (len(stats.scene_names),)),
        }
        if (
            set(shapes["action"]) != {(action_dim,)}
            or set(shapes["state"]) != {(state_dim,)}
            or set(shapes["scene"]) != {(scene_dim,)}
        ):
            raise ModelError(
                f"{source}: shapes {shapes} do not match config action_dim {action_dim}, "
                f"state_dim {state_dim}, scene_dim {scene_dim}"
            )
        return stats
