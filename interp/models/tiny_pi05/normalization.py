"""The tiny pi0.5's normalisation (saved as norm_stats.json): the robot state mapped to [-1, 1] by
the training demos' q01/q99 (pi0.5's quantile scheme, whose text prompt bins that range), and the
perception path's scene estimate from standardised units onto the same range."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

#: Standardised scene units mapped onto the state bins' [-1, 1]: +-3 standard deviations (256 bins, ~0.02 each)
SCENE_SPAN = 3.0


def identity_norm(state_dim: int) -> dict[str, Any]:
    """The normalisation of a policy made without demos: q01 -1 and q99 1 on every state dimension."""
    return {"state_q01": [-1.0] * state_dim, "state_q99": [1.0] * state_dim}


def normalize_state(norm: Mapping[str, Any], state: np.ndarray) -> np.ndarray:
    """A raw robot state (any leading shape) -> [-1, 1] by ``norm``'s q01/q99, clipped."""
    low, high = np.asarray(norm["state_q01"]), np.asarray(norm["state_q99"])
    span = np.where(high > low, high - low, 1.0)
    return np.clip(2.0 * (np.asarray(state, dtype=np.float64) - low) / span - 1.0, -1.0, 1.0)


def scene_to_state(estimate: torch.Tensor) -> torch.Tensor:
    """Standardised scene units -> the [-1, 1] the prompt's state bins cover (``SCENE_SPAN``, clipped)."""
    return (estimate / SCENE_SPAN).clamp(-1.0, 1.0)
