"""The embedded tiny VLA, a folder of small files:

- :mod:`~interp.models.tiny_vla.configuration`: :class:`TinyVLAConfig` and the saved files' names
- :mod:`~interp.models.tiny_vla.normalization`: :class:`NormStats` (actions, state, scene targets)
- :mod:`~interp.models.tiny_vla.modeling`: the image, state and scene encoders and :class:`TinyVLA`
- :mod:`~interp.models.tiny_vla.io`: saving and loading a policy and its base LM, :func:`load_weights`
- :mod:`~interp.models.tiny_vla.golden`: the golden check of a policy and of a base LM
"""

from __future__ import annotations

from interp.models.tiny_vla.configuration import (
    ACTION_BINS_FILE,
    BASE_LM_FILES,
    CAMERA_DEMO_KEYS,
    CONFIG_FILE,
    IMAGE_ENCODERS,
    MODEL_FILES,
    NORM_STATS_FILE,
    POSITION_KINDS,
    TOKENIZER_FILE,
    WEIGHTS_FILE,
    TinyVLAConfig,
)
from interp.models.tiny_vla.io import load_base_lm, load_weights, save_base_lm
from interp.models.tiny_vla.modeling import (
    ENCODERS,
    GridEncoder,
    KeypointEncoder,
    SceneHead,
    StateEncoder,
    TinyVLA,
    VLAInputs,
    hooked,
    images_to_tensor,
)
from interp.models.tiny_vla.normalization import NormStats

__all__ = [
    "ACTION_BINS_FILE",
    "BASE_LM_FILES",
    "CAMERA_DEMO_KEYS",
    "CONFIG_FILE",
    "ENCODERS",
    "IMAGE_ENCODERS",
    "MODEL_FILES",
    "NORM_STATS_FILE",
    "POSITION_KINDS",
    "TOKENIZER_FILE",
    "WEIGHTS_FILE",
    "GridEncoder",
    "KeypointEncoder",
    "NormStats",
    "SceneHead",
    "StateEncoder",
    "TinyVLA",
    "TinyVLAConfig",
    "VLAInputs",
    "hooked",
    "images_to_tensor",
    "load_base_lm",
    "load_weights",
    "save_base_lm",
]
