"""Writes the four analysis notebooks from the cell lists below.

    .venv/bin/python notebooks/make_notebooks.py --execute     # what is committed: run, outputs kept

Keeping the source here makes diffs readable; the .ipynb files are what users open, committed with
their outputs (figures included). The tests check that each committed notebook holds exactly these
cells, every code cell executed without error, and they run each one again at tiny sizes.
"""

from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent

SETUP = """import os
from pathlib import Path
os.environ.setdefault("MUJOCO_GL", "egl")
QUICK = os.environ.get("VLA_STEER_NOTEBOOK_QUICK", "0") == "1"   # the tests set this: tiny sizes
WORK = Path(os.environ.get("VLA_STEER_NOTEBOOK_WORK", "notebook_runs")).resolve()
WORK.mkdir(parents=True, exist_ok=True)
from interp.models import checkpoint_path
from interp.adapters.inspect import load_adapter, inspect_model
from IPython.display import Image, display
MODEL, BASE = checkpoint_path("tiny-vla-default"), checkpoint_path("base-lm")
vla = load_adapter(MODEL)
print(inspect_model(vla))"""

NB1 = [
    (
        "md",
        "# 1. Value vectors and concept clusters\n\nThe token-space baseline of Häon et al.: every FFN "
        "neuron writes its **value vector** (a row of `down_proj.weight.T`) into the residual stream; "
        "projecting it onto the unembedding says which tokens it promotes. Neurons whose top tokens "
        'speak of a concept ("fast", "up") form a cluster that can be overridden to steer the robot. '
        "This notebook runs on the embedded tiny VLA that ships with the package.",
    ),
    ("code", SETUP),
    (
        "md",
        "## Project every value vector onto the vocabulary\n\nStreaming top-k: memory stays at one batch x "
        "vocabulary, never all neurons x vocabulary. Action-bin tokens are shown as the action value they "
        "decode to.",
    ),
    (
        "code",
        """from interp.value_vectors import project_value_vectors, action_token_fraction, plot_action_fraction
from interp.protocol import VLAAdapter
top = project_value_vectors(vla, top_k=10)
stats = action_token_fraction(top, vla.action_token_ids())
print("fraction of value vectors dominated by action tokens, per layer:", stats["per_layer"])
plot_action_fraction(stats, WORK / "action_fraction.png", title="tiny VLA")""",
    ),
    ("code", """display(Image(filename=str(WORK / "action_fraction.png")))"""),
    (
        "md",
        "## Concept clusters\n\n`knn` is Häon's selection (the N neurons whose semantic embedding is closest "
        "to the concept's); `kmeans` picks the k-means cluster whose centroid is closest; `random` is the "
        "control every steering claim is judged against.",
    ),
    (
        "code",
        """from interp.token_space import find_cluster, cluster_summary, random_like, plot_tsne
clusters = {}
for concept, words in {"fast": ["fast", "quickly", "rapidly"], "slow": ["slow", "slowly", "gently"],
                       "up": ["up", "high", "lift"]}.items():
    search = find_cluster(vla, words, "knn", size=10, top=top)
    clusters[concept] = search.cluster
    print(f"--- {concept} (knn)"); print(cluster_summary(search.cluster, tokens=5))
kmeans = find_cluster(vla, ["fast", "quickly", "rapidly"], "kmeans", size=None, top=top, n_clusters=10)
print("--- fast (kmeans)", kmeans.cluster.size, "neurons"); print(cluster_summary(kmeans.cluster, tokens=5))
control = random_like(clusters["fast"], seed=0)
print("random control per layer:", control.by_layer().keys())""",
    ),
    (
        "code",
        """plot_tsne(kmeans, WORK / "tsne_fast.png", max_points=300 if QUICK else 2000)
display(Image(filename=str(WORK / "tsne_fast.png")))""",
    ),
    (
        "md",
        "What to look for: whether the fast/slow clusters' top tokens are actually speed words, how many "
        "of their neurons sit in late layers, and that the random control shares their layer profile. "
        "The steering effect itself is measured in closed loop (notebook 3), against that control.",
    ),
]

NB2 = [
    (
        "md",
        "# 2. SAE geometry and entanglement\n\nThe paper's proposal: take an SAE trained on the language "
        "model's residual stream (stage 1), fine-tune only its **encoder** on the VLA's residuals of "
        "instruction tokens (stage 2), and compare concept directions by |cos| (entanglement). Here every "
        "step runs small, on demonstrations collected by the scripted experts.",
    ),
    ("code", SETUP),
    (
        "code",
        """from rollouts.collect import CollectJob, collect
PAIRS = {"open": ("open_drawer", "close_drawer"), "on": ("stove_on", "stove_off"),
         "front": ("bowl_front_of_plate", "bowl_behind_plate")}
episodes = 3 if QUICK else 8
demos = WORK / "demos"
for a, b in PAIRS.values():
    for task in (a, b):
        if not (demos / f"{task}.hdf5").exists():
            collect(CollectJob(task, "", episodes, 7000, demos / f"{task}.hdf5", image_size=vla.image_size),
                    only_successes=True)
sorted(p.name for p in demos.glob("*.hdf5"))""",
    ),
    ("md", "## Segments: which state dimension separates each pair, and when it moves"),
    (
        "code",
        """from steering.contrastive import segment_files
manifests = {}
for concept, (a, b) in PAIRS.items():
    m = segment_files([demos / f"{a}.hdf5"], [demos / f"{b}.hdf5"], WORK / "manifests" / f"{concept}.json")
    manifests[concept] = m
    print(f"{concept:>6}: dim {m['dim']} = {m['dim_name']}",
          f"mean delta {m['mean_delta_a']:+.3f} / {m['mean_delta_b']:+.3f}")
display(Image(filename=str(WORK / "manifests" / "open.png")))""",
    ),
    (
        "md",
        "## Stage 1 and stage 2 SAEs\n\nActivations go to an out-of-core HDF5 store; the stage-1 SAE is trained "
        "with sae-lens on the base LM's residuals, then only its encoder is fine-tuned on the VLA's.",
    ),
    (
        "code",
        """from interp.activations import collect_activations, demo_frames, text_frames
from interp.models import build_corpus
from sae.train import PretrainConfig, pretrain
from sae.finetune import FinetuneConfig, finetune
from sae.io import load_sae
layer = vla.n_layers // 2
corpus = WORK / "corpus.txt"
corpus.write_text("\\n".join(build_corpus(seed=3, n_sentences=400 if QUICK else 3000)) + "\\n")
base = load_adapter(BASE)
collect_activations(base, text_frames(corpus), layer, "all", WORK / "acts_base.h5", dtype="float32")
collect_activations(vla, demo_frames(demos, stride=3), layer, "instruction", WORK / "acts_vla.h5", dtype="float32")
epochs = 1 if QUICK else 5
pretrain(WORK / "acts_base.h5", WORK / "sae_base", PretrainConfig(d_sae=256, epochs=epochs))
ft = finetune(WORK / "sae_base", WORK / "acts_vla.h5", WORK / "sae_ft", FinetuneConfig(epochs=epochs), quiet=True)
unchanged = ft.provenance.get("decoder_sha256_before") == ft.provenance.get("decoder_sha256_after")
print("decoder unchanged by fine-tuning:", unchanged)""",
    ),
    (
        "code",
        """from sae.metrics import evaluate, format_report
for name in ("sae_base", "sae_ft"):
    print(name); print(format_report(evaluate(WORK / name, WORK / "acts_vla.h5")))""",
    ),
    (
        "md",
        "## Steering vectors and their entanglement\n\nPer concept: residual mean difference, PCA, and for "
        "each SAE the latent difference and the decoded top feature. Intervals come from resampling "
        "episodes; the nulls say what |cos| chance gives.",
    ),
    (
        "code",
        """from steering.vectors import compute_vectors, save_vectors
from steering.entanglement import entanglement_table, format_scores
saes = {"pretrained": load_sae(WORK / "sae_base"), "finetuned": load_sae(WORK / "sae_ft")}
for concept in PAIRS:
    vectors = compute_vectors(vla, manifests[concept], concept, layer, saes=saes, stride=3)
    save_vectors(vectors, WORK / "vectors" / f"{concept}.safetensors")
table = entanglement_table(sorted((WORK / "vectors").glob("*.safetensors")),
                           [("open", "front"), ("open", "on"), ("on", "front")], WORK / "entanglement",
                           bootstrap=100 if QUICK else 1000, null_samples=100 if QUICK else 1000)
print(format_scores(table["scores"]))
display(Image(filename=str(WORK / "entanglement" / "entanglement_residual.png")))""",
    ),
    (
        "md",
        "Read each E against its shuffled-label null: an |cos| inside the null's range says the two concepts "
        "are not separable with this many episodes, whatever the method.",
    ),
]

NB3 = [
    (
        "md",
        "# 3. Closed-loop rollout comparison\n\nA steering claim is tested by letting the robot act: the same "
        "seeds under every condition (paired), against the unsteered policy and a random-neuron control.",
    ),
    ("code", SETUP),
    (
        "code",
        """from interp.token_space import find_cluster, save_cluster
for concept, words in {"fast": ["fast", "quickly", "rapidly"], "slow": ["slow", "slowly", "gently"]}.items():
    save_cluster(find_cluster(vla, words, "knn", size=10).cluster, WORK / f"{concept}.yaml")
from steering.experiment.run import run_experiment
from steering.experiment.validation import parse_spec
spec = parse_spec({
    "name": "notebook", "model": str(MODEL), "tasks": ["open_drawer"], "episodes": 2 if QUICK else 10,
    "max_steps": 60 if QUICK else 200, "gifs": 1, "seed": 0,
    "conditions": [
        {"name": "unsteered", "type": "unsteered"},
        {"name": "fast", "type": "neurons", "clusters": str(WORK / "fast.yaml"), "alpha": [6.0]},
        {"name": "slow", "type": "neurons", "clusters": str(WORK / "slow.yaml"), "alpha": [6.0]},
        {"name": "random", "type": "random_neurons", "clusters": str(WORK / "fast.yaml"), "alpha": [6.0]},
    ]}, WORK / "spec.yaml")
summary = run_experiment(spec, WORK / "experiment", workers=1, quiet=True)""",
    ),
    (
        "code",
        """rows = []
for point, s in summary["conditions"].items():
    rows.append((point, f"{s['success_rate']:.0%}", f"{s['displacement_per_step'] * 1000:.2f} mm"))
for c in summary["comparisons"]:
    d = c.get("displacement_per_step")
    if d:
        rows.append((f"{c['condition']} vs {c['baseline']}", f"{d['relative_difference']:+.1%}",
                     f"p={d['p_paired_t']:.3g}, d_z={d['cohens_dz']:.2f}"))
for r in rows:
    print(f"{r[0]:<36} {r[1]:>8}  {r[2]}")""",
    ),
    (
        "md",
        "The same seed under every condition: episode 0's gripper path (side view), one line per condition.",
    ),
    (
        "code",
        """import json
import matplotlib.pyplot as plt
import numpy as np
episodes = [json.loads(line) for line in open(WORK / "experiment" / "episodes.jsonl")]
fig, ax = plt.subplots(figsize=(5.5, 4))
for e in sorted(episodes, key=lambda e: e["condition"]):
    if e["episode"] == 0 and e["eef_positions"]:
        path = np.array(e["eef_positions"])
        ax.plot(path[:, 0], path[:, 2], label=f"{e['condition']} ({len(path) - 1} steps)")
ax.set_xlabel("x (m)"); ax.set_ylabel("z (m)"); ax.legend(fontsize=7)
ax.set_title(f"episode 0 (seed {spec.seed}) of {spec.tasks[0]} under each condition", fontsize=9)
fig.tight_layout(); fig.savefig(WORK / "paths.png", dpi=110); plt.close(fig)
display(Image(filename=str(WORK / "paths.png")))""",
    ),
    (
        "code",
        """from steering.experiment.report import build_report
report = build_report(WORK / "experiment")
print("report:", report)""",
    ),
    (
        "md",
        "With two episodes per condition nothing here is significant; the report's intervals say so. The "
        "`vla-steer demo` and `benchmarks/RESULTS.md` carry the larger runs.",
    ),
]


# The frontier section of notebook 4: the committed result of benchmarks/frontier/build.sh (or the
# run named by VLA_STEER_FRONTIER: a run directory with frontier.json, or the file itself), redrawn
# by the module that wrote it, with its table.
FRONTIER_CELL = """from IPython.display import Markdown
from steering.experiment.frontier import frontier_markdown, load_frontier, plot_frontier
REPO = MODEL.parents[3]                    # interp/models/checkpoints/<name> -> the repository
source = os.environ.get("VLA_STEER_FRONTIER", REPO / "benchmarks" / "figures" / "frontier.json")
result = load_frontier(source)
display(Image(filename=str(plot_frontier(result, WORK / "frontier.png"))))
display(Markdown(frontier_markdown(result)))"""

NB4 = [
    (
        "md",
        '# 4. Where does speed live?\n\nThe policy obeys speed words ("quickly" runs about 3x the '
        'displacement per step of "slowly"). Before steering, find where that difference lives: '
        '**activation patching** (run "slowly" with one site set to "quickly"\'s activation), '
        "**linear probes** (which layer and position kind a speed label can be read from, against a "
        "control task), **prompt tests** in closed loop (does the policy follow its instruction at all, "
        "or the scene?), and finally the **closed-loop frontier** of the steering methods.",
    ),
    ("code", SETUP),
    (
        "code",
        """import torch
from rollouts.collect import CollectJob, collect
torch.set_num_threads(1)           # fastest on a shared CPU (benchmarks/RESULTS.md, patching)
demos = WORK / "speed_demos"
per_file = 2 if QUICK else 4
for task, style in (("open_drawer", ""), ("open_drawer", "quickly"), ("open_drawer", "slowly"),
                    ("stove_on", ""), ("stove_on", "quickly")):
    path = demos / f"{task}_{style or 'default'}.hdf5"
    if not path.exists():
        collect(CollectJob(task, style, per_file, 0, path, image_size=vla.image_size), only_successes=True)
sorted(p.name for p in demos.glob("*.hdf5"))""",
    ),
    (
        "md",
        "## Activation patching: quickly vs slowly\n\nSame frames (default-style open_drawer demos), "
        'B = "... slowly", A = "... quickly". Each cell: the share of the speed gap (|a[:3]|, the '
        "commanded displacement) that replacing B's activation at that site, layer and position by A's "
        "recovers; a dot marks a 95 % interval (bootstrap over episodes) that excludes 0.",
    ),
    (
        "code",
        """from interp.patching import PatchConfig, demo_pairs, format_patching, patch_contrast, write_patching
pairs = demo_pairs(demos / "open_drawer_default.hdf5", a_style="quickly", b_style="slowly",
                   stride=16 if QUICK else 8, max_demos=1 if QUICK else None)
config = PatchConfig(sites=("resid",) if QUICK else ("resid", "attn", "mlp"), resamples=100 if QUICK else 1000)
patching = write_patching(patch_contrast(vla, pairs, config), config, WORK / "patching")
print(format_patching(patching))
display(Image(filename=str(WORK / "patching" / "patching.png")))""",
    ),
    (
        "md",
        "What to look for: the speed word's own position at layer 0 carries the whole gap; attention "
        "then moves it to the state token (the last prompt position) by layer 2, while the image "
        "positions, which come before the instruction, stay blind to it. A steering site must be one "
        "of those live cells.",
    ),
    (
        "md",
        "## The same question on pi0.5's two experts\n\nThe shipped tiny pi0.5 (`tiny-pi05-default`) "
        "acts differently: a knowledge expert reads image, instruction and state once per plan (the "
        "prefix pass), and a flow-matching action expert denoises a chunk of actions while attending to "
        "the knowledge expert's keys and values. So patching here measures the **denoised chunk** "
        "(translation speed, height, gripper) with each frame's flow noise held fixed across its clean, "
        "corrupt and patched runs, on the same quickly / slowly frames. Beside the tiny VLA's map above: "
        "first the knowledge expert per layer x position group (`kv` is the keys and values of a "
        "block: exactly what the action expert reads of it), then the action expert per layer x "
        "denoising step and chunk position.",
    ),
    (
        "code",
        """from interp.flow_patching import FlowPatchConfig, flow_patch_contrast, format_flow_patching
from interp.flow_patching import write_flow_patching
pi05 = load_adapter(checkpoint_path("tiny-pi05-default"))
flow_pairs, frames_at = demo_pairs(demos / "open_drawer_default.hdf5", a_style="quickly", b_style="slowly",
                                   stride=40 if QUICK else 16, max_demos=1 if QUICK else None, with_steps=True)
flow_config = FlowPatchConfig(sites=("kv",) if QUICK else ("resid", "kv"), singles=False,
                              resamples=100 if QUICK else 1000)
flow = write_flow_patching(flow_patch_contrast(pi05, flow_pairs, frames_at, flow_config), flow_config,
                           WORK / "patching_pi05")
print(format_flow_patching(flow))
display(Image(filename=str(WORK / "patching_pi05" / "patching.png")),
        Image(filename=str(WORK / "patching_pi05" / "patching_action.png")))""",
    ),
    (
        "md",
        "What to look for: on pi0.5 the speed word's **keys and values at knowledge layer 1** carry the "
        "gap into the action expert, while the prefix residual from block 1 on recovers nothing (the "
        "action expert never reads it); in the action expert, the residual over all denoising steps "
        "together carries it at every layer, and almost none of it at any single step. So a speed vector "
        "belongs in the action expert, at every denoising step (the shipped "
        "`steering/presets/tiny-pi05-default` specs), "
        "not in the prefix residual where the tiny VLA's sits. `benchmarks/RESULTS.md` has the full "
        "map (single positions, attention and MLP, the height and open / close contrasts).",
    ),
    (
        "md",
        "## Probes: speed style per layer and position kind\n\nRidge probes on the residual stream "
        "(mean over each position kind), held out by episode; the control task permutes the labels of "
        "whole episodes, so a probe that only memorises frames scores the same on it (selectivity ~ 0).",
    ),
    (
        "code",
        """from interp.probes import ProbeConfig, format_probes, probe_demos
labels = ("speed",) if QUICK else ("speed", "task", "phase")
probes = probe_demos(vla, demos, WORK / "probes", ProbeConfig(labels, folds=3 if QUICK else 5,
                     resamples=100 if QUICK else 1000), stride=8 if QUICK else 5, model=str(MODEL))
print(format_probes(probes))
display(Image(filename=str(WORK / "probes" / "probes.png")))""",
    ),
    (
        "md",
        "Speed is trivially readable at the instruction positions (it is a word there); the informative "
        "rows are the state token (speed arrives there from layer 1 on) and the image positions, which "
        "cannot see the instruction: what a probe finds there is the task or scene, confounded with "
        "speed in this small set.",
    ),
    (
        "md",
        "## Prompt tests in closed loop\n\nEvery episode runs in one task's scene under a prompt: its own, "
        "the empty one (null), another task's (wrong), or its own with the residual stream at one site "
        "replaced, step by step, by another task's recorded episode (inject). Alignment says whose path "
        "the robot followed: DTW distance of its end-effector path to each task's scripted-expert path "
        "under the same seed, 1 = the source task's, 0 = the scene's own. Seeds are paired across cells.",
    ),
    (
        "code",
        """from IPython.display import Markdown
from interp.prompt_tests import PromptTestConfig, format_prompt_tests, run_prompt_tests
tasks = ["stove_on", "open_drawer"] if QUICK else ["open_drawer", "stove_on", "bowl_on_plate"]
prompt_config = PromptTestConfig(tasks, episodes=2 if QUICK else 10, max_steps=20 if QUICK else 200,
                                 batch=8 if QUICK else 16, resamples=100 if QUICK else 2000)
prompt_tests = run_prompt_tests(vla, prompt_config, WORK / "prompt_tests", str(MODEL))
display(Markdown(format_prompt_tests(prompt_tests)))
display(Image(filename=str(WORK / "prompt_tests" / "prompt_tests.png")))""",
    ),
    (
        "md",
        "Read success and alignment together: a policy that ignores its instruction keeps the scene's "
        "success and alignment near 0 under a wrong prompt; one that obeys it loses the scene's task and "
        "follows the source's path (alignment near 1, the source's goal reached). `benchmarks/RESULTS.md` "
        "has the 20-episode runs of `vla-steer prompt-test`.",
    ),
    (
        "md",
        "## The closed-loop frontier\n\nEach steering method (token clusters, contrastive residual vectors, "
        "probe directions, SAE features) over its alphas, on tasks and seeds its direction was not derived "
        "on: target effect vs success retained, one curve per method, 95 % intervals over paired seeds. The "
        "run is long (`bash benchmarks/frontier/build.sh`: 26 points x 3 tasks x 30 episodes), so the cell "
        "redraws its committed result `benchmarks/figures/frontier.json` (or the run `VLA_STEER_FRONTIER` "
        "names) with `steering.experiment.frontier`.",
    ),
    ("code", FRONTIER_CELL),
]


def build(cells):
    nb = nbf.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.cells = [nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src) for kind, src in cells]
    return nb


NOTEBOOKS = (
    ("01_value_vectors_and_clusters", NB1),
    ("02_sae_geometry_and_entanglement", NB2),
    ("03_rollout_comparison", NB3),
    ("04_where_does_speed_live", NB4),
)


def execute(nb, quick: bool, timeout: int = 1800):
    """Run ``nb`` top to bottom from the repository root (outputs kept in the notebook); the root's
    absolute path in any output is written as ``.`` so a committed notebook names no machine path."""
    import os

    from nbclient import NotebookClient

    root = HERE.parent
    os.environ["VLA_STEER_NOTEBOOK_QUICK"] = "1" if quick else "0"
    os.environ.setdefault("VLA_STEER_NOTEBOOK_WORK", str(root / "notebook_runs"))
    os.environ.setdefault("MPLBACKEND", "Agg")
    NotebookClient(nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(root)}}).execute()
    for cell in nb.cells:
        for output in cell.get("outputs", []):
            if "text" in output:
                output["text"] = output["text"].replace(str(root) + "/", "").replace(str(root), ".")
            for key, value in output.get("data", {}).items():
                if key.startswith("text/") and isinstance(value, str):
                    output["data"][key] = value.replace(str(root) + "/", "").replace(str(root), ".")
    return nb


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Write the notebooks; --execute runs them and keeps their outputs.")
    parser.add_argument("--execute", action="store_true", help="run each notebook and commit it with its outputs")
    parser.add_argument("--quick", action="store_true", help="with --execute: the tiny sizes the tests use")
    parser.add_argument("names", nargs="*", help="notebooks to write (default: all), e.g. 03_rollout_comparison")
    args = parser.parse_args()
    for name, cells in NOTEBOOKS:
        if args.names and name not in args.names:
            continue
        nb = build(cells)
        if args.execute:
            nb = execute(nb, args.quick)
        nbf.write(nb, HERE / f"{name}.ipynb")
        print(f"wrote {HERE / f'{name}.ipynb'}")
