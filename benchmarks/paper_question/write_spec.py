"""Writes the paper-question experiment's two specs into WORK_DIR, before any episode runs
(``write_spec.py WORK_DIR STUDY [MODEL] [--size micro]``):
comparison.yaml (every method over five alphas, the two nulls, and the family of tests) and
prompt.yaml (the instruction itself with the style word: the reference a steering result is read
against). Reads WORK_DIR/faster.safetensors (`vla-steer site-vectors --sae ...`, build.sh step 3).

The alphas are set so that every method pushes the residual by the same amounts: the residual
direction's alphas times its norm. A decoded SAE direction (one decoder row, signed) gets those
pushes over its own norm; a clamped SAE feature (z_k set to a value, the residual moved by the
change in the SAE's reconstruction) gets clamp values of those pushes over its decoder row's norm
(from a latent near 0: the feature is off on default instructions)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import yaml

from sae.io import load_sae
from steering.vectors import load_vectors

#: Per study: its model, the residual direction's alphas (every method's pushes are these times its
#: norm; wide enough for the weak methods' frontiers too), the nulls' alphas, paired episodes per
#: task, and its SAE modes. The tiny pi0.5's episodes take about four times the tiny VLA's, so it
#: runs 12 per task (36 pairs per point); its grid is narrower because its residual breaks the policy
#: from alpha 9 (a pilot on the derivation tasks and tuning seeds, not on these). At its action
#: expert (tiny-pi05-action) the presets' tuning sweep (tuning seeds, derivation tasks) broke the
#: policy from alpha 2.5; there is no base-LM dictionary (an SAE from scratch only) and neither a
#: token-space cluster (the expert has no vocabulary) nor a probe direction.
STUDIES = {
    "tiny-vla-default": {"alphas": [-6.0, -3.0, 1.0, 2.0, 3.0, 6.0, 9.0], "nulls": [3.0, 9.0], "episodes": 30},
    "tiny-pi05-default": {"alphas": [-4.0, -2.0, 1.0, 2.0, 3.0, 5.0], "nulls": [3.0, 5.0], "episodes": 12},
    "tiny-pi05-action": {
        "model": "tiny-pi05-default",
        "alphas": [-2.0, -1.0, 1.0, 1.5, 2.0, 2.5],
        "nulls": [2.0],
        "episodes": 12,
        "modes": ("scratch",),
        "token_space": False,
    },
}
#: The token-space baseline's override values (Häon et al. set a cluster's neurons to a constant).
CLUSTER_ALPHAS = [-6.0, -2.0, 2.0, 6.0, 12.0]
#: The SAE modes of a study: the paper's encoder-only fine-tune, every parameter, from scratch.
MODES = ("encoder", "full", "scratch")
TASKS = ["stove_on", "bowl_on_plate", "open_drawer"]
COMMON = {"tasks": TASKS, "seed": 50000, "max_steps": 200, "gifs": 0}
#: ``--size micro``: every condition at one episode per task and few steps, for the pipeline's test
#: (its numbers mean nothing).
MICRO = {"episodes": 1, "max_steps": 20}
FAMILY = {
    "metrics": ["displacement_per_step", "peak_carry_height", "success"],
    "baselines": ["unsteered"],
    "correction": "holm",
}


def _round(values: list[float]) -> list[float]:
    return [round(float(v), 3) for v in values]


def read_site(vectors) -> dict:
    """The spec keys that put a direction back where it was read (an expert's denoising steps too)."""
    keys = ("positions", "phase", "expert", "steps")
    return {"layer": vectors.layer, **{key: vectors.metadata[key] for key in keys if key in vectors.metadata}}


def conditions(work: Path, alphas: list[float], nulls: list[float], study: dict) -> list[dict]:
    vectors = load_vectors(work / "faster.safetensors")
    site = read_site(vectors)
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
    modes = study.get("modes", MODES)
    for mode in modes:
        name = f"{mode}_s0"
        feature = int(vectors.metadata[f"sae:{name}:top_feature"])
        sae = load_sae(work / "saes" / name)
        row_norm = float(sae.sae.W_dec[feature].detach().norm())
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
    if study.get("token_space", True):
        out += token_space_and_probe(work, pushes)
    decoded_sae = f"{modes[0]}_s0"  # the paper's SAE where a study has it
    # its top feature's decoder row added, and (where site-vectors made it) its top-k rows added
    decoded = [(f"sae_{modes[0]}_decoded", f"sae:{decoded_sae}:dec")]
    decoded += [
        (f"sae_{modes[0]}_top{v.top_k}_decoded", m)
        for m, v in sorted(vectors.methods.items())
        if m.startswith(f"sae:{decoded_sae}:dec_top")
    ]
    for name, method in decoded:
        direction = vectors.methods[method].direction
        out.append(
            {
                "name": name,
                "type": "vector",
                "vectors": "faster.safetensors",
                "method": method,
                "alpha": _round([p / float(np.linalg.norm(direction)) for p in pushes]),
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


def token_space_and_probe(work: Path, pushes: list[float]) -> list[dict]:
    """The speed probe's direction at the site's layer, the token-space "fast" cluster and its null."""
    out = []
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
    return out


def main(work: Path, study: str, model: str | None = None, size: str = "full") -> None:
    """``model``: the weights the study runs on (default: the study's shipped model)."""
    settings = STUDIES[study]
    common = {"model": model or settings.get("model", study), **COMMON, "episodes": settings["episodes"]}
    if size == "micro":
        common |= MICRO
    comparison = {
        "name": "paper_question",
        **common,
        "family": FAMILY,
        "conditions": conditions(work, settings["alphas"], settings["nulls"], settings),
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


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("work", type=Path)
    parser.add_argument("study", choices=sorted(STUDIES))
    parser.add_argument("model", nargs="?")
    parser.add_argument("--size", choices=("full", "micro"), default="full")
    return parser.parse_args(argv)


if __name__ == "__main__":
    args = parse_args(sys.argv[1:])
    main(args.work, args.study, args.model, args.size)
