"""Animated GIFs of episodes, for people to look at (render-demo, evaluation runs, reports)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from vla_steer.errors import VlaSteerError
from vla_steer.files import atomic_path


def write_gif(frames: Sequence[np.ndarray] | np.ndarray, out: Path | str, fps: int = 20, scale: int = 1) -> Path:
    """Write (T,H,W,3) uint8 frames as a looping GIF, enlarged by pixel repetition, atomically.

    Pillow merges identical consecutive frames into one longer frame, so timing is exact but the
    GIF can have fewer frames than the episode when the scene is static.
    """
    from PIL import Image

    if fps <= 0 or int(scale) != scale or scale < 1:
        raise VlaSteerError(f"write_gif: expected fps > 0 and an integer scale >= 1, got fps={fps}, scale={scale}")
    if len(frames) == 0:
        raise VlaSteerError(f"write_gif: no frames to write to {out}")
    height, width = frames[0].shape[:2]
    size = (width * scale, height * scale)
    pil = [Image.fromarray(np.asarray(frame)).resize(size, Image.Resampling.NEAREST) for frame in frames]
    out = Path(out)
    with atomic_path(out) as tmp:
        pil[0].save(
            tmp, format="GIF", save_all=True, append_images=pil[1:], duration=max(10, round(1000 / fps)), loop=0
        )
    return out
