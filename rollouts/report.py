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
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from rollouts.runner import read_episodes
from steering.errors import VlaSteerError

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2rem auto;max-width:1200px;color:#222}
h1{font-size:1.6rem;margin-bottom:.2rem} h2{margin-top:2.2rem;border-bottom:1px solid #ddd;padding-bottom:.2rem}
.meta{color:#666;margin-bottom:1rem} table{border-collapse:collapse;font-size:.86rem;margin:.6rem 0}
th,td{border-bottom:1px solid #eee;padding:.3rem .6rem;text-align:right} th{background:#f6f6f6}
td:first-child,th:first-child{text-align:left} .up{color:#0a7d32} .down{color:#b3261e} .ns{color:#888}
.grid{display:flex;flex-wrap:wrap;gap:1rem} figure{margin:0} figcaption{font-size:.8rem;color:#555;text-align:center}
img{max-width:100%} .note{font-size:.85rem;color:#555;max-width:60rem}
"""


def build_report(run_dir: Path | str, out: Path | str | None = None) -> Path:
    """Write `report.html` for a finished (or partial) experiment directory."""
    from steering.files import atomic_path

    run_dir = Path(run_dir)
    episodes = list(read_episodes(run_dir))
    if not episodes:
        raise VlaSteerError(f"{run_dir}: no episodes.jsonl with finished episodes; run the experiment first")
    summary = _load_summary(run_dir, episodes)
    spec = json.loads((run_dir / "spec.json").read_text()) if (run_dir / "spec.json").exists() else {}
    sections = [
        _header(spec, episodes),
        _summary_table(summary),
        _figures_section(summary, episodes),
        _per_task_table(summary),
        _gif_section(run_dir, episodes),
        _trajectory_section(episodes),
    ]
    page = ("<!doctype html><html lang='en'><head><meta charset='utf-8'>"
            f"<title>vla-steer report: {html.escape(spec.get('name', run_dir.name))}</title>"
            f"<style>{CSS}</style></head><body>{''.join(sections)}</body></html>")
    out = Path(out) if out else run_dir / "report.html"
    with atomic_path(out) as tmp:
        tmp.write_text(page)
    return out


def _load_summary(run_dir: Path, episodes: list[dict]) -> dict:
    from rollouts.metrics import summarize_experiment

    return summarize_experiment(episodes)


# ----- sections -------------------------------------------------------------------------------------
def _header(spec: dict, episodes: list[dict]) -> str:
    tasks = sorted({e["task"] for e in episodes})
    errors = sum(1 for e in episodes if e.get("error"))
    return (f"<h1>vla-steer experiment: {html.escape(str(spec.get('name', 'experiment')))}</h1>"
            f"<div class='meta'>model <code>{html.escape(str(spec.get('model', '?')))}</code> · "
            f"tasks {', '.join(map(html.escape, tasks))} · {len(episodes)} episodes "
            f"({errors} crashed, counted apart) · seed {spec.get('seed', '?')}: episode i of every "
            "condition starts from the same state, so comparisons are paired.</div>")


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


def _comparison_cell(comp: dict | None) -> str:
    if not comp or "displacement_per_step" not in comp:
        return "<td class='ns'>–</td>"
    d = comp["displacement_per_step"]
    low, high = d["difference_ci95"]
    significant = low > 0 or high < 0
    cls = ("up" if d["mean_difference"] > 0 else "down") if significant else "ns"
    rel = d["relative_difference"]
    rel_text = f"{rel:+.1%}" if not math.isnan(rel) else "–"
    return (f"<td class='{cls}'>{rel_text} ({d['mean_difference'] * 1000:+.2f} mm "
            f"[{low * 1000:+.2f}, {high * 1000:+.2f}]) p={d['p_paired_t']:.3g} d={d['cohens_dz']:.2f}</td>")


def _summary_table(summary: dict) -> str:
    comps = {(c["condition"], "unsteered" if c["baseline"] == "unsteered" else "random"): c
             for c in summary["comparisons"]}
    rows = []
    for point, s in sorted(summary["conditions"].items(), key=lambda kv: _order(kv[0], kv[1])):
        length_ctrl = comps.get((point, "unsteered"), {}).get("displacement_length_controlled")
        lc = (f"{length_ctrl['relative_difference']:+.1%}" if length_ctrl and not math.isnan(
            length_ctrl["relative_difference"]) else "–")
        rows.append(
            f"<tr><td>{html.escape(point)}</td><td>{s['type']}</td>"
            f"<td>{s['successes']}/{s['episodes'] - s['errors']} = {_success_text(s)}</td>"
            f"<td>{_fmt_ci(s['displacement_per_step'], s['displacement_per_step_ci95'], 1000)}</td>"
            f"{_comparison_cell(comps.get((point, 'unsteered')))}{_comparison_cell(comps.get((point, 'random')))}"
            f"<td>{lc}</td><td>{s['length']:.0f}</td><td>{s['errors']}</td></tr>")
    return ("<h2>Summary</h2><p class='note'>Success with 95 % Wilson intervals; displacement = mean "
            "end-effector path per step (mm) with bootstrap 95 % intervals. Differences are paired by seed: "
            "relative change, mean difference [bootstrap 95 %], paired t-test p, Cohen's d<sub>z</sub>. "
            "Green/red only where the interval excludes zero. Length-controlled: both episodes of a pair "
            "truncated to the shorter one.</p>"
            "<table><tr><th>condition</th><th>type</th><th>success</th><th>displacement/step (mm)</th>"
            "<th>vs unsteered</th><th>vs matched random neurons</th><th>length-controlled vs unsteered</th>"
            "<th>mean length</th><th>crashed</th></tr>" + "".join(rows) + "</table>")


def _order(point: str, s: dict) -> tuple:
    rank = {"unsteered": 0, "neurons": 1, "random_neurons": 2, "vector": 3, "sae_feature": 4}
    return (rank.get(s["type"], 9), point)


def _figures_section(summary: dict, episodes: list[dict]) -> str:
    figures = [_figure(_bars(summary, "displacement_per_step", 1000, "displacement per step (mm)"),
                       "Displacement per step, 95 % intervals"),
               _figure(_bars(summary, "success_rate", 100, "success (%)"), "Success rate, 95 % Wilson intervals")]
    for name in sorted({e["condition_name"] for e in episodes if e["condition_type"] in ("neurons", "random_neurons")}):
        heat = _heatmap(summary, name)
        if heat:
            figures.append(_figure(heat, f"{name}: displacement per step over alpha x cluster size"))
    return "<h2>Figures</h2><div class='grid'>" + "".join(figures) + "</div>"


def _figure(png: bytes, caption: str) -> str:
    return (f"<figure><img alt='{html.escape(caption)}' src='data:image/png;base64,"
            f"{base64.b64encode(png).decode()}'><figcaption>{html.escape(caption)}</figcaption></figure>")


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
    colours = [f"C{['unsteered', 'neurons', 'random_neurons', 'vector', 'sae_feature'].index(s['type'])}"
               for _, s in items]
    ax.bar(range(len(items)), values, yerr=np.clip(err, 0, None), capsize=3, color=colours)
    for i, v in enumerate(values):
        ax.text(i, v, f"{v:.1f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(items)), [p for p, _ in items], rotation=40, ha="right", fontsize=7)
    ax.set_ylabel(label)
    return _png(fig)


def _heatmap(summary: dict, name: str) -> bytes | None:
    cells = {(s["params"].get("alpha"), s["params"].get("size")): s["displacement_per_step"] * 1000
             for p, s in summary["conditions"].items() if p.split("@")[0] == name}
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
            cells.append("<td>–</td>" if per is None else
                         f"<td>{per['success_rate']:.0%} · {per['displacement_per_step'] * 1000:.1f} mm</td>")
        rows.append(f"<tr><td>{html.escape(point)}</td>{''.join(cells)}</tr>")
    return ("<h2>Per task</h2><p class='note'>success · displacement per step</p>"
            f"<table><tr><th>condition</th>{head}</tr>{''.join(rows)}</table>")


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
                for p in sorted(siblings, key=lambda p: (p.parent.name != "unsteered", p.parent.name)))
            blocks.append(f"<h3>{html.escape(task)}, {html.escape(path.stem.split('_')[-1])}: same seed</h3>"
                          f"<div class='grid'>{figures}</div>")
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
