"""`vla-steer demo` end to end on micro sizes: every stage runs, its index page says what the run's
JSON files say (checked number by number, read back with json / yaml), the page renders in
headless Chromium, a rerun resumes; and the example experiment spec of docs/experiments.md runs for
real on the files the demo wrote (one episode per condition point)."""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from steering.demo.stages import DemoConfig, run_demo

GUIDE = Path(__file__).resolve().parents[2] / "docs" / "experiments.md"  # the experiment spec reference
STAGES = (
    "collect contrast demos",
    "value vectors + clusters",
    "activations (base LM, VLA)",
    "stage-1 SAE + encoder fine-tune",
    "segmentation",
    "steering vectors",
    "entanglement",
    "closed-loop experiment",
    "report",
)


# ----- a micro tiny VLA and its base LM, saved the way train-policy saves them --------------------
@pytest.fixture(scope="module")
def micro_models(tmp_path_factory) -> tuple[Path, Path]:
    """A randomly initialised micro TinyVLA (d_model 32, 2 layers, d_ffn 64, 32x32 cameras) and its
    Llama decoder saved as the base LM, with a corpus tokenizer that holds the demo's concept words."""
    from interp.models.corpus import build_corpus
    from interp.models.tiny_vla import NormStats, TinyVLA, TinyVLAConfig, save_base_lm
    from interp.models.tokenizer import train_tokenizer

    root = tmp_path_factory.mktemp("micro_models")
    tokenizer = train_tokenizer(build_corpus(seed=0, n_sentences=800))
    rng = np.random.default_rng(0)
    stats = NormStats.from_arrays(rng.uniform(-0.8, 0.8, (200, 7)), rng.normal(0, 0.1, (200, 9)))
    stats = stats.with_scene(["bowl.x", "bowl.y", "drawer"], rng.normal(0, 0.05, (200, 3)))
    config = TinyVLAConfig(
        vocab_size=len(tokenizer),
        d_model=32,
        n_layers=2,
        n_heads=2,
        n_kv_heads=2,
        d_ffn=64,
        image_size=32,
        cameras=("agentview", "eye_in_hand"),
        image_tokens=(4, 2),
        encoder_channels=(8, 16),
        scene_dim=3,
    )
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = TinyVLA(config, tokenizer, stats)
        model.language_model.lm_head.weight.data.mul_(30)  # well-separated greedy choices
    model.eval().save_pretrained(root / "vla")
    save_base_lm(model.language_model, tokenizer, root / "base_lm")
    return root / "vla", root / "base_lm"


@pytest.fixture(scope="module")
def demo_run(micro_models, tmp_path_factory) -> tuple[Path, list[str]]:
    """The micro demo, written where the guide's example spec expects it: <root>/runs/demo."""
    vla, base = micro_models
    out = tmp_path_factory.mktemp("demo_root") / "runs" / "demo"
    lines: list[str] = []
    index = run_demo(DemoConfig(out, seed=0, workers=1, model=vla, base_lm=base, micro=True), echo=lines.append)
    assert index == out / "index.html"
    return out, lines


# ----- the index page, parsed ------------------------------------------------------------------------
class _Page(HTMLParser):
    """Text, links, images and table rows (``data-condition``) of the index page."""

    def __init__(self):
        super().__init__()
        self.text: list[str] = []
        self.links: list[str] = []
        self.images: list[str] = []
        self.rows: dict[str, list[str]] = {}
        self.tables: dict[str, list[list[str]]] = {}
        self._row: list[str] | None = None
        self._row_id: str | None = None
        self._table: str | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "a" and attrs.get("href"):
            self.links.append(attrs["href"])
        if tag == "img":
            self.images.append(attrs["src"])
        if tag == "table":
            self._table = attrs.get("id")
            self.tables.setdefault(self._table, [])
        if tag == "tr":
            self._row, self._row_id = [], attrs.get("data-condition")
        if tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None and self._row is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        if tag == "tr" and self._row is not None:
            if self._row_id:
                self.rows[self._row_id] = self._row
            if self._table is not None:
                self.tables[self._table].append(self._row)
            self._row = None
        if tag == "table":
            self._table = None

    def handle_data(self, data):
        self.text.append(data)
        if self._cell is not None:
            self._cell.append(data)


def _page(out: Path) -> _Page:
    page = _Page()
    page.feed((out / "index.html").read_text())
    page.full_text = re.sub(r"\s+", " ", "".join(page.text))
    return page


def test_every_stage_runs_and_writes_its_files(demo_run):
    out, lines = demo_run
    for stage in STAGES:
        assert any(line.startswith(f"[done] {stage}") for line in lines), (stage, lines)
    for rel in (
        "demos/open_drawer.hdf5",
        "value_vectors/action_token_fraction.json",
        "clusters/fast.yaml",
        "clusters/tsne_fast.png",
        "acts/vla.h5",
        "saes/vla_ft/cfg.json",
        "saes/eval_vla_ft_on_vla.json",
        "manifests/open.json",
        "vectors/open.safetensors",
        "entanglement/scores.json",
        "experiment/summary.json",
        "experiment/report.html",
        "stage_times.json",
        "index.html",
    ):
        assert (out / rel).is_file(), rel
    summary = json.loads((out / "experiment" / "summary.json").read_text())
    assert {"unsteered", "fast@alpha=6.0", "slow@alpha=6.0", "open_vector@alpha=2.0"} <= set(summary["conditions"])
    crashed = {p: s["errors"] for p, s in summary["conditions"].items() if s["errors"]}
    assert not crashed, crashed


def test_the_index_page_says_what_the_json_files_say(demo_run):
    out, _ = demo_run
    page = _page(out)
    assert "not available" not in page.full_text
    # the experiment table: one row per condition point, numbers as summary.json holds them
    summary = json.loads((out / "experiment" / "summary.json").read_text())
    assert set(page.rows) == set(summary["conditions"])
    for point, s in summary["conditions"].items():
        cells = page.rows[point]
        n = s["episodes"] - s["errors"]
        low, high = s["success_ci95"]
        assert cells[0] == point
        assert cells[1] == f"{s['successes']}/{n} ({round(low * 100)}-{round(high * 100)} %)", cells
        assert cells[2].startswith(f"{s['displacement_per_step'] * 1000:.2f} mm"), cells
    for comp in summary["comparisons"]:
        if comp["baseline"] == "unsteered":
            rel = comp["displacement_per_step"]["relative_difference"]
            assert page.rows[comp["condition"]][3].startswith(f"{rel * 100:+.1f} %"), comp["condition"]
        else:  # the matched control is named in its row, with its own comparison
            cell = page.rows[comp["condition"]][5]
            assert comp["baseline"] in cell, (comp, cell)
    # the entanglement table: E and intervals of scores.json
    scores = json.loads((out / "entanglement" / "scores.json").read_text())["scores"]
    shown = {(row[0], row[1]): row for row in page.tables["entanglement"][1:]}
    residual = [s for s in scores if s["method"] == "residual"]
    assert len(residual) == 3
    for s in residual:
        row = shown[(f"{s['pair'][0]} / {s['pair'][1]}", "residual")]
        assert row[2] == f"{s['E']:.3f}"
        assert row[3].startswith(f"[{s['ci95'][0]:.3f}, {s['ci95'][1]:.3f}]")
        assert row[4] == f"{s['null_random']['p95']:.3f}"
    above = sum(s["E"] > s["null_random"]["p95"] for s in scores)
    assert f"{above} of {len(scores)} scores exceed the 95th percentile of random directions" in page.full_text
    # one sentence per stage, with the stage's own numbers
    fraction = json.loads((out / "value_vectors" / "action_token_fraction.json").read_text())["overall_fraction"]
    assert f"{fraction:.1%} are dominated by action tokens" in page.full_text
    for name in ("base", "vla_ft"):
        ev = json.loads((out / "saes" / f"eval_{name}_on_vla.json").read_text())["metrics"]["explained_variance"]
        assert f"explains {ev:.3f} of the variance" in page.full_text or f"explains {ev:.3f} at L0" in page.full_text
    fast = yaml.safe_load((out / "clusters" / "fast.yaml").read_text())
    assert f"fast {len(fast['neurons'])} (" in page.full_text
    for concept in ("open", "on", "front"):
        manifest = json.loads((out / "manifests" / f"{concept}.json").read_text())
        assert f"{concept}: {manifest['dim_name']} ({len(manifest['segments'])} segments)" in page.full_text
    import h5py

    with h5py.File(out / "acts" / "vla.h5", "r") as f:
        assert f"{int(f.attrs['n_rows']):,} from the VLA" in page.full_text
    times = json.loads((out / "stage_times.json").read_text())
    assert set(times) >= set(STAGES)
    # every link and image points at a file of the run
    for target in page.links + page.images:
        assert (out / target).exists(), target
    assert {
        "clusters/tsne_fast.png",
        "value_vectors/action_token_fraction.png",
        "manifests/open.png",
        "entanglement/entanglement_residual.png",
    } <= set(page.images)
    assert "experiment/report.html" in page.links


def test_the_index_page_renders_in_headless_chromium(demo_run, tmp_path):
    from steering.screenshot import screenshot

    out, _ = demo_run
    check = screenshot(out / "index.html", tmp_path / "index.png", full_page=True)
    assert check.title == "vla-steer demo: what it found"
    assert len(check.images) >= 6 and not check.broken_images, check.images
    assert not check.errors, check.errors
    assert (tmp_path / "index.png").stat().st_size > 20_000


def test_a_rerun_skips_every_stage_and_keeps_the_stage_times(demo_run, micro_models):
    out, _ = demo_run
    vla, base = micro_models
    before = json.loads((out / "stage_times.json").read_text())
    lines: list[str] = []
    run_demo(DemoConfig(out, workers=1, model=vla, base_lm=base, micro=True), echo=lines.append)
    assert sum(line.startswith("[skip]") for line in lines) == len(STAGES), lines
    assert json.loads((out / "stage_times.json").read_text()) == before
    page = (out / "index.html").read_text()
    assert f"({before['closed-loop experiment']:.0f} s)" in page


def test_vectors_cli_quiet_prints_only_the_output_path(demo_run, micro_models, tmp_path, cli):
    out, _ = demo_run
    vla, _ = micro_models
    args = [
        "vectors",
        str(vla),
        "--manifest",
        str(out / "manifests" / "open.json"),
        "--concept",
        "open",
        "--layer",
        "1",
        "--stride",
        "4",
    ]
    loud = cli(*args, "--out", str(tmp_path / "loud.safetensors"))
    assert loud.code == 0 and "vectors open L1" in loud.err and "residual" in loud.out
    quiet = cli(*args, "--out", str(tmp_path / "quiet.safetensors"), "--quiet")
    assert quiet.code == 0 and quiet.out.strip() == f"-> {tmp_path / 'quiet.safetensors'}" and quiet.err == ""


# ----- the example experiment spec and key reference of docs/experiments.md -------------------------------
def _guide_spec() -> dict:
    text = GUIDE.read_text()
    block = text.split("<!-- example-spec", 1)[1].split("```yaml\n", 1)[1].split("```", 1)[0]
    return yaml.safe_load(block)


def _guide_key_table() -> set[str]:
    """The first column of the table after the spec-keys marker (up to the first blank line)."""
    lines = GUIDE.read_text().split("<!-- spec-keys", 1)[1].splitlines()[1:]
    table = lines[: lines.index("")]
    return {re.match(r"\| `([^`]+)`", line)[1] for line in table if line.startswith("| `")}


def test_the_guide_key_reference_names_exactly_the_keys_a_spec_takes():
    from steering.experiment.spec import CONDITION_KEYS, SPEC_KEYS

    spec = _guide_spec()
    assert {c["type"] for c in spec["conditions"]} == set(CONDITION_KEYS)  # every condition kind
    documented = _guide_key_table()
    accepted = set(SPEC_KEYS) | set().union(*CONDITION_KEYS.values())
    assert documented == accepted, (sorted(documented - accepted), sorted(accepted - documented))
    used = set(spec) | set().union(*(set(c) for c in spec["conditions"]))
    assert used <= accepted


def _expected_labels(conditions: list[dict]) -> set[str]:
    """The labels as docs/experiments.md says they are formed: name, '@', grid values in the order alpha, size."""
    by_name = {c["name"]: c for c in conditions}
    labels = set()
    for c in conditions:
        source = by_name[c["matched_to"]] if "matched_to" in c else c
        axes = [("alpha", source.get("alpha")), ("size", source.get("sizes"))]
        axes = [(k, v if isinstance(v, list) else [v]) for k, v in axes if v is not None]
        combos = [[]]
        for key, values in axes:
            combos = [combo + [f"{key}={v}"] for combo in combos for v in values]
        labels |= {c["name"] + ("@" + ",".join(combo) if combo else "") for combo in combos}
    return labels


def test_the_guide_example_spec_runs_one_episode_per_point(demo_run, micro_models, cli, tmp_path_factory):
    out, _ = demo_run
    vla, _ = micro_models
    root = out.parent.parent  # the spec's folder: its paths are runs/demo/...
    spec = _guide_spec()
    for condition in spec["conditions"]:  # files the guide names must be files the demo wrote
        for key in ("clusters", "vectors", "sae"):
            if key in condition:
                assert (root / condition[key]).exists(), condition[key]
    expected = _expected_labels(spec["conditions"])
    # micro sizes: the micro model (2 layers: layer 1, 64 SAE features), one task, 1 episode, 3 steps
    spec.update(model=str(vla), tasks=spec["tasks"][:1], episodes=1, max_steps=3, gifs=0)
    for condition in spec["conditions"]:
        if "layer" in condition:
            condition["layer"] = 1
        if "feature" in condition:
            condition["feature"] = 3
    (root / "spec.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    assert (
        cli(
            "steer-spec",
            "--vectors",
            root / "runs/demo/vectors/open.safetensors",
            "--model",
            vla,
            "--alpha",
            "2",
            "--out",
            root / "runs/demo/open_steer.yaml",
        ).code
        == 0
    )  # the spec condition's file
    run = cli("experiment", "run", root / "spec.yaml", "--out", root / "runs" / "example", "--quiet")
    assert run.code == 0, run.err
    records = [json.loads(line) for line in (root / "runs" / "example" / "episodes.jsonl").read_text().splitlines()]
    assert {r["condition"] for r in records} == expected
    assert len(records) == len(expected)  # one episode per point
    assert [r["condition"] for r in records if r["error"] is not None] == []
    assert all(r["length"] == 3 for r in records)
    # the run's spec.json runs the same experiment again, from another folder (its base_dir resolves the paths)
    again = tmp_path_factory.mktemp("again")
    run = cli("experiment", "run", root / "runs" / "example" / "spec.json", "--out", again / "example", "--quiet")
    assert run.code == 0, run.err
    rerun = [json.loads(line) for line in (again / "example" / "episodes.jsonl").read_text().splitlines()]
    key = lambda r: (r["condition"], r["task"], r["episode"])  # noqa: E731
    assert [(key(r), r["actions"]) for r in sorted(rerun, key=key)] == [
        (key(r), r["actions"]) for r in sorted(records, key=key)
    ]


def test_the_old_sae_feature_key_value_still_reads_as_alpha(demo_run, micro_models):
    from steering.experiment.validation import parse_spec

    out, _ = demo_run
    sae = str(out / "saes" / "vla_ft")
    new = {
        "model": str(micro_models[0]),
        "tasks": ["stove_on"],
        "conditions": [{"name": "f", "type": "sae_feature", "sae": sae, "feature": 1, "layer": 1, "alpha": [3.0]}],
    }
    old = json.loads(json.dumps(new))
    old["conditions"][0]["value"] = old["conditions"][0].pop("alpha")
    with pytest.warns(FutureWarning, match="'value' is deprecated, use 'alpha'"):
        parsed = parse_spec(old)
    assert [p.id for p in parsed.grid()] == [p.id for p in parse_spec(new).grid()] == ["f@alpha=3.0"]
    both = json.loads(json.dumps(new))
    both["conditions"][0]["value"] = 3.0
    with pytest.raises(Exception, match="gives both 'value' and 'alpha'"):
        parse_spec(both)


# ----- the same demo on a micro tiny pi0.5 ---------------------------------------------------------
@pytest.fixture(scope="module")
def micro_pi05(tmp_path_factory) -> Path:
    """A randomly initialised micro tiny pi0.5 (knowledge expert width 48, 3 layers; 32x32 cameras) with
    its Gemma base LM in ``base_lm/``, where ``vla-steer train-pi05`` puts it."""
    from dataclasses import replace

    from transformers import GemmaForCausalLM

    from interp.models.corpus import build_corpus
    from interp.models.tiny_pi05 import TinyPI05Config, TinyPI05Policy, save_pi05
    from interp.models.tiny_vla import save_base_lm
    from interp.models.train_pi05 import pi05_tokenizer

    root = tmp_path_factory.mktemp("micro_pi05") / "pi05"
    tokenizer = pi05_tokenizer(build_corpus(seed=0, n_sentences=800))
    config = TinyPI05Config(
        vocab_size=len(tokenizer),
        width=48,
        depth=3,
        ffn=96,
        head_dim=16,
        expert_width=32,
        expert_ffn=64,
        image_size=32,
        vision_width=32,
        vision_depth=1,
        chunk=4,
        denoise_steps=2,
    )
    with torch.random.fork_rng():
        torch.manual_seed(0)
        base = GemmaForCausalLM(config.gemma()).eval()
        base.model.embed_tokens.weight.data.mul_(30)  # well-separated greedy choices (golden)
        policy = TinyPI05Policy(replace(config), tokenizer)
    policy.model.language_model.load_state_dict(base.model.state_dict())
    save_base_lm(base, tokenizer, root / "base_lm")
    save_pi05(policy.eval(), root)
    return root


def test_the_demo_runs_on_a_tiny_pi05_and_steers_it_through_the_prefix(micro_pi05, tmp_path) -> None:
    """Every stage on the pi0.5 layout (its own base LM found beside it): the VLA's activations are
    the knowledge expert's, and a residual vector added to its middle layer changes the actions the
    action expert denoises (it reads the steered prefix through its attention), while a rerun of the
    unsteered condition is the same episode (the flow noise comes from the episode seed)."""
    import h5py

    lines: list[str] = []
    out = tmp_path / "demo"
    run_demo(DemoConfig(out, seed=0, workers=1, model=micro_pi05, micro=True), echo=lines.append)
    for stage in STAGES:
        assert any(line.startswith(f"[done] {stage}") for line in lines), (stage, lines)
    assert any(line.startswith(f"[ok  ] verified {micro_pi05}: ") and "(tiny_pi05;" in line for line in lines)
    assert any(line.startswith(f"[ok  ] verified {micro_pi05 / 'base_lm'}: ") for line in lines)
    with h5py.File(out / "acts" / "vla.h5", "r") as acts:
        widths = {d.shape[-1] for d in acts.values() if isinstance(d, h5py.Dataset) and d.ndim == 2}
    assert widths == {48}, widths
    episodes = [json.loads(line) for line in (out / "experiment" / "episodes.jsonl").read_text().splitlines()]
    actions = {e["condition"]: e["actions"] for e in episodes}
    summary = json.loads((out / "experiment" / "summary.json").read_text())
    assert not {p: s["errors"] for p, s in summary["conditions"].items() if s["errors"]}
    assert np.abs(np.array(actions["open_vector@alpha=2.0"]) - np.array(actions["unsteered"])).max() > 1e-3
    from interp.adapters.inspect import load_adapter
    from rollouts.episode import make_env, run_episode

    adapter = load_adapter(micro_pi05)
    first = episodes[[e["condition"] for e in episodes].index("unsteered")]
    env = make_env("tabletop", "open_drawer", "", adapter.image_size, len(first["actions"]))
    try:
        again = run_episode(adapter, env, first["seed"], env.instruction)
    finally:
        env.close()
    assert again["actions"] == first["actions"]
