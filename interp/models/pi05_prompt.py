"""lerobot's pi0.5 text prompt: the task and the normalised state as bin numbers.

The tiny pi0.5 is trained on it and :class:`interp.adapters.PI05Adapter` finds the state tokens by it."""

from __future__ import annotations

from typing import Any

import numpy as np


def discretize_state(state: np.ndarray, n_bins: int = 256) -> np.ndarray:
    """pi0.5's text-state bins: a normalised state in [-1, 1] -> integers 0..n_bins-1."""
    edges = np.linspace(-1.0, 1.0, n_bins + 1)[:-1]
    return np.digitize(np.asarray(state, dtype=np.float64), bins=edges) - 1


PI05_STATE_OPEN, PI05_STATE_CLOSE = ", State: ", ";\nAction: "


def pi05_prompt(instruction: str, state: Any = None) -> str:
    """lerobot's pi0.5 prompt (``Pi05PrepareStateTokenizerProcessorStep``) for a normalised state."""
    task = instruction.strip().replace("_", " ").replace("\n", " ")
    if state is None:
        return f"Task: {task}{PI05_STATE_CLOSE}"
    bins = " ".join(str(int(b)) for b in discretize_state(np.asarray(state).reshape(-1)))
    return f"Task: {task}{PI05_STATE_OPEN}{bins}{PI05_STATE_CLOSE}"
