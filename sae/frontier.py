"""The SAE frontier over sweeps: L0 vs explained variance vs action fidelity vs dead fraction.

Every point of one or more ``vla-steer sae sweep`` directories (one per base SAE / architecture)
is one row: its architecture, fine-tuning mode and hyperparameters, and, on the sweep's
evaluation store, L0, explained variance, the fraction of the zero- and mean-ablation action gap
recovered, the dead fraction, and PCA with k = round(L0) components (fitted on the training
store, scored on the evaluation store). ``goal`` marks the points that meet :data:`GOAL`.

Files: ``frontier.csv``, ``frontier.md`` and ``frontier.png`` (three panels against L0).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from sae.metrics import pca_at
from vla_steer.errors import VlaSteerError
from vla_steer.files import read_json_object, save_figure, write_text_atomic

#: What a good fine-tuned SAE reaches: L0 <= 32, EV >= 0.90, >= 90 % of the mean-ablation gap
#: recovered, <= 10 % dead, and more explained variance than PCA with 32 components.
GOAL = {
    "max_l0": 32,
    "min_explained_variance": 0.90,
    "min_recovered_vs_mean": 0.90,
    "max_dead_fraction": 0.10,
    "beat_pca_k": 32,
}
COLUMNS = (
    "sweep",
    "name",
    "architecture",
    "mode",
    "lr",
    "sparsity",
    "normalization",
    "l0",
    "explained_variance",
    "pca_ev@l0",
    "recovered_vs_zero",
    "recovered_vs_mean",
    "dead_fraction",
    "goal",
)


def _read_sweep_file(path: Path) -> dict[str, Any]:
    return read_json_object(path, VlaSteerError, "expected a finished `vla-steer sae sweep` directory")


def sae_frontier_rows(sweeps: list[Path | str]) -> list[dict[str, Any]]:
    """The rows of every finished point of ``sweeps`` (their ``sweep.json`` order)."""
    rows = []
    for sweep in map(Path, sweeps):
        summary = _read_sweep_file(sweep / "sweep.json")
        curve = summary.get("pca_explained_variance")
        for name in summary["points"]:
            record = _read_sweep_file(sweep / "points" / name / "result.json")
            rows.append(_row(sweep.name, record, pca_at(curve, record["metrics"]["l0"]), curve))
    return rows


def _sparsity(record: dict[str, Any]) -> str:
    k, coefficient = record.get("k", record["config"].get("k")), record.get("sparsity_coefficient") or {}
    if k is not None:
        return f"k {k:g}"
    if coefficient.get("field"):
        return f"{coefficient['field']} {coefficient['value']:g}"
    return coefficient.get("source", "-")


def _row(sweep: str, record: dict[str, Any], pca_l0: float | None, curve: list[float] | None) -> dict[str, Any]:
    m, c, fid = record["metrics"], record["config"], record.get("action_fidelity") or {}
    row = {
        "sweep": sweep,
        "name": record["name"],
        "architecture": record.get("architecture") or "-",
        "mode": c.get("mode", "encoder"),
        "lr": c["lr"],
        "sparsity": _sparsity(record),
        "normalization": c["normalization"],
        "l0": m["l0"],
        "explained_variance": m["explained_variance"],
        "pca_ev@l0": pca_l0,
        "recovered_vs_zero": fid.get("recovered_vs_zero"),
        "recovered_vs_mean": fid.get("recovered_vs_mean"),
        "dead_fraction": m["dead_fraction"],
    }
    row["goal"] = meets_goal(row, curve[GOAL["beat_pca_k"] - 1] if curve and len(curve) >= GOAL["beat_pca_k"] else None)
    return row


def meets_goal(row: dict[str, Any], pca_ev_at_goal_k: float | None) -> bool:
    """Whether a row meets :data:`GOAL` (a missing fidelity or PCA number does not meet it)."""
    recovered = row.get("recovered_vs_mean")
    return (
        row["l0"] <= GOAL["max_l0"]
        and row["explained_variance"] >= GOAL["min_explained_variance"]
        and recovered is not None
        and recovered >= GOAL["min_recovered_vs_mean"]
        and row["dead_fraction"] <= GOAL["max_dead_fraction"]
        and pca_ev_at_goal_k is not None
        and row["explained_variance"] > pca_ev_at_goal_k
    )


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "**yes**" if value else ""
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def write_sae_frontier(rows: list[dict[str, Any]], out: Path | str) -> dict[str, Path]:
    """``frontier.csv`` / ``.md`` / ``.png`` in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    md = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    md += ["| " + " | ".join(_fmt(row[c]) for c in COLUMNS) + " |" for row in rows]
    paths = {"frontier_csv": out / "frontier.csv", "frontier_md": out / "frontier.md"}
    for key, text in (("frontier_csv", buf.getvalue()), ("frontier_md", "\n".join(md) + "\n")):
        write_text_atomic(paths[key], text)
    paths["frontier_png"] = _figure(rows, out / "frontier.png")
    return paths


MARKERS = {"standard": "o", "topk": "s", "batchtopk": "D", "jumprelu": "^"}


def _figure(rows: list[dict[str, Any]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import ticker

    modes = list(dict.fromkeys(r["mode"] for r in rows))
    colours = {m: f"C{i}" for i, m in enumerate(modes)}
    panels = (
        ("explained_variance", "explained variance (held out)"),
        ("recovered_vs_mean", "action gap recovered vs mean ablation"),
        ("dead_fraction", "dead fraction"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, (key, label) in zip(axes, panels):
        for r in rows:
            if r[key] is not None:
                ax.scatter(
                    r["l0"],
                    r[key],
                    c=colours[r["mode"]],
                    marker=MARKERS.get(r["architecture"], "x"),
                    edgecolors="k" if r["goal"] else "none",
                    s=40,
                )
        ax.axvline(GOAL["max_l0"], color="grey", ls=":", lw=1)
        ax.set(xscale="log", xlabel="L0 (active latents per token)", ylabel=label)
        ax.xaxis.set_major_locator(ticker.LogLocator(base=2))
        ax.xaxis.set_major_formatter(ticker.ScalarFormatter())
        ax.xaxis.set_minor_formatter(ticker.NullFormatter())
    pca = sorted((r["l0"], r["pca_ev@l0"]) for r in rows if r["pca_ev@l0"] is not None)
    if pca:
        axes[0].plot(*zip(*pca), "k--", lw=1, label="PCA, k = L0 (fit on train)")
    axes[0].axhline(GOAL["min_explained_variance"], color="grey", ls=":", lw=1)
    axes[1].axhline(GOAL["min_recovered_vs_mean"], color="grey", ls=":", lw=1)
    axes[2].axhline(GOAL["max_dead_fraction"], color="grey", ls=":", lw=1)
    for mode in modes:
        axes[0].scatter([], [], c=colours[mode], label=f"mode {mode}")
    for arch in dict.fromkeys(r["architecture"] for r in rows):
        axes[0].scatter([], [], c="w", edgecolors="k", marker=MARKERS.get(arch, "x"), label=arch)
    axes[0].legend(fontsize=7)
    fig.suptitle("Fine-tuned SAEs on held-out VLA residuals (black edge: meets the goal)")
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)
