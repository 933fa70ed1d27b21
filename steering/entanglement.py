"""Entanglement of concept directions: E(u, v) = |cos(u, v)|, with error bars and nulls.

A concept's direction comes from a contrast (task A vs task B) by a method (residual mean
difference, PCA, SAE latent difference, SAE decoded feature, token cluster). Because a direction is
a statistic of episodes, its uncertainty is estimated by resampling episodes within each task and
recomputing it (the paper reported none). Two nulls say how large |cos| is by chance: random
directions of the same space, and directions recomputed after shuffling the task labels.

Small samples are marked, not hidden: with fewer than two episodes of a task the interval is not
computed (every resample would repeat that task), with fewer than ``FEW_EPISODES`` it carries a
warning, and an interval whose resamples all give the same E is flagged degenerate. A null that E
cannot exceed (e.g. a decoded-SAE shuffled null whose 95th percentile is 1.0: the same top feature
under any labels) is marked ``uninformative``: its p-value is no evidence either way.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from steering.directions import Contrast, abs_cos
from steering.vectors import load_vectors
from vla_steer.errors import VlaSteerError
from vla_steer.files import provenance, save_figure, write_json_atomic

FEW_EPISODES = 5  # per task: below this, a bootstrap over episodes is a rough interval
LEVEL = 0.05  # a null is uninformative when even E = 1 would have p >= LEVEL


class SmallSampleWarning(UserWarning):
    """An interval or null that the samples cannot support (too few episodes, degenerate)."""


class EntanglementError(VlaSteerError):
    """Directions that cannot be compared (different widths, unknown concept or method)."""


def entanglement(
    u: Contrast, v: Contrast, bootstrap: int = 1000, seed: int = 0, null_samples: int = 1000, level: float = 0.95
) -> dict:
    """E(u, v) with a bootstrap interval and both nulls (their mean and 95th percentile)."""
    du, dv = u.direction(), v.direction()
    # The directions' width, not the samples': a decoded SAE feature maps latents to the residual.
    width = int(du.shape[-1])
    if dv.shape[-1] != width:
        raise EntanglementError(
            f"cannot compare {u.concept!r} (width {width}) with {v.concept!r} "
            f"(width {dv.shape[-1]}): directions must live in the same space"
        )
    rng = np.random.default_rng(seed)
    point = abs_cos(du, dv)
    boot = np.array([abs_cos(u.resampled(rng), v.resampled(rng)) for _ in range(bootstrap)])
    tail = (1 - level) / 2
    random_null = random_direction_null(width, null_samples, rng)
    shuffled = None
    if not (u.label_invariant or v.label_invariant):
        null = np.array([abs_cos(u.label_shuffled(rng), v.label_shuffled(rng)) for _ in range(null_samples)])
        shuffled = _null_summary(null, point)
    ci = [float(np.quantile(boot, tail)), float(np.quantile(boot, 1 - tail))] if bootstrap else None
    ci, ci_status, ci_warning = _interval_status(u, v, ci)
    result = {
        "pair": [u.concept, v.concept],
        "E": point,
        "ci95": ci,
        "ci95_status": ci_status,  # ok | few_episodes | too_few_episodes | degenerate | fixed | not_computed
        "ci95_warning": ci_warning,
        "episodes": {c.concept: (None if c.fixed is not None else [int(len(c.a)), int(len(c.b))]) for c in (u, v)},
        "null_random": _null_summary(random_null, point),
        "null_shuffled_labels": shuffled,  # None: not defined for label-invariant methods
        "width": width,
        "bootstrap": bootstrap,
    }
    for name, null_summary in (("shuffled-label", shuffled), ("random-direction", result["null_random"])):
        if null_summary and null_summary["uninformative"]:
            warnings.warn(
                f"entanglement {u.concept}/{v.concept}: the {name} null is uninformative ({null_summary['note']})",
                SmallSampleWarning,
                stacklevel=2,
            )
    if ci_warning:
        warnings.warn(f"entanglement {u.concept}/{v.concept}: {ci_warning}", SmallSampleWarning, stacklevel=2)
    return result


def _interval_status(u: Contrast, v: Contrast, ci: list[float] | None) -> tuple[list[float] | None, str, str | None]:
    """The interval as reported, its status and a warning (None when it is an ordinary interval)."""
    sampled = [c for c in (u, v) if c.fixed is None]
    if ci is None:
        return None, "not_computed", None
    if not sampled:
        return ci, "fixed", None  # both directions fixed: E has no sampling uncertainty
    counts = {f"{c.concept} {side}": len(x) for c in sampled for side, x in (("A", c.a), ("B", c.b))}
    smallest = min(counts.values())
    detail = ", ".join(f"{k}: {n}" for k, n in counts.items())
    if smallest < 2:
        return (
            None,
            "too_few_episodes",
            (f"no interval: a task has {smallest} episode ({detail} episodes); resampling needs at least 2 per task"),
        )
    if ci[1] - ci[0] <= 1e-12:
        return (
            ci,
            "degenerate",
            (
                f"degenerate interval [{ci[0]:.3f}, {ci[1]:.3f}]: every bootstrap resample "
                f"gave the same E ({detail} episodes); it shows no sampling uncertainty, "
                "it does not show there is none"
            ),
        )
    if smallest < FEW_EPISODES:
        return (
            ci,
            "few_episodes",
            (
                f"few episodes ({detail}): the interval resamples fewer than "
                f"{FEW_EPISODES} episodes of a task and is rough"
            ),
        )
    return ci, "ok", None


def random_direction_null(width: int, samples: int, rng: np.random.Generator) -> np.ndarray:
    """|cos| between independent isotropic directions in `width` dimensions."""
    x, y = rng.normal(size=(samples, width)), rng.normal(size=(samples, width))
    return np.abs((x * y).sum(axis=1)) / (np.linalg.norm(x, axis=1) * np.linalg.norm(y, axis=1))


def _null_summary(null: np.ndarray, point: float) -> dict:
    """Mean, 95th percentile and the permutation p-value of E against a null sample, and whether
    the null can say anything: |cos| <= 1, so the smallest p any E could get is that of E = 1;
    where that is not below LEVEL (5 % or more of the null at 1.0, or too few samples), or where
    the null does not vary at all, it is uninformative (``note`` says which)."""
    at_max = int((null >= 1.0 - 1e-9).sum())
    min_p = float((1 + at_max) / (1 + len(null)))
    constant = len(null) > 1 and float(np.ptp(null)) <= 1e-12
    if min_p >= LEVEL and at_max:
        note = (
            f"{at_max} of its {len(null)} samples ({at_max / len(null):.0%}) are |cos| = 1, so no E can "
            f"exceed it (smallest attainable p {min_p:.3f})"
        )
    elif min_p >= LEVEL:
        note = f"with {len(null)} samples the smallest attainable p is {min_p:.3f}"
    elif constant:
        note = f"every one of its {len(null)} samples is |cos| = {null[0]:.3g}: it does not vary"
    else:
        note = None
    return {
        "mean": float(null.mean()),
        "p95": float(np.quantile(null, 0.95)),
        "p_value": float((1 + (null >= point).sum()) / (1 + len(null))),
        "min_attainable_p": min_p,
        "uninformative": note is not None,
        "note": note,
    }


def informative_null(score: dict) -> tuple[str, dict] | tuple[None, None]:
    """The null a score is judged against: the shuffled-label null where it is defined and
    informative, else the random-direction null where that is informative; (None, None) if neither."""
    for name in ("null_shuffled_labels", "null_random"):
        null = score.get(name)
        if null and not null.get("uninformative"):
            return name, null
    return None, None


def plot_entanglement(scores: list[dict], out, title: str = "Entanglement |cos| by method"):
    """Grouped bars per concept pair and method, values written above, intervals and nulls drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = sorted({" / ".join(s["pair"]) for s in scores})
    methods = sorted({s["method"] for s in scores})
    width = 0.8 / max(1, len(methods))
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(pairs) * max(1, len(methods)) / 2), 4), dpi=120)
    for m, method in enumerate(methods):
        for p, pair in enumerate(pairs):
            match = [s for s in scores if s["method"] == method and " / ".join(s["pair"]) == pair]
            if not match:
                continue
            s = match[0]
            x = p + (m - (len(methods) - 1) / 2) * width
            err = None
            if s.get("ci95") and s.get("ci95_status") not in ("degenerate", "too_few_episodes"):
                err = [[s["E"] - s["ci95"][0]], [s["ci95"][1] - s["E"]]]
            ax.bar(x, s["E"], width * 0.9, yerr=err, capsize=3, color=f"C{m}", label=method if p == 0 else None)
            _, null = informative_null(s)
            if null is not None:
                ax.hlines(null["p95"], x - width / 2, x + width / 2, colors="k", linestyles=":")
            marks = score_marks(s)
            ax.text(
                x,
                s["E"] + 0.02,
                "\n".join([f"{s['E']:.2f}", *marks]),
                ha="center",
                va="bottom",
                fontsize=7 if not marks else 5,
                color="k" if not marks else "#b3261e",
            )
    ax.set_xticks(range(len(pairs)), pairs)
    ax.set_ylim(0, 1.25)
    ax.set_ylabel("E = |cos(u, v)|")
    ax.set_title(title)
    ax.legend(frameon=False, fontsize=8)
    # Under the axes, not in the y label: three lines of label did not fit the figure's height.
    fig.text(
        0.5,
        0.01,
        "dotted: 95th percentile of the shuffled-label null; of the random-direction null\n"
        "for PCA, clusters, or where the shuffled null is uninformative",
        ha="center",
        va="bottom",
        fontsize=7,
        color="#444",
    )
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return save_figure(fig, out, dpi="figure")


def entanglement_table(
    files: Sequence[Path | str],
    pairs: Sequence[tuple[str, str]],
    out: Path | str,
    bootstrap: int = 1000,
    seed: int = 0,
    null_samples: int = 1000,
) -> dict:
    """`vla-steer entanglement`: every pair x every method both concepts have; scores.json + figures."""
    concepts = {}
    for path in files:
        vectors = load_vectors(path)
        concepts[vectors.concept] = vectors
    scores = []
    for u_name, v_name in pairs:
        for name in (u_name, v_name):
            if name not in concepts:
                raise EntanglementError(f"no vectors for concept {name!r}; the files hold {sorted(concepts)}")
        u, v = concepts[u_name], concepts[v_name]
        for method in sorted(set(u.methods) & set(v.methods)):
            result = entanglement(
                u.methods[method].contrast(u_name, method),
                v.methods[method].contrast(v_name, method),
                bootstrap,
                seed,
                null_samples,
            )
            scores.append({"method": method, "space": u.methods[method].space, **result})
    out = Path(out)
    table = {
        "scores": scores,
        "warnings": score_warnings(scores),
        "provenance": provenance(list(files), bootstrap=bootstrap, seed=seed),
    }
    write_json_atomic(out / "scores.json", table)
    for space in sorted({s["space"] for s in scores}):
        subset = [s for s in scores if s["space"] == space]
        plot_entanglement(subset, out / f"entanglement_{space}.png", f"Entanglement |cos| ({space} space)")
    (out / "scores.md").write_text(format_scores(scores))
    return table


def score_marks(score: dict) -> list[str]:
    """Short flags for what a score's interval and nulls cannot support (the figure writes them
    under the value; the table beside the cells)."""
    marks = {"degenerate": "CI degenerate", "too_few_episodes": "no CI: <2 episodes", "few_episodes": "few episodes"}
    out = [marks[score["ci95_status"]]] if score.get("ci95_status") in marks else []
    if (score.get("null_shuffled_labels") or {}).get("uninformative"):
        out.append("shuffled null uninformative")
    if (score.get("null_random") or {}).get("uninformative"):
        out.append("random null uninformative")
    return out


def score_warnings(scores: list[dict]) -> list[str]:
    """Every interval warning and uninformative null of ``scores``, one line each."""
    out = []
    for s in scores:
        where = f"{s['pair'][0]} / {s['pair'][1]}, {s['method']}"
        if s.get("ci95_warning"):
            out.append(f"{where}: {s['ci95_warning']}")
        for name, null in (("random-direction", s["null_random"]), ("shuffled-label", s["null_shuffled_labels"])):
            if null and null.get("uninformative"):
                out.append(f"{where}: the {name} null is uninformative: {null['note']}")
    return out


def _null_cells(null: dict | None) -> str:
    if null is None:
        return "n/a | n/a"
    if null.get("uninformative"):
        return f"{null['p95']:.3f} uninformative | –"
    return f"{null['p95']:.3f} | {null['p_value']:.3f}"


def format_scores(scores: list[dict]) -> str:
    """The markdown table of scores.md. An interval that the episodes cannot support is marked
    (degenerate, too few or few episodes); an uninformative null shows no p-value (it cannot be
    exceeded, so its p is no evidence); notes below the table give each warning in full."""
    lines = [
        "| pair | method | space | E | 95% CI | random null p95 | p | shuffled-label null p95 | p |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in scores:
        ci = s["ci95"]
        status = s.get("ci95_status", "ok")
        ci_text = f"[{ci[0]:.3f}, {ci[1]:.3f}]" if ci else "n/a"
        if status in ("degenerate", "too_few_episodes", "few_episodes"):
            ci_text += f" ({status.replace('_', ' ')})"
        lines.append(
            f"| {s['pair'][0]} / {s['pair'][1]} | {s['method']} | {s['space']} | {s['E']:.3f} | "
            f"{ci_text} | {_null_cells(s['null_random'])} | {_null_cells(s['null_shuffled_labels'])} |"
        )
    notes = score_warnings(scores)
    if notes:
        lines += ["", "Warnings:", *(f"- {note}" for note in notes)]
    return "\n".join(lines) + "\n"
