"""One self-contained HTML report of an experiment: tables, figures and side-by-side GIFs.

Everything is embedded (PNG and GIF as data URIs), so the file can be mailed or opened offline.
The numbers come from `summary.json` / `episodes.jsonl` written by the experiment runner; the
report only arranges them: summary table with paired comparisons, alpha x size heatmaps, bars with
intervals, per-task breakdown, control-vs-steered GIFs from the same seed, end-effector paths.
"""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from rollouts.metrics import finite, paired_comparison, summarize_experiment, supports_difference
from rollouts.multiple_tests import CORRECTIONS, TestFamily, family_from_mapping, family_sentence
from rollouts.runner import read_episodes
from steering.experiment import frontier as F
from steering.experiment.spec import ExperimentSpec
from vla_steer.errors import VlaSteerError
from vla_steer.files import parse_yaml, read_json_object, write_text_atomic
from vla_steer.html import html_page

#: The report's own rules on top of the shared stylesheet: numeric tables, first column left.
REPORT_CSS = """
th,td{text-align:right;vertical-align:middle} td:first-child,th:first-child{text-align:left}
td.what{text-align:left;font-size:.8rem;max-width:22rem} figcaption{text-align:center} .meta{margin-bottom:1rem}
"""


def check_run_dir(run_dir: Path | str, episodes: bool = True) -> None:
    """Refuse (VlaSteerError naming the file) what is not an `experiment run` folder: a missing
    folder, another command's run (config.json ``kind``: an evaluate run has no conditions), a
    config.json, spec.json or summary.json that is not a JSON object, and (``episodes``: for a
    reader of the episodes) one without a finished episode in episodes.jsonl or with a line there
    that is not one."""
    run_dir = Path(run_dir)
    expected = "expected an `experiment run` folder"
    if not run_dir.is_dir():
        raise VlaSteerError(f"{run_dir}: {'not a directory' if run_dir.exists() else 'does not exist'}; {expected}")
    for name in ("config.json", "spec.json", "summary.json"):
        if (run_dir / name).exists():
            read_json_object(run_dir / name, expected=expected)
    kind = read_json_object(run_dir / "config.json").get("kind") if (run_dir / "config.json").exists() else None
    if kind not in (None, "experiment"):
        raise VlaSteerError(
            f"{run_dir / 'config.json'}: a `vla-steer {kind}` run (kind {kind!r}); {expected} (with conditions)"
        )
    if not episodes:
        return
    if not (run_dir / "episodes.jsonl").is_file():
        raise VlaSteerError(f"{run_dir}: no episodes.jsonl; {expected}")
    if not list(read_episodes(run_dir)):  # every line read: a damaged one is named
        raise VlaSteerError(f"{run_dir / 'episodes.jsonl'}: no finished episode; {expected} (run the experiment first)")


def build_report(run_dir: Path | str, out: Path | str | None = None) -> Path:
    """Write `report.html` for a finished (or partial) experiment directory."""
    run_dir = Path(run_dir)
    check_run_dir(run_dir)
    episodes = list(read_episodes(run_dir))  # at least one (check_run_dir)
    spec = _run_spec(run_dir)
    summary = summarize_experiment(episodes, family=family_from_mapping(spec.get("family")))
    sections = [
        _header(spec, episodes),
        _incomplete_notice(run_dir, episodes),
        _summary_table(summary, spec),
        _figures_section(summary, episodes),
        _frontier_section(run_dir, episodes),
        _per_task_table(summary),
        _gif_section(run_dir, episodes),
        _trajectory_section(episodes),
    ]
    page = html_page(f"vla-steer report: {spec.get('name', run_dir.name)}", "".join(sections), REPORT_CSS)
    return write_text_atomic(Path(out) if out else run_dir / "report.html", page)


def expected_episodes(run_dir: Path | str) -> int | None:
    """How many episodes the run's spec.json promises (points x tasks x styles x episodes); None
    where the run folder does not say."""
    spec = _run_spec(Path(run_dir))
    try:
        return len(ExperimentSpec(**spec).grid()) * len(spec["tasks"]) * len(spec["styles"]) * int(spec["episodes"])
    except (TypeError, KeyError, ValueError, AttributeError):
        return None


def incomplete(run_dir: Path | str) -> str | None:
    """A sentence saying the run is incomplete (fewer finished episodes than its spec promises);
    None when it is complete or does not say how many it promises."""
    expected, done = expected_episodes(run_dir), len(list(read_episodes(Path(run_dir))))
    if expected is None or done >= expected:
        return None
    return (
        f"{run_dir} is incomplete: {done} of {expected} episodes are in episodes.jsonl; its numbers "
        "are partial (run `vla-steer experiment run` with the same spec and --out to finish it)"
    )


def _incomplete_notice(run_dir: Path, episodes: list[dict]) -> str:
    text = incomplete(run_dir)
    return f"<p class='meta'><strong>Incomplete run.</strong> {html.escape(text)}</p>" if text else ""


def _run_family(run_dir: Path) -> TestFamily:
    """The family of tests the run's spec declared (the default family where it declared none)."""
    return family_from_mapping(_run_spec(run_dir).get("family"))


def _run_spec(run_dir: Path) -> dict:
    """The run's ``spec.json`` (written by the experiment runner); empty where there is none."""
    path = run_dir / "spec.json"
    return read_json_object(path) if path.exists() else {}


# ----- sections -------------------------------------------------------------------------------------
def _header(spec: dict, episodes: list[dict]) -> str:
    tasks = sorted({e["task"] for e in episodes})
    errors = sum(1 for e in episodes if e.get("error"))
    model = str(spec.get("model", "?"))  # the name shown, the full path on hover
    return (
        f"<h1>vla-steer experiment: {html.escape(str(spec.get('name', 'experiment')))}</h1>"
        f"<div class='meta'>model <code title='{html.escape(model)}'>{html.escape(Path(model).name or model)}</code> · "
        f"tasks {', '.join(map(html.escape, tasks))} · {len(episodes)} episodes "
        f"({errors} crashed, counted apart) · seed {spec.get('seed', '?')}: episode i of every "
        "condition starts from the same state, so comparisons are paired.</div>"
    )


def _fmt_ci(value: float, ci: Any, scale: float = 1.0, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    text = f"{value * scale:.{digits}f}"
    if ci and not any(c is None or (isinstance(c, float) and math.isnan(c)) for c in ci):
        text += f" <span class='ns'>[{ci[0] * scale:.{digits}f}, {ci[1] * scale:.{digits}f}]</span>"
    return text


def _success_text(s: dict) -> str:
    if s["episodes"] == s["errors"]:
        return "–"
    low, high = s["success_ci95"]
    return f"{s['success_rate']:.0%} <span class='ns'>[{low:.0%}, {high:.0%}]</span>"


def _comparison_html(comp: dict) -> tuple[str, str]:
    """(css class, cell text) of one paired comparison's displacement difference. Coloured only
    when the stated test (paired t, else exact Wilcoxon) gives p < 0.05 after the family's
    correction (``p_adj``; the raw p where the summary has none) and the bootstrap interval
    excludes zero; statistics the data cannot give read n/a, with the reason in small print."""
    d = comp["displacement_per_step"]
    supported = d["significant_adjusted"] if "significant_adjusted" in d else supports_difference(d)
    cls = ("up" if d["mean_difference"] > 0 else "down") if supported else "ns"
    rel = d["relative_difference"]
    parts = [f"{rel:+.1%}" if finite(rel) else "–"]
    low, high = d.get("difference_ci95") or (math.nan, math.nan)
    interval = f"[{low * 1000:+.2f}, {high * 1000:+.2f}]" if finite(low) and finite(high) else "[CI n/a]"
    parts.append(f"({d['mean_difference'] * 1000:+.2f} mm {interval})")
    p_t, p_w, dz = d.get("p_paired_t"), d.get("p_wilcoxon"), d.get("cohens_dz")
    parts.append(f"p<sub>t</sub>={p_t:.3g}" if finite(p_t) else "p<sub>t</sub> n/a")
    exact = (
        "" if ((d.get("wilcoxon") or {}).get("method") or "exact").startswith("exact") else " approx."
    )  # None: no test
    parts.append(f"p<sub>W</sub>={p_w:.3g}{exact}" if finite(p_w) else "p<sub>W</sub> n/a")
    if "p_adjusted" in d:
        parts.append(f"p<sub>adj</sub>={d['p_adjusted']:.3g}")
    parts.append(f"d={dz:.2f}" if finite(dz) else "d n/a")
    mde, mde_rel = d.get("mde80"), d.get("mde80_relative")
    if "mde80" in d:  # summaries written before the power statement have none
        parts.append(
            f"MDE<sub>80</sub> &plusmn;{mde * 1000:.2f} mm" + (f" ({mde_rel:.1%})" if finite(mde_rel) else "")
            if finite(mde)
            else "MDE<sub>80</sub> n/a"
        )
    reasons = sorted(set((d.get("unavailable") or {}).values()))
    text = " ".join(parts)
    success_mde = _success_mde_text(comp.get("success"))
    if success_mde:
        text += f"<br><small class='ns'>success: MDE<sub>80</sub> {success_mde}</small>"
    if reasons:
        text += f" <small class='ns'>n/a: {html.escape('; '.join(reasons))}</small>"
    return cls, text


def _success_mde_text(m: dict | None) -> str:
    """The success rate's minimum detectable fall and rise in percentage points ('' without them)."""
    if not m or ("mde80_rise" not in m and "mde80_fall" not in m):
        return ""
    fall, rise = _number(m.get("mde80_fall")), _number(m.get("mde80_rise"))
    return (
        (f"-{fall * 100:.0f} pp" if fall is not None else "no fall")
        + " / "
        + (f"+{rise * 100:.0f} pp" if rise is not None else "no rise")
    )


def _comparison_cell(comp: dict | None) -> str:
    if not comp or "displacement_per_step" not in comp:
        return "<td class='ns'>–</td>"
    cls, text = _comparison_html(comp)
    return f"<td class='{cls}'>{text}</td>"


def _control_cell(point: str, s: dict, comps: list[dict]) -> str:
    """Every matched random control a neurons row is compared to, each named."""
    if s["type"] != "neurons":
        return "<td class='ns'>–</td>"
    if not comps:
        return "<td class='ns'>no matched random control in this run</td>"
    lines = []
    for comp in comps:
        name = html.escape(comp["baseline"])
        if "displacement_per_step" not in comp:
            lines.append(f"<span class='ns'>vs <b>{name}</b>: no finished pairs</span>")
            continue
        cls, text = _comparison_html(comp)
        lines.append(f"<span class='{cls}'>vs <b>{name}</b>: {text}</span>")
    return "<td>" + "<br>".join(lines) + "</td>"


def _summary_table(summary: dict, spec: dict | None = None) -> str:
    spec = spec or {}
    vs_unsteered = {c["condition"]: c for c in summary["comparisons"] if c["baseline"] == "unsteered"}
    vs_random: dict[str, list[dict]] = {}
    for c in summary["comparisons"]:
        kind = c.get("baseline_kind") or (
            "matched_random" if summary["conditions"].get(c["baseline"], {}).get("type") == "random_neurons" else ""
        )
        if kind == "matched_random":
            vs_random.setdefault(c["condition"], []).append(c)
    controlled: dict[str, list[str]] = {}
    for neurons_point, cs in summary["conditions"].items():
        for ctrl in cs.get("matched_controls", []):
            controlled.setdefault(ctrl, []).append(neurons_point)
    rows = []
    for point, s in sorted(summary["conditions"].items(), key=lambda kv: _order(kv[0], kv[1])):
        length_ctrl = vs_unsteered.get(point, {}).get("displacement_length_controlled")
        lc = (
            f"{length_ctrl['relative_difference']:+.1%}"
            if length_ctrl and finite(length_ctrl["relative_difference"])
            else "–"
        )
        what = describe_condition(
            s["type"],
            s.get("params") or {},
            spec.get("base_dir", "."),
            controls_for=", ".join(controlled.get(point, [])) or None,
        )
        rows.append(
            f"<tr><td>{html.escape(point)}</td><td class='what'>{what}</td><td>{s['type']}</td>"
            f"<td>{s['successes']}/{s['episodes'] - s['errors']} = {_success_text(s)}</td>"
            f"<td>{_fmt_ci(s['displacement_per_step'], s['displacement_per_step_ci95'], 1000)}</td>"
            f"{_comparison_cell(vs_unsteered.get(point))}{_control_cell(point, s, vs_random.get(point, []))}"
            f"<td>{lc}</td><td>{s['length']:.0f}</td><td>{s['errors']}</td></tr>"
        )
    return (
        "<h2>Summary</h2><p class='note'>Success with 95 % Wilson intervals; displacement = mean "
        "end-effector path per step (mm) with bootstrap 95 % intervals. Differences are paired by seed: "
        "relative change, mean difference [bootstrap 95 % over pairs], paired t-test p<sub>t</sub>, "
        "Wilcoxon signed-rank p<sub>W</sub> (exact null distribution; zero differences dropped), "
        "Cohen's d<sub>z</sub>. A statistic reads n/a, with the reason, where the pairs cannot give it "
        "(fewer than 2 pairs, or differences without variance). Green/red only where the stated test "
        "(paired t, else Wilcoxon) gives p<sub>adj</sub> &lt; 0.05 and the interval excludes zero. "
        + html.escape(family_sentence(summary.get("family")))
        + " Each neurons row is "
        "compared to its own matched random-neuron control (same per-layer counts, alpha and size), "
        "named in the cell. Length-controlled: both episodes of a pair truncated to the shorter one. "
        "MDE<sub>80</sub>: the smallest true effect each comparison detects with 80 % power at its N "
        "(two-sided alpha 0.05), i.e. what a null result could have found: displacement by the paired "
        "t-test's noncentral t with the observed SD of the differences (and relative to the control "
        "mean); success as the smallest fall / rise of the control's rate a two-proportion test of N "
        "episodes per condition detects (arcsine approximation; conservative for paired seeds).</p>"
        "<table><tr><th>condition</th><th>what it is</th><th>type</th><th>success</th>"
        "<th>displacement/step (mm)</th><th>vs unsteered</th><th>vs matched random neurons</th>"
        "<th>length-controlled vs unsteered</th><th>mean length</th><th>crashed</th></tr>" + "".join(rows) + "</table>"
    )


def describe_condition(kind: str, params: dict, base_dir: str | Path = ".", controls_for: str | None = None) -> str:
    """What a condition point was, as HTML: its clusters file, concept, per-layer neuron counts,
    vectors file and method, SAE feature, layer, alpha. Files are read where they can be (paths
    relative to the spec's folder ``base_dir``); ``controls_for``: the neurons point a random control
    is matched to."""

    def file_label(value: Any) -> str:
        text = str(value)
        return f"<code title='{html.escape(text)}'>{html.escape(Path(text).name or text)}</code>"

    def where() -> list[str]:
        out = []
        if params.get("positions", "all") != "all" or params.get("phase", "every_step") != "every_step":
            out.append(
                f"positions {html.escape(str(params.get('positions', 'all')))}, "
                f"{html.escape(str(params.get('phase', 'every_step')))}"
            )
        return out

    if kind == "unsteered":
        return "no intervention"
    if kind in ("neurons", "random_neurons"):
        clusters = params.get("clusters")
        info = _cluster_info(clusters, base_dir, params.get("size")) if clusters else None
        counts = ", ".join(f"L{layer}: {n}" for layer, n in info["layers"].items()) if info else ""
        if kind == "neurons":
            parts = [f"clusters {file_label(clusters)}"]
            if info:
                concept = html.escape(str(info["concept"]))
                parts.append(
                    f"concept '{concept}' ({html.escape(str(info['method']))}), "
                    f"{info['selected']} neurons ({counts})"
                    + (
                        f", the {info['selected']} most concept-similar of {info['total']}"
                        if params.get("size") is not None
                        else ""
                    )
                )
        else:
            target = params.get("matched_to")
            parts = [
                f"random neurons (seed {params.get('seed', 0)}) with the per-layer counts of "
                f"{file_label(clusters)}" + (f" ({counts})" if counts else "")
            ]
            parts.append(
                f"matched to <b>{html.escape(str(controls_for or target))}</b>"
                if (controls_for or target)
                else "matched to no neurons condition of this run"
            )
        parts.append(f"alpha {params.get('alpha')}")
        return " · ".join(parts + where())
    if kind in ("vector", "random_vector", "other_vector"):
        vectors = params.get("vectors")
        meta = _vectors_info(vectors, base_dir) if vectors else None
        parts = [f"vectors {file_label(vectors)}"]
        if kind == "random_vector":
            parts = [f"random direction (seed {params.get('seed', 0)}) of the norm of {file_label(vectors)}"]
        if kind == "other_vector":
            parts = [f"direction of {file_label(vectors)} at the norm of {file_label(params.get('norm_of'))}"]
        if meta:
            parts.append(f"concept '{html.escape(str(meta['concept']))}'")
        layer = params.get("layer", meta["layer"] if meta else "?")
        parts += [
            f"method {html.escape(str(params.get('method', 'residual')))}",
            f"layer {layer}",
            f"alpha {params.get('alpha')}",
        ]
        return " · ".join(parts + where())
    if kind == "sae_feature":
        return " · ".join(
            [
                f"SAE {file_label(params.get('sae'))}",
                f"feature {params.get('feature')} set to {params.get('alpha', params.get('value'))}",
                f"after block {params.get('layer')}",
            ]
            + where()
        )
    return html.escape(", ".join(f"{k}={v}" for k, v in sorted(params.items())))


def _resolve(path: Any, base_dir: str | Path) -> Path:
    p = Path(str(path))
    return p if p.is_absolute() else Path(base_dir) / p


def _cluster_info(path: Any, base_dir: str | Path, size: Any = None) -> dict | None:
    """Concept, method and per-layer counts of a clusters file (our YAML), over its ``size`` most
    concept-similar members where a size is given (the experiment's selection); None if unreadable."""
    try:
        resolved = _resolve(path, base_dir)
        data = parse_yaml(resolved.read_text(), resolved)
        neurons = list(data["neurons"] or [])
    except Exception:  # a missing or foreign file: the row still names it
        return None
    ranked = sorted(neurons, key=lambda n: -(n.get("cosine") if n.get("cosine") is not None else 0.0))
    chosen = ranked[: int(size)] if size is not None else neurons
    layers: dict[int, int] = {}
    for n in sorted(chosen, key=lambda n: int(n["layer"])):
        layers[int(n["layer"])] = layers.get(int(n["layer"]), 0) + 1
    return {
        "concept": data.get("concept") or data.get("method"),
        "method": data.get("method"),
        "selected": len(chosen),
        "total": len(neurons),
        "layers": layers,
    }


def _vectors_info(path: Any, base_dir: str | Path) -> dict | None:
    try:
        from safetensors import safe_open

        with safe_open(str(_resolve(path, base_dir)), framework="numpy") as f:
            meta = f.metadata() or {}
        return {"concept": meta["concept"], "layer": meta["layer"]}
    except Exception:  # a missing or foreign file: the row still names it
        return None


#: Condition types in table order (their figure colours C0, C1, ...).
CONDITION_TYPES = ("unsteered", "neurons", "random_neurons", "vector", "sae_feature", "random_vector", "other_vector")


def _order(point: str, s: dict) -> tuple:
    rank = {t: i for i, t in enumerate(CONDITION_TYPES)}
    return (rank.get(s["type"], 9), point)


def _figures_section(summary: dict, episodes: list[dict]) -> str:
    figures = [
        _figure(
            _bars(summary, "displacement_per_step", 1000, "displacement per step (mm)"),
            "Displacement per step, 95 % intervals",
        ),
        _figure(_bars(summary, "success_rate", 100, "success (%)"), "Success rate, 95 % Wilson intervals"),
    ]
    for name in sorted({e["condition_name"] for e in episodes if e["condition_type"] in ("neurons", "random_neurons")}):
        heat = _heatmap(summary, name)
        if heat:
            figures.append(_figure(heat, f"{name}: displacement per step over alpha x cluster size"))
    return "<h2>Figures</h2><div class='grid'>" + "".join(figures) + "</div>"


def _frontier_section(run_dir: Path, episodes: list[dict]) -> str:
    """Target effect vs success retained per method (steering.experiment.frontier), for runs that sweep alpha."""
    if not F.has_sweep(episodes):
        return ""
    blocks = []
    for metric in ("displacement_per_step", "peak_carry_height"):
        try:
            result = F.frontier_result(episodes, metric, run_dir)
        except VlaSteerError:  # no unsteered, or no carry (e.g. stove and drawer tasks only)
            continue
        head = "".join(f"<th>{html.escape(h)}</th>" for h in F.FRONTIER_HEADER)
        body = "".join(
            "<tr>"
            + "".join(
                f"<td class='{'up' if sig and i == 4 else ''}'>{html.escape(c)}</td>" for i, c in enumerate(cells)
            )
            + "</tr>"
            for cells, sig in F.frontier_rows(result)
        )
        blocks.append(
            _figure(_png(F.frontier_figure(result)), f"Frontier: {result['unit']} vs success retained")
            + f"<table><tr>{head}</tr>{body}</table>"
        )
    if not blocks:
        return ""
    return (
        "<h2>Frontier: target effect vs success retained</h2><p class='note'>Each point is one condition "
        "at one alpha against unsteered on the same seeds; 95 % bootstrap intervals over the pairs on both "
        "axes; controls (random direction of the same norm at the same site, random neurons) as grey crosses. "
        f"Highlighted: p<sub>adj</sub> &lt; 0.05 ({CORRECTIONS[F.FRONTIER_CORRECTION]} across each frontier's "
        "points) and the interval excludes zero.</p>" + "".join(blocks)
    )


def _figure(png: bytes, caption: str) -> str:
    return (
        f"<figure><img alt='{html.escape(caption)}' src='data:image/png;base64,"
        f"{base64.b64encode(png).decode()}'><figcaption>{html.escape(caption)}</figcaption></figure>"
    )


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return buffer.getvalue()


def _bars(summary: dict, key: str, scale: float, label: str) -> bytes:
    plt = _plt()
    items = sorted(summary["conditions"].items(), key=lambda kv: _order(kv[0], kv[1]))
    values = [s[key] * scale for _, s in items]
    cis = [s.get(f"{key}_ci95") or s.get("success_ci95") for _, s in items]
    err = np.array([[v - c[0] * scale, c[1] * scale - v] for v, c in zip(values, cis)]).T
    fig, ax = plt.subplots(figsize=(max(4.5, 0.7 * len(items)), 3.2))
    colours = [f"C{CONDITION_TYPES.index(s['type']) if s['type'] in CONDITION_TYPES else 9}" for _, s in items]
    ax.bar(range(len(items)), values, yerr=np.clip(err, 0, None), capsize=3, color=colours)
    for i, v in enumerate(values):
        ax.text(i, v, f"{v:.1f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(items)), [p for p, _ in items], rotation=40, ha="right", fontsize=7)
    ax.set_ylabel(label)
    return _png(fig)


def _heatmap(summary: dict, name: str) -> bytes | None:
    cells = {
        (s["params"].get("alpha"), s["params"].get("size")): s["displacement_per_step"] * 1000
        for p, s in summary["conditions"].items()
        if p.split("@")[0] == name
    }
    alphas = sorted({a for a, _ in cells if a is not None})
    sizes = sorted({n for _, n in cells if n is not None}, key=lambda x: (x is None, x))
    if len(alphas) < 2 and len(sizes) < 2:
        return None
    sizes = sizes or [None]
    grid = np.array([[cells.get((a, n), np.nan) for a in alphas] for n in sizes])
    plt = _plt()
    fig, ax = plt.subplots(figsize=(1.0 + 0.8 * len(alphas), 1.2 + 0.6 * len(sizes)))
    image = ax.imshow(grid, cmap="viridis", aspect="auto")
    for (i, j), v in np.ndenumerate(grid):
        ax.text(j, i, f"{v:.1f}", ha="center", va="center", color="w", fontsize=8)
    ax.set_xticks(range(len(alphas)), alphas)
    ax.set_yticks(range(len(sizes)), sizes)
    ax.set_xlabel("alpha")
    ax.set_ylabel("cluster size")
    fig.colorbar(image, ax=ax, label="mm / step")
    return _png(fig)


def _per_task_table(summary: dict) -> str:
    tasks = sorted({t for s in summary["conditions"].values() for t in s["per_task"]})
    head = "".join(f"<th>{html.escape(t)}</th>" for t in tasks)
    rows = []
    for point, s in sorted(summary["conditions"].items(), key=lambda kv: _order(kv[0], kv[1])):
        cells = []
        for t in tasks:
            per = s["per_task"].get(t)
            cells.append(
                "<td>–</td>"
                if per is None
                else f"<td>{per['success_rate']:.0%} · {per['displacement_per_step'] * 1000:.1f} mm</td>"
            )
        rows.append(f"<tr><td>{html.escape(point)}</td>{''.join(cells)}</tr>")
    return (
        "<h2>Per task</h2><p class='note'>success · displacement per step</p>"
        f"<table><tr><th>condition</th>{head}</tr>{''.join(rows)}</table>"
    )


def _gif_section(run_dir: Path, episodes: list[dict]) -> str:
    gif_root = run_dir / "gifs"
    if not gif_root.exists():
        return ""
    blocks = []
    for task in sorted({e["task"] for e in episodes}):
        for path in sorted(gif_root.glob(f"unsteered/{task}_*.gif"))[:1]:
            siblings = sorted(p for p in gif_root.glob(f"*/{path.name}"))
            figures = "".join(
                f"<figure><img alt='{html.escape(p.parent.name)}' src='data:image/gif;base64,"
                f"{base64.b64encode(p.read_bytes()).decode()}'><figcaption>{html.escape(p.parent.name)}</figcaption></figure>"
                for p in sorted(siblings, key=lambda p: (p.parent.name != "unsteered", p.parent.name))
            )
            blocks.append(
                f"<h3>{html.escape(task)}, {html.escape(path.stem.split('_')[-1])}: same seed</h3>"
                f"<div class='grid'>{figures}</div>"
            )
    return "<h2>Control and steered, side by side</h2>" + "".join(blocks) if blocks else ""


def _trajectory_section(episodes: list[dict]) -> str:
    plt = _plt()
    figures = []
    for task in sorted({e["task"] for e in episodes}):
        first = [e for e in episodes if e["task"] == task and e["episode"] == 0 and e.get("eef_positions")]
        if not first:
            continue
        fig, (top, side) = plt.subplots(1, 2, figsize=(8, 3.2))
        for i, e in enumerate(sorted(first, key=lambda e: e["condition"])):
            p = np.array(e["eef_positions"])
            top.plot(p[:, 1], p[:, 0], color=f"C{i}", label=e["condition"], lw=1)
            side.plot(p[:, 0], p[:, 2], color=f"C{i}", lw=1)
        top.set_xlabel("y (m)")
        top.set_ylabel("x (m)")
        top.invert_xaxis()
        top.set_title("from above", fontsize=9)
        side.set_xlabel("x (m)")
        side.set_ylabel("z (m)")
        side.set_title("from the side", fontsize=9)
        top.legend(fontsize=6, frameon=False)
        figures.append(_figure(_png(fig), f"{task}: end-effector path of episode 0 under each condition"))
    return "<h2>End-effector trajectories</h2><div class='grid'>" + "".join(figures) + "</div>"


# ----- markdown: the headline table of README / RESULTS, regenerable from a run ----------------------
MARKDOWN_COLUMNS = (
    "condition",
    "success (95 % CI)",
    "displacement per step [95 % CI]",
    "vs unsteered (paired)",
    "success vs unsteered (McNemar)",
    "vs matched random neurons",
)


def load_run_summary(run_dir: Path | str) -> tuple[dict, list[dict]]:
    """summary.json when it covers every finished episode, else recomputed from episodes.jsonl."""
    run_dir = Path(run_dir)
    check_run_dir(run_dir)
    episodes = list(read_episodes(run_dir))  # at least one (check_run_dir)
    path = run_dir / "summary.json"
    if path.is_file():
        summary = read_json_object(path)
        complete = sum(s.get("episodes", 0) for s in summary.get("conditions", {}).values()) == len(episodes)
        if complete and "family" in summary:
            return summary, episodes
    return summarize_experiment(episodes, family=_run_family(run_dir)), episodes


def _number(value: Any) -> float | None:
    """A finite float, or None for what a statistic could not give (None, NaN, inf)."""
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def _md_p(value: Any) -> str:
    p = _number(value)
    return "n/a" if p is None else f"{p:.2g}"


def _md_success(s: dict) -> str:
    n = s["episodes"] - s["errors"]
    if n == 0:
        return f"0/0 ({s['errors']} crashed)"
    low, high = s["success_ci95"]
    return f"{s['successes']}/{n} ({low * 100:.0f}-{high * 100:.0f} %)"


def _md_displacement(s: dict) -> str:
    value, ci = _number(s.get("displacement_per_step")), s.get("displacement_per_step_ci95") or (None, None)
    if value is None:
        return "-"
    low, high = (_number(c) for c in ci)
    interval = f" [{low * 1000:.2f}, {high * 1000:.2f}]" if low is not None and high is not None else ""
    return f"{value * 1000:.2f} mm{interval}"


def _md_paired(comp: dict | None) -> str:
    """Relative change [the paired difference's bootstrap 95 % interval, relative to the control
    mean], paired t p, Cohen's d_z; n/a where a statistic could not be computed."""
    d = (comp or {}).get("displacement_per_step")
    if not d:
        return "-"
    control = _number(d.get("mean_control"))
    rel = _number(d.get("relative_difference"))
    low, high = (_number(c) for c in (d.get("difference_ci95") or (None, None)))
    text = "n/a" if rel is None else f"{rel * 100:+.1f} %"
    if control and low is not None and high is not None:
        text += f" [{low / control * 100:+.1f}, {high / control * 100:+.1f}]"
    dz = _number(d.get("cohens_dz"))
    text = f"{text}, p = {_md_p(d.get('p_paired_t'))}{_md_adjusted(d)}, d_z = {'n/a' if dz is None else f'{dz:.2f}'}"
    if "mde80" in d:  # summaries written before the power statement have none
        rel = _number(d.get("mde80_relative"))
        text += f"; MDE80 {'n/a' if rel is None else f'±{rel * 100:.1f} %'}"
        success = _success_mde_text((comp or {}).get("success"))
        if success:
            text += f" (success {success})"
    return text


def _md_mcnemar(comp: dict | None) -> str:
    m = (comp or {}).get("success")
    if not m:
        return "-"
    return f"{m['lost']} lost, {m['gained']} gained, p = {_md_p(m.get('p_mcnemar'))}{_md_adjusted(m)}"


def _md_adjusted(result: dict) -> str:
    """', p_adj = X' (the family's corrected p, starred when it rejects); '' where none was adjusted."""
    if "p_adjusted" not in result:
        return ""
    return f", p_adj = {_md_p(result['p_adjusted'])}{'*' if result.get('significant_adjusted') else ''}"


def markdown_rows(summary: dict) -> list[dict[str, str]]:
    """One row per condition point (unsteered first), cells as the README table writes them."""
    by_condition: dict[str, list[dict]] = {}
    for comp in summary.get("comparisons", []):
        by_condition.setdefault(comp["condition"], []).append(comp)
    conditions = summary["conditions"]
    rows = []
    for point, s in sorted(conditions.items(), key=lambda kv: _order(kv[0], kv[1])):
        comps = by_condition.get(point, [])
        vs_unsteered = next((c for c in comps if c["baseline"] == "unsteered"), None)
        controls = [c for c in comps if conditions.get(c["baseline"], {}).get("type") == "random_neurons"]
        random_cell = "; ".join(f"{c['baseline']}: {_md_paired(c)}" for c in controls) or "-"
        rows.append(
            {
                "condition": point,
                "success (95 % CI)": _md_success(s),
                "displacement per step [95 % CI]": _md_displacement(s),
                "vs unsteered (paired)": _md_paired(vs_unsteered),
                "success vs unsteered (McNemar)": _md_mcnemar(vs_unsteered),
                "vs matched random neurons": random_cell,
            }
        )
    return rows


def markdown_report(run_dir: Path | str, loaded: tuple[dict, list[dict]] | None = None) -> str:
    """The headline table (the one README and RESULTS.md show) of an experiment run, as markdown;
    ``loaded``: the run's :func:`load_run_summary`, where the caller has it."""
    run_dir = Path(run_dir)
    summary, episodes = loaded or load_run_summary(run_dir)
    spec = _run_spec(run_dir)
    tasks = sorted({e["task"] for e in episodes})
    per_point = max((s["episodes"] for s in summary["conditions"].values()), default=0)
    lines = [
        f"Experiment `{spec.get('name', run_dir.name)}`: model `{spec.get('model', '?')}`, tasks "
        f"{', '.join(tasks)}, {per_point} paired episodes per condition (seed {spec.get('seed', '?')}). "
        "Success: Wilson 95 % interval; displacement: bootstrap 95 % interval; paired columns: relative "
        "change [bootstrap 95 % interval of the mean paired difference, relative to the control mean], "
        "paired t-test p, Cohen's d_z, and MDE80: the smallest relative change of displacement (paired "
        "t, observed SD of the differences) and the smallest fall / rise of success in percentage points "
        "(two-proportion, arcsine approximation) detectable with 80 % power at this N, two-sided alpha "
        "0.05; McNemar: pairs lost and gained against unsteered, exact p; the "
        "matched random-neuron column names the control each row is compared to. "
        + family_sentence(summary.get("family"))
        + " A star marks a test rejected after correction.",
        "",
        "| " + " | ".join(MARKDOWN_COLUMNS) + " |",
        "|" + "---|" * len(MARKDOWN_COLUMNS),
    ]
    for row in markdown_rows(summary):
        lines.append("| " + " | ".join(row[c].replace("|", "\\|") for c in MARKDOWN_COLUMNS) + " |")
    return "\n".join(lines) + "\n"


#: Per-task metrics: how the paired effect is shown (relative to unsteered, or in centimetres).
PER_TASK_METRICS = {"displacement_per_step": "relative", "peak_carry_height": "cm"}


def per_task_markdown(
    run_dir: Path | str, metric: str = "displacement_per_step", loaded: tuple[dict, list[dict]] | None = None
) -> str:
    """Each condition against unsteered task by task, as markdown: the paired effect on ``metric``
    [its bootstrap 95 % interval] and success against unsteered's on the same seeds. What a preset
    that must hold on every task is read by; pairs where either side has no value (nothing carried)
    are left out of that task's effect. ``loaded``: as for :func:`markdown_report`."""
    _check_per_task_metric(metric)
    summary, episodes = loaded or load_run_summary(run_dir)
    by_point: dict[str, dict[tuple, dict]] = {}
    for e in episodes:
        if e.get("error") is None:
            by_point.setdefault(e["condition"], {})[(e["task"], e["style"], e["episode"])] = e
    base = by_point.get("unsteered")
    if base is None:
        raise VlaSteerError(f"{run_dir}: per-task effects need an 'unsteered' condition; it has {sorted(by_point)}")
    tasks = sorted({key[0] for key in base})
    lines = [
        f"Per task, against unsteered on the same seeds: {metric} "
        + ("relative change" if PER_TASK_METRICS[metric] == "relative" else "change in cm")
        + " [bootstrap 95 % interval of the paired difference]; success steered / unsteered. "
        "Per-task intervals are descriptive: not corrected for multiple comparisons.",
        "",
        "| condition | " + " | ".join(tasks) + " | all |",
        "|" + "---|" * (len(tasks) + 2),
    ]
    points = [p for p, _ in sorted(summary["conditions"].items(), key=lambda kv: _order(kv[0], kv[1]))]
    for point in (p for p in points if p != "unsteered" and p in by_point):
        pairs = [(e, base[key]) for key, e in by_point[point].items() if key in base]
        cells = [_task_effect([(a, b) for a, b in pairs if a["task"] == t], metric) for t in tasks]
        lines.append(f"| {point} | " + " | ".join(cells + [_task_effect(pairs, metric)]) + " |")
    return "\n".join(lines) + "\n"


def _check_per_task_metric(metric: str) -> None:
    if metric not in PER_TASK_METRICS:
        raise VlaSteerError(f"--per-task {metric!r}: expected one of {', '.join(PER_TASK_METRICS)}")


def _task_effect(pairs: list[tuple[dict, dict]], metric: str) -> str:
    """One cell of :func:`per_task_markdown`: effect [interval], steered / unsteered successes."""
    success = f"{sum(bool(a['success']) for a, _ in pairs)}/{sum(bool(b['success']) for _, b in pairs)}"
    values = [(a["metrics"].get(metric), b["metrics"].get(metric)) for a, b in pairs]
    values = [(x, y) for x, y in values if x is not None and y is not None]
    if not values:
        return f"- · {success}"
    comp = paired_comparison(*zip(*values))
    low, high = (_number(c) for c in comp["difference_ci95"])
    if PER_TASK_METRICS[metric] == "relative":
        control = _number(comp["mean_control"]) or math.nan
        scale, unit = 100.0 / control, " %"
    else:
        scale, unit = 100.0, " cm"
    interval = "" if low is None or high is None else f" [{low * scale:+.1f}, {high * scale:+.1f}]"
    return f"{comp['mean_difference'] * scale:+.1f}{unit}{interval} · {success}"


def build_markdown(run_dir: Path | str, out: Path | str | None = None, per_task: str | None = None) -> str:
    """The markdown report (and, with ``per_task`` naming a metric, its per-task table); also
    written (atomically) to ``out`` when given."""
    if per_task is not None:
        _check_per_task_metric(per_task)  # before the run is read
    loaded = load_run_summary(run_dir)
    text = markdown_report(run_dir, loaded)
    if per_task is not None:
        text += "\n" + per_task_markdown(run_dir, per_task, loaded)
    if out is not None:
        write_text_atomic(out, text)
    return text
