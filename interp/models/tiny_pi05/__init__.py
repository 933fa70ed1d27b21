"""The embedded tiny pi0.5, a folder of small files:

- :mod:`~interp.models.tiny_pi05.configuration`: :class:`TinyPI05Config` and the saved files' names
- :mod:`~interp.models.tiny_pi05.normalization`: the state's q01/q99 scaling and the scene estimate's units
- :mod:`~interp.models.tiny_pi05.modeling`: both experts under lerobot's names, :class:`TinyPI05Model`
  and :class:`TinyPI05Policy`
- :mod:`~interp.models.tiny_pi05.io`: :func:`save_pi05` and :func:`load_pi05`
- :mod:`~interp.models.tiny_pi05.golden`: its golden check (action chunks from seeded noise)
"""

from __future__ import annotations

from interp.models.tiny_pi05.configuration import (
    CONFIG_FILE,
    KEYPOINT_CHANNELS,
    KEYPOINT_PATCH,
    KEYPOINTS_PER_CAMERA,
    NORM_FILE,
    PERCEPTIONS,
    WEIGHTS_FILE,
    TinyPI05Config,
)
from interp.models.tiny_pi05.io import load_pi05, save_pi05
from interp.models.tiny_pi05.modeling import (
    KeypointPerception,
    PaliGemmaWithExpert,
    PrefixPass,
    TinyGemmaExpert,
    TinyPaliGemma,
    TinyPaliGemmaModel,
    TinyPI05Model,
    TinyPI05Policy,
    right_padded,
    time_features,
)
from interp.models.tiny_pi05.normalization import SCENE_SPAN, identity_norm, normalize_state, scene_to_state

__all__ = [
    "CONFIG_FILE",
    "KEYPOINT_CHANNELS",
    "KEYPOINT_PATCH",
    "KEYPOINTS_PER_CAMERA",
    "NORM_FILE",
    "PERCEPTIONS",
    "SCENE_SPAN",
    "WEIGHTS_FILE",
    "KeypointPerception",
    "PaliGemmaWithExpert",
    "PrefixPass",
    "TinyGemmaExpert",
    "TinyPaliGemma",
    "TinyPaliGemmaModel",
    "TinyPI05Config",
    "TinyPI05Model",
    "TinyPI05Policy",
    "identity_norm",
    "load_pi05",
    "normalize_state",
    "right_padded",
    "save_pi05",
    "scene_to_state",
    "time_features",
]
