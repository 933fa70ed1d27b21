"""Writes the paper-question experiment's two specs into WORK_DIR, before any episode runs:
comparison.yaml (every method over five alphas, the two nulls, and the family of tests) and
prompt.yaml (the instruction itself with the style word: the reference a steering result is read
against). Reads WORK_DIR/faster.safetensors (`vla-steer site-vectors --sae ...`, build.sh step 3).

The alphas are set so that every method pushes the residual by the same amounts: the residual
direction's alphas times its norm. A decoded SAE direction (one decoder row, signed) gets those
pushes over its own norm; a clamped SAE feature (z_k set to a value, the residual moved by the
change in the SAE's reconstruction) gets clamp values of those pushes over its decoder row's norm
(from a latent near 0: the feature is off on default instructions)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import yaml

from sae.io import load_sae
from steering.vectors import load_vectors

#: Per model: the residual direction's alphas (every method's pushes are these times its norm; wide
#: enough for the weak methods' frontiers too), the nulls' alphas, and paired episodes per task. The
#: tiny pi0.5's episodes take about four times the tiny VLA's, so it runs 12 per task (36 pairs per
#: point); its grid is narrower because its residual breaks the policy from alpha 9 (a pilot on the
#: derivation tasks and tuning seeds, not on these).
PER_MODEL = {
    "tiny-vla-default": {"alphas": [-6.0, -3.0, 1.0, 2.0, 3.0, 6.0, 9.0], "nulls": [3.0, 9.0], "episodes": 30},
    "tiny-pi05-default": {"alphas": [-4.0, -2.0, 1.0, 2.0, 3.0, 5.0], "nulls": [3.0, 5.0], "episodes": 12},
}
#: The token-space baseline's override values (Häon et al. set a cluster's neurons to a constant).
CLUSTER_ALPHAS = [-6.0, -2.0, 2.0, 6.0, 12.0]
MODES = ("encoder", "full", "scratch")
TASKS = ["stove_on", "bowl_on_plate", "open_drawer"]
COMMON = {"tasks": TASKS, "seed": 50000, "max_steps": 200, "gifs": 0}
FAMILY = {
    "metrics": ["displacement_per_step", "peak_carry_height", "success"],
    "baselines": ["unsteered"],
    "correction": "holm",
}


def _round(values: list[float]) -> list[float]:
    return [round(float(v), 3) for v in values]


def conditions(work: Path, alphas: list[float], nulls: list[float]) -> list[dict]:
    vectors = load_vectors(work / "faster.safetensors")
    site = {"layer": vectors.layer, "positions": "instruction", "phase": "prefill"}
    residual_norm = float(np.linalg.norm(vectors.methods["residual"].direction))
    pushes = [a * residual_norm for a in alphas]
    out = [
        {"name": "unsteered", "type": "unsteered"},
        {
            "name": "residual",
            "type": "vector",
            "vectors": "faster.safetensors",
            "method": "residual",
            "alpha": list(alphas),
            **site,
        },
    ]
    for mode in MODES:
        name = f"{mode}_s0"
        feature = int(vectors.metadata[f"sae:{name}:top_feature"])
        sae = load_sae(work / "saes" / name)
        row_norm = float(sae.sae.W_dec[feature].norm())
        sign = float(np.sign(vectors.methods[f"sae:{name}"].direction[feature]))
        out.append(
            {
                "name": f"sae_{mode}",
                "type": "sae_feature",
                "sae": f"saes/{name}",
                "feature": feature,
                "alpha": _round([sign * p / row_norm for p in pushes]),
                **site,
            }
        )
    probe = load_vectors(work / "probe" / "speed.safetensors")
    probe_norm = float(np.linalg.norm(probe.methods["probe:quickly"].direction))
    out.append(
        {
            "name": "probe",
            "type": "vector",
            "vectors": "probe/speed.safetensors",
            "method": "probe:quickly",
            "alpha": _round([p / probe_norm for p in pushes]),
            "layer": probe.layer,
            "positions": probe.metadata.get("positions", "instruction"),
            "phase": "prefill",
        }
    )
    out.append({"name": "cluster", "type": "neurons", "clusters": "fast.yaml", "alpha": CLUSTER_ALPHAS})
    out.append(
        {"name": "random_neurons", "type": "random_neurons", "clusters": "fast.yaml", "alpha": [12.0], "seed": 1}
    )
    decoded = vectors.methods["sae:encoder_s0:dec"].direction
    out.append(
        {
            "name": "sae_encoder_decoded",
            "type": "vector",
            "vectors": "faster.safetensors",
            "method": "sae:encoder_s0:dec",
            "alpha": _round([p / float(np.linalg.norm(decoded)) for p in pushes]),
            **site,
        }
    )
    out.append(
        {
            "name": "random",
            "type": "random_vector",
            "vectors": "faster.safetensors",
            "method": "residual",
            "alpha": list(nulls),
            "seed": 1,
            **site,
        }
    )
    out.append(
        {
            "name": "height_direction",
            "type": "other_vector",
            "vectors": "higher.safetensors",
            "norm_of": "faster.safetensors",
            "alpha": list(nulls),
            **site,
        }
    )
    return out


def main(work: Path, model: str) -> None:
    settings = PER_MODEL[model]
    common = {"model": model, **COMMON, "episodes": settings["episodes"]}
    comparison = {
        "name": "paper_question",
        **common,
        "family": FAMILY,
        "conditions": conditions(work, settings["alphas"], settings["nulls"]),
    }
    prompt = {
        "name": "paper_question_prompt",
        **common,
        "styles": ["quickly", "slowly"],
        "conditions": [{"name": "unsteered", "type": "unsteered"}],
    }
    for name, spec in (("comparison.yaml", comparison), ("prompt.yaml", prompt)):
        (work / name).write_text(yaml.safe_dump(spec, sort_keys=False))
        print(f"wrote {work / name}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2])
