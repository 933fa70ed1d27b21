"""The paper's fine-tuning sweep (appendix 8.3): lr x L1 x normalisation, widened to fine-tuning
modes x k, with a results table, loss curves, the L0-versus-MSE frontier and the
four-metric frontier of :mod:`sae.frontier` (L0, explained variance, action fidelity, dead
fraction, with PCA at k = L0 fitted on the training store). Resumable: a point whose ``result.json`` exists is
skipped (if it was made from the same base SAE, store and evaluation store, by their digests, and
the same configuration), and an interrupted point resumes from its checkpoint.

The L1 axis is the base SAE's own sparsity coefficient (:func:`sae.finetune.sparsity_coefficient`):
``l1_coefficient`` for standard / gated SAEs (default grid :data:`L1S`), ``l0_coefficient`` for
JumpReLU (no default grid: L1 values are on another scale, so ``l1s`` must be given), and none for
TopK-style SAEs (the grid is lr x normalisation; giving ``l1s`` is refused). Point names and the
loss-curve legends say which it is (``lr0.0001_l13e-05_none``, ``lr0.0001_l00.5_none``,
``lr0.0001_none``). TopK / BatchTopK bases have a ``k`` axis instead (``ks``; default the base's k;
``lr0.001_k32_none``); modes other than ``encoder`` end the name (``lr0.001_k32_none_full``).
With a :class:`FidelitySpec` every point also gets action fidelity on the same logged frames.

Layout of ``out/``::

    sweep.json                    inputs (base SAE weights digest, store fingerprints), where it scored
    points/<name>/result.json     config, inputs, scored_on, metrics (raw space, comparable across
                                  normalisations), history
    points/<name>/checkpoints/    while the point runs
    points/<name>/sae/            the fine-tuned SAE (only with ``keep_saes``)
    results.csv, results.md       one row per point; ``*`` marks the L0-MSE Pareto front
    loss_curves.png, frontier.png
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from interp.activations import ActivationStore, demo_frames
from interp.adapters.inspect import load_adapter
from interp.models import resolve_model
from rollouts.datasets import demo_files, source_sha256
from sae.finetune import (
    MODES,
    NORMALIZATIONS,
    FinetuneConfig,
    base_training_architecture,
    finetune_encoder,
    sparsity_coefficient,
)
from sae.frontier import sae_frontier_rows, write_sae_frontier
from sae.io import load_sae, sae_provenance, save_sae
from sae.metrics import FidelityProbe, evaluate_sae, pca_at, pca_heldout_curve
from sae.train import K_ARCHITECTURES
from vla_steer.errors import ModelError, UnknownNameError
from vla_steer.executors import make_executor
from vla_steer.files import (
    file_sha256,
    identity_changes,
    read_json_object,
    save_figure,
    tree_sha256,
    write_json_atomic,
    write_text_atomic,
)

LRS = (3e-5, 1e-4, 3e-4)
L1S = (1e-5, 3e-5, 1e-4)
COLUMNS = (
    "name",
    "lr",
    "l1",
    "normalization",
    "mse",
    "explained_variance",
    "cosine",
    "l0",
    "dead_fraction",
    "dense_fraction@0.1",
    "shrinkage",
    "final_loss",
    "pareto",
    "mode",
    "k",
    "recovered_vs_zero",
    "recovered_vs_mean",
    "pca_ev@l0",
)


@dataclass(frozen=True)
class FidelitySpec:
    """Action fidelity for every sweep point: the policy, logged demos (every ``stride``-th step,
    at most ``frames`` frames), at the store's layer and positions."""

    model: str
    demos: str
    frames: int = 150
    stride: int = 5
    trust_remote_code: bool = False  # build a model directory that ships its own Python code


@dataclass
class SweepConfig:
    """The grid and what each point shares (``base``: epochs, batch size, seed, ...)."""

    lrs: tuple[float, ...] = LRS
    l1s: tuple[float | None, ...] | None = None  # None: the base architecture's default (see above)
    normalizations: tuple[str, ...] = ("none", "l2", "expected_average")
    base: Any = None  # a FinetuneConfig; None: FinetuneConfig(epochs=1)
    eval_max_rows: int | None = None
    keep_saes: bool = False
    sparsity_term: str | None = "l1"  # the base's sparsity term (l1, l0; None: none): set by for_base
    modes: tuple[str, ...] = ("encoder",)
    ks: tuple[float | None, ...] | None = None  # topk / batchtopk bases; None: the base's k
    fidelity: FidelitySpec | None = None

    def for_base(self, base: Any) -> SweepConfig:
        """This grid with its L1 axis resolved against the base SAE (a :class:`sae.io.LoadedSAE`),
        refusing values the base's architecture would ignore."""
        arch = (self.base.architecture if self.base is not None else None) or base_training_architecture(base)
        if self.ks is not None and arch not in K_ARCHITECTURES:
            raise ModelError(
                f"--ks {','.join(f'{k:g}' for k in self.ks if k is not None)}: the number of active "
                f"latents of a topk / batchtopk SAE; base SAE {base.path or '(in memory)'} fine-tunes as "
                f"{arch}, which would ignore it: leave it out"
            )
        given = [v for v in self.l1s or () if v is not None]
        resolved = sparsity_coefficient(base, given[0] if given else None, "--l1s", arch)  # raises where there is none
        if resolved.term is None:
            return replace(self, l1s=(None,), sparsity_term=None, ks=self.ks or (None,))
        if not given and self.l1s is None and resolved.term != "l1":
            raise ModelError(
                f"base SAE {base.path or '(in memory)'} is a {base.architecture} SAE: the sweep's L1 axis "
                f"sets its {resolved.field} ({resolved.value:g} by default), on another scale than the "
                f"default L1 grid {', '.join(f'{v:g}' for v in L1S)}; give the values (--l1s)"
            )
        return replace(self, l1s=self.l1s if self.l1s is not None else L1S, sparsity_term=resolved.term, ks=(None,))

    def finetune_configs(self) -> list[tuple[str, Any]]:
        base = self.base or FinetuneConfig(epochs=1)
        for value, valid, what in (
            (self.normalizations, NORMALIZATIONS, "normalization"),
            (self.modes, MODES, "fine-tuning mode"),
        ):
            for item in value:
                if item not in valid:
                    raise UnknownNameError(what, item, list(valid))
        points = []
        for mode in self.modes:
            for norm in self.normalizations:
                for lr in self.lrs:
                    for l1 in self.l1s if self.l1s is not None else L1S:
                        for k in self.ks or (None,):
                            points.append(
                                (
                                    self._name(lr, l1, k, norm, mode),
                                    replace(base, lr=lr, l1_coefficient=l1, normalization=norm, mode=mode, k=k),
                                )
                            )
        return points

    def _name(self, lr: float, l1: float | None, k: float | None, norm: str, mode: str) -> str:
        axis = ("" if l1 is None else f"_{self.sparsity_term or 'l1'}{l1:g}") + ("" if k is None else f"_k{k:g}")
        return f"lr{lr:g}{axis}_{norm}" + ("" if mode == "encoder" else f"_{mode}")


@dataclass
class SweepResult:
    rows: list[dict[str, Any]]
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    files: dict[str, Path] = field(default_factory=dict)
    scored_on: str = "held-out store"  # or TRAINING_STORE: the metrics are in-sample


#: ``scored_on`` without an evaluation store: the metrics are measured on the rows trained on.
TRAINING_STORE = "training store (no --eval-acts: in-sample metrics)"


def sweep_inputs(
    sae_dir: Path | str, acts: Path | str, eval_acts: Path | str | None, fidelity: FidelitySpec | None = None
) -> dict[str, Any]:
    """What every point is made from, by content: the base SAE's weights and cfg digests, the
    stores' fingerprints (identity, shape, first/last-chunk hash; paths left out, files may move)
    and, with action fidelity, the policy's weights and the demos' digests and the frame choice."""
    sae_dir = Path(sae_dir)
    base = {k: v for k, v in sae_provenance(load_sae(sae_dir, training=True)).items() if k != "path"}
    if (sae_dir / "cfg.json").is_file():
        base["cfg_sha256"] = file_sha256(sae_dir / "cfg.json")

    def fingerprint(path: Path | str) -> dict[str, Any]:
        store = ActivationStore(path)
        try:
            return {k: v for k, v in store.fingerprint().items() if k != "path"}
        finally:
            store.close()

    inputs = {
        "base_sae": base,
        "store": fingerprint(acts),
        "eval_store": "training store" if eval_acts is None else fingerprint(eval_acts),
    }
    if fidelity is not None:
        inputs["fidelity"] = fidelity_inputs(fidelity)
    return inputs


def fidelity_inputs(spec: FidelitySpec) -> dict[str, Any]:
    """The content behind a :class:`FidelitySpec` (weights digest, demo files' digest, frames, stride)."""
    model = resolve_model(spec.model)
    if not model.is_dir():
        raise ModelError(
            f"--model {spec.model}: not a model directory; expected the policy the stores were collected from"
        )
    return {
        "model_weights_sha256": tree_sha256(model, (".safetensors",), exclude=("golden.safetensors",)),
        "demos_sha256": [source_sha256(f) for f in demo_files(spec.demos)],
        "frames": spec.frames,
        "stride": spec.stride,
    }


def fidelity_probe(spec: FidelitySpec, store: Any) -> Any:
    """A :class:`sae.metrics.FidelityProbe` for ``spec`` at ``store``'s layer and positions."""
    from itertools import islice

    frames = islice(demo_frames(spec.demos, stride=spec.stride), spec.frames)
    return FidelityProbe(
        load_adapter(spec.model, spec.trust_remote_code),
        frames,
        int(store.attrs["layer"]),
        str(store.attrs["positions"]),
    )


def run_point(
    name: str,
    config: Any,
    sae_dir: Path,
    store: Any,
    eval_store: Any,
    point_dir: Path,
    sweep: SweepConfig,
    quiet: bool,
    inputs: dict[str, Any] | None = None,
    scored_on: str = "held-out store",
    probe: Any = None,
) -> dict[str, Any]:
    """Fine-tune and evaluate one point (with ``probe``, a :class:`sae.metrics.FidelityProbe`,
    also its action fidelity); write its ``result.json`` last (the "finished" mark). What is scored
    is the SAE as saved and read back (a BatchTopK SAE as the JumpReLU SAE sae-lens saves it as,
    not its batch-level training activation); it is kept in ``<point>/sae`` with ``keep_saes``."""
    import shutil

    base = load_sae(sae_dir, training=True)
    result = finetune_encoder(base, store, config, checkpoint_dir=point_dir / "checkpoints", quiet=quiet)
    saved = save_sae(
        result.sae,
        point_dir / "sae",
        sparsity=result.sparsity,
        input_scale=result.input_scale,
        provenance=result.provenance,
        store=store,
    )
    trained = load_sae(saved)
    metrics = evaluate_sae(trained, eval_store, max_rows=sweep.eval_max_rows)
    fidelity = probe.score(trained) if probe is not None else None
    if not sweep.keep_saes:
        shutil.rmtree(saved)
    record = {
        "name": name,
        "config": asdict(config),
        "inputs": inputs,
        "scored_on": scored_on,
        "metrics": metrics,
        "history": result.history,
        "sparsity_coefficient": result.provenance.get("sparsity_coefficient"),
        "architecture": result.provenance.get("architecture"),
        "k": result.provenance.get("k"),
        "action_fidelity": fidelity,
    }
    write_json_atomic(point_dir / "result.json", record)
    return record


def _finished(point_dir: Path, name: str, config: Any, inputs: dict[str, Any] | None = None) -> dict[str, Any] | None:
    """The point's saved result, if it finished with this same configuration and inputs."""
    path = point_dir / "result.json"
    if not path.is_file():
        return None
    record = read_json_object(path, ModelError, "delete that point's directory to run it again")
    if record.get("config") != json.loads(json.dumps(asdict(config))):
        raise ModelError(
            f"{path}: point {name} finished with a different configuration; use another --out "
            "or delete that point's directory"
        )
    if inputs is not None:
        changes = identity_changes({"inputs": record.get("inputs")}, {"inputs": inputs})
        if changes:
            more = f" (and {len(changes) - 3} more)" if len(changes) > 3 else ""
            raise ModelError(
                f"{path}: point {name} was made from other inputs: {'; '.join(changes[:3])}{more}; "
                "use another --out or delete the sweep's points/"
            )
    return record


def run_sweep(
    sae_dir: Path | str,
    acts: Path | str,
    out: Path | str,
    config: SweepConfig = SweepConfig(),
    *,
    eval_acts: Path | str | None = None,
    quiet: bool = False,
    executor: str = "local",
    workers: int = 1,
    address: str | None = None,
) -> SweepResult:
    """Run every point of the grid (skipping finished ones) on an executor, then tables and figures.

    Each point writes only inside its own directory, so points can run on any worker (a process of
    the local pool or a Ray actor) and a sweep resumes the same way whichever ran it.
    """
    out, sae_dir = Path(out), Path(sae_dir)
    inputs = sweep_inputs(sae_dir, acts, eval_acts, config.fidelity)  # also validates the base SAE first
    config = config.for_base(load_sae(sae_dir, training=True))  # the L1 axis, for the base's architecture
    scored_on = TRAINING_STORE if eval_acts is None else f"held-out store {eval_acts}"
    done, pending = {}, []
    for name, point in config.finetune_configs():
        record = _finished(out / "points" / name, name, point, inputs)
        if record is None:
            pending.append((name, point))
        else:
            done[name] = record
    skipped = list(done)
    worker_args = (str(sae_dir), str(acts), str(eval_acts or acts), str(out), config, quiet, inputs, scored_on)
    from tqdm.auto import tqdm

    # The point counter (finished points count from the start, so a resume shows where it stands).
    bar = tqdm(total=len(done) + len(pending), initial=len(done), desc="sae sweep", unit="point", disable=quiet)
    try:
        for record in make_executor(executor, workers, address).map_unordered(
            _init_sweep_worker, worker_args, _run_sweep_point, pending
        ):
            done[record["name"]] = record
            metrics = record.get("metrics") or {}
            bar.set_postfix_str(
                f"{record['name']}: mse {metrics.get('mse', float('nan')):.3g}, "
                f"L0 {metrics.get('l0', float('nan')):.1f}",
                refresh=False,
            )
            bar.update(1)
    finally:
        bar.close()
        _close_sweep_worker()  # a one-worker run opened the stores in this process
    records = [done[name] for name, _ in config.finetune_configs()]
    pca = _pca_curve(acts, eval_acts)
    rows = table_rows(records, pca)
    files = write_tables(rows, out)
    files.update(write_figures(records, rows, out))
    files["sweep"] = write_json_atomic(
        out / "sweep.json",
        {
            "inputs": inputs,
            "scored_on": scored_on,
            "points": [name for name, _ in config.finetune_configs()],
            "pca_explained_variance": pca,
        },
    )
    files.update(write_sae_frontier(sae_frontier_rows([out]), out))
    return SweepResult(rows, [name for name, _ in pending], skipped, files, scored_on)


def _pca_curve(acts: Path | str, eval_acts: Path | str | None) -> list[float]:
    """PCA fitted on the training store, scored on the evaluation store, for k = 1..d."""
    with ActivationStore(acts) as fit, ActivationStore(eval_acts or acts) as score:
        return pca_heldout_curve(fit, score)


_SWEEP_WORKER: dict[str, Any] = {}


def _init_sweep_worker(
    sae_dir: str,
    acts: str,
    eval_acts: str,
    out: str,
    config: SweepConfig,
    quiet: bool,
    inputs: dict[str, Any] | None = None,
    scored_on: str = "held-out store",
) -> None:
    """Open the stores once per worker (they are read-only here)."""
    _SWEEP_WORKER.update(
        sae_dir=Path(sae_dir),
        store=ActivationStore(acts),
        eval_store=ActivationStore(eval_acts),
        out=Path(out),
        config=config,
        quiet=quiet,
        inputs=inputs,
        scored_on=scored_on,
    )
    if config.fidelity is not None:
        _SWEEP_WORKER["probe"] = fidelity_probe(config.fidelity, _SWEEP_WORKER["store"])


def _close_sweep_worker() -> None:
    for key in ("store", "eval_store"):
        if key in _SWEEP_WORKER:
            _SWEEP_WORKER[key].close()
    _SWEEP_WORKER.clear()


def _run_sweep_point(item: tuple[str, Any]) -> dict[str, Any]:
    name, point = item
    w = _SWEEP_WORKER
    return run_point(
        name,
        point,
        w["sae_dir"],
        w["store"],
        w["eval_store"],
        w["out"] / "points" / name,
        w["config"],
        w["quiet"],
        w.get("inputs"),
        w.get("scored_on", "held-out store"),
        w.get("probe"),
    )


# --------------------------------------------------------------------------------------------
# Tables and figures
# --------------------------------------------------------------------------------------------
def pareto_front(points: list[tuple[float, float]]) -> list[bool]:
    """Which ``(l0, mse)`` points no other point beats in both (lower is better in both)."""
    return [not any(o[0] <= p[0] and o[1] <= p[1] and o != p for o in points) for p in points]


def table_rows(records: list[dict[str, Any]], pca: list[float] | None = None) -> list[dict[str, Any]]:
    """One row per point; ``pca``: explained variance of PCA with k = 1..d components (entry k - 1),
    read at k = round(L0)."""
    rows = []
    for r in records:
        m, c = r["metrics"], r["config"]
        final = r["history"][-1]["loss"] if r["history"] else float("nan")
        fidelity = r.get("action_fidelity") or {}
        rows.append(
            {
                "name": r["name"],
                "lr": c["lr"],
                "l1": c["l1_coefficient"],
                "normalization": c["normalization"],
                **{k: m.get(k, float("nan")) for k in COLUMNS[4:11]},
                "final_loss": final,
                "mode": c.get("mode", "encoder"),
                "k": r.get("k", c.get("k")),
                "recovered_vs_zero": fidelity.get("recovered_vs_zero"),
                "recovered_vs_mean": fidelity.get("recovered_vs_mean"),
                "pca_ev@l0": pca_at(pca, m["l0"]),
            }
        )
    front = pareto_front([(row["l0"], row["mse"]) for row in rows])
    for row, on in zip(rows, front):
        row["pareto"] = on
    return rows


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    return (
        f"{value:.4g}" if isinstance(value, float) else ("*" if value is True else "" if value is False else str(value))
    )


def _point_label(record: dict[str, Any]) -> str:
    """Legend of one point: its lr and its sparsity coefficient by the architecture's own name."""
    c, sparsity = record["config"], record.get("sparsity_coefficient") or {}
    if sparsity.get("field"):
        return f"lr {c['lr']:g}, {sparsity['field']} {sparsity['value']:g}"
    return f"lr {c['lr']:g}" + (f", L1 {c['l1_coefficient']:g}" if c.get("l1_coefficient") is not None else "")


def write_tables(rows: list[dict[str, Any]], out: Path) -> dict[str, Path]:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    md = ["| " + " | ".join(COLUMNS[1:]) + " |", "|" + "---|" * (len(COLUMNS) - 1)]
    md += ["| " + " | ".join(_fmt(row[c]) for c in COLUMNS[1:]) + " |" for row in rows]
    paths = {"csv": out / "results.csv", "markdown": out / "results.md"}
    for key, text in (("csv", buf.getvalue()), ("markdown", "\n".join(md) + "\n")):
        write_text_atomic(paths[key], text)
    return paths


def write_figures(records: list[dict[str, Any]], rows: list[dict[str, Any]], out: Path) -> dict[str, Path]:
    """Loss curves (MSE per logged step, one panel per normalisation) and the L0-MSE frontier."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    norms = list(dict.fromkeys(r["config"]["normalization"] for r in records))
    fig, axes = plt.subplots(1, len(norms), figsize=(5 * len(norms), 3.6), squeeze=False, sharey=True)
    for ax, norm in zip(axes[0], norms):
        for r in (r for r in records if r["config"]["normalization"] == norm):
            h = r["history"]
            ax.plot([e["step"] for e in h], [e["mse"] for e in h], label=_point_label(r))
        ax.set(title=f"normalization: {norm}", xlabel="step", yscale="log")
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("training MSE per token (the mode's loss space)")
    frontier, ax = plt.subplots(figsize=(5.5, 4))
    for norm in norms:
        sub = [r for r in rows if r["normalization"] == norm]
        ax.scatter([r["l0"] for r in sub], [r["mse"] for r in sub], label=norm)
    front = sorted((r["l0"], r["mse"]) for r in rows if r["pareto"])
    ax.plot(*zip(*front), "k--", lw=1, label="Pareto front")
    ax.set(
        xlabel="L0 (active latents per token)",
        ylabel="MSE (per element, raw space)",
        yscale="log",
        title="fine-tuned SAEs: sparsity vs reconstruction",
    )
    ax.legend(fontsize=7)
    paths = {"loss_curves": out / "loss_curves.png", "frontier": out / "frontier.png"}
    for key, figure in (("loss_curves", fig), ("frontier", frontier)):
        figure.tight_layout()
        save_figure(figure, paths[key], dpi=120)
    return paths
