"""A saved model directory's golden check, whichever embedded model it holds (`vla-steer verify`).

The directory's marker says what it is (tiny VLA, tiny pi0.5, base LM); each is loaded without
its own check and its golden outputs (:mod:`interp.models.golden`) recomputed or rewritten."""

from __future__ import annotations

from pathlib import Path

from interp.models import resolve_model
from interp.models.golden import (
    GOLDEN_FILE,
    all_task_instructions,
    environment,
    tabletop_observations,
    versions_text,
    write_golden,
)
from interp.models.io import MARKER_FILE, read_marker
from interp.models.tiny_pi05 import load_pi05
from interp.models.tiny_pi05.golden import make_pi05_golden, verify_pi05
from interp.models.tiny_vla import TinyVLA, load_base_lm
from interp.models.tiny_vla.golden import make_lm_golden, make_policy_golden, verify_lm, verify_policy
from vla_steer.errors import ModelError


# ---- one entry point for the CLI and the demo -------------------------------------------------
def verify_model_dir(path: str | Path) -> str:
    """Load a saved tiny-VLA, tiny-pi0.5 or base-LM directory and recompute its golden outputs; a one-line
    summary, or ModelError (a directory vla-steer did not save has nothing to verify)."""
    directory = resolve_model(path)
    if not directory.is_dir():
        raise ModelError(f"model directory not found: {directory}")
    if not (directory / MARKER_FILE).is_file():
        raise ModelError(
            f"{directory} was not saved by vla-steer (no {MARKER_FILE}): it has no golden outputs to verify"
        )
    kind = read_marker(directory)["kind"]
    if kind == "tiny_vla":
        record = verify_policy(TinyVLA.from_pretrained(directory, verify=False), directory)
    elif kind == "tiny_pi05":
        record = verify_pi05(load_pi05(directory, verify=False), directory)
    else:
        model, tokenizer = load_base_lm(directory, verify=False)
        record = verify_lm(model, tokenizer, directory)
    return (
        f"verified {directory}: {len(record['samples'])} of {len(record['samples'])} golden samples reproduced "
        f"({kind}; written with {versions_text(record.get('written_with', {}))}, "
        f"running {versions_text(environment())})"
    )


def write_model_dir_golden(path: str | Path, observations: str = "tabletop") -> str:
    """(Re)write the golden outputs of a saved directory from what it computes here and now
    (a tiny VLA's from ``observations``: "tabletop", rendered first frames of three tasks, or
    "synthetic"). Only for a trusted environment: it blesses whatever the installed packages compute."""
    if observations not in ("tabletop", "synthetic"):
        raise ModelError(f"golden observations {observations!r}; expected 'tabletop' or 'synthetic'")
    directory = resolve_model(path)
    kind = read_marker(directory)["kind"]
    if kind == "tiny_vla":
        model = TinyVLA.from_pretrained(directory, verify=False)
        if observations == "tabletop":
            golden = make_policy_golden(model, tabletop_observations(model.config.image_size), all_task_instructions())
        else:
            golden = make_policy_golden(model)
        write_golden(directory, *golden)
    elif kind == "tiny_pi05":
        policy = load_pi05(directory, verify=False)
        chosen = tabletop_observations(policy.config.image_size) if observations == "tabletop" else None
        write_golden(directory, *make_pi05_golden(policy, chosen))
    else:
        model, tokenizer = load_base_lm(directory, verify=False)
        write_golden(directory, make_lm_golden(model, tokenizer))
    return f"wrote {directory / GOLDEN_FILE} ({kind}; {versions_text(environment())})"
