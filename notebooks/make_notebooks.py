"""Writes the three analysis notebooks from the cell lists below (run: python notebooks/make_notebooks.py).

Keeping the source here makes diffs readable; the .ipynb files are what users open, and the tests
execute them top to bottom.
"""
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent

SETUP = '''import os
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
print(inspect_model(vla))'''

NB1 = [
    ("md", "# 1. Value vectors and concept clusters\n\nThe token-space baseline of Häon et al.: every FFN "
           "neuron writes its **value vector** (a row of `down_proj.weight.T`) into the residual stream; "
           "projecting it onto the unembedding says which tokens it promotes. Neurons whose top tokens "
           "speak of a concept (\"fast\", \"up\") form a cluster that can be overridden to steer the robot. "
           "This notebook runs on the embedded tiny VLA that ships with the package."),
    ("code", SETUP),
    ("md", "## Project every value vector onto the vocabulary\n\nStreaming top-k: memory stays at one batch x "
           "vocabulary, never all neurons x vocabulary. Action-bin tokens are shown as the action value they "
           "decode to."),
    ("code", '''from interp.value_vectors import project_value_vectors, action_token_fraction, plot_action_fraction
from interp.adapters.base import VLAAdapter
top = project_value_vectors(vla, top_k=10)
stats = action_token_fraction(top, vla.action_token_ids())
print("fraction of value vectors dominated by action tokens, per layer:", stats["per_layer"])
plot_action_fraction(stats, WORK / "action_fraction.png", title="tiny VLA")'''),
    ("code", '''display(Image(filename=str(WORK / "action_fraction.png")))'''),
    ("md", "## Concept clusters\n\n`knn` is Häon's selection (the N neurons whose semantic embedding is closest "
           "to the concept's); `kmeans` picks the k-means cluster whose centroid is closest; `random` is the "
           "control every steering claim is judged against."),
    ("code", '''from interp.token_space import find_cluster, cluster_summary, random_like, plot_tsne
clusters = {}
for concept, words in {"fast": ["fast", "quickly", "rapidly"], "slow": ["slow", "slowly", "gently"],
                       "up": ["up", "high", "lift"]}.items():
    search = find_cluster(vla, words, "knn", size=10, top=top)
    clusters[concept] = search.cluster
    print(f"--- {concept} (knn)"); print(cluster_summary(search.cluster, tokens=5))
kmeans = find_cluster(vla, ["fast", "quickly", "rapidly"], "kmeans", size=None, top=top, n_clusters=10)
print("--- fast (kmeans)", kmeans.cluster.size, "neurons"); print(cluster_summary(kmeans.cluster, tokens=5))
control = random_like(clusters["fast"], seed=0)
print("random control per layer:", control.by_layer().keys())'''),
    ("code", '''plot_tsne(kmeans, WORK / "tsne_fast.png", max_points=300 if QUICK else 2000)
display(Image(filename=str(WORK / "tsne_fast.png")))'''),
    ("md", "What to look for: whether the fast/slow clusters' top tokens are actually speed words, how many "
           "of their neurons sit in late layers, and that the random control shares their layer profile. "
           "The steering effect itself is measured in closed loop (notebook 3), against that control."),
]

NB2 = [
    ("md", "# 2. SAE geometry and entanglement\n\nThe paper's proposal: take an SAE trained on the language "
           "model's residual stream (stage 1), fine-tune only its **encoder** on the VLA's residuals of "
           "instruction tokens (stage 2), and compare concept directions by |cos| (entanglement). Here every "
           "step runs small, on demonstrations collected by the scripted experts."),
    ("code", SETUP),
    ("code", '''from rollouts.collect import CollectJob, collect
PAIRS = {"open": ("open_drawer", "close_drawer"), "on": ("stove_on", "stove_off"),
         "front": ("bowl_front_of_plate", "bowl_behind_plate")}
episodes = 3 if QUICK else 8
demos = WORK / "demos"
for a, b in PAIRS.values():
    for task in (a, b):
        if not (demos / f"{task}.hdf5").exists():
            collect(CollectJob(task, "", episodes, 7000, demos / f"{task}.hdf5", image_size=vla.image_size),
                    only_successes=True)
sorted(p.name for p in demos.glob("*.hdf5"))'''),
    ("md", "## Segments: which state dimension separates each pair, and when it moves"),
    ("code", '''from steering.contrastive import segment_files
manifests = {}
for concept, (a, b) in PAIRS.items():
    m = segment_files([demos / f"{a}.hdf5"], [demos / f"{b}.hdf5"], WORK / "manifests" / f"{concept}.json")
    manifests[concept] = m
    print(f"{concept:>6}: dim {m['dim']} = {m['dim_name']}  mean delta {m['mean_delta_a']:+.3f} / {m['mean_delta_b']:+.3f}")
display(Image(filename=str(WORK / "manifests" / "open.png")))'''),
    ("md", "## Stage 1 and stage 2 SAEs\n\nActivations go to an out-of-core HDF5 store; the stage-1 SAE is trained "
           "with sae-lens on the base LM's residuals, then only its encoder is fine-tuned on the VLA's."),
    ("code", '''from interp.activations import collect_activations, demo_frames, text_frames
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
print("decoder unchanged by fine-tuning:", ft.provenance.get("decoder_sha256_before") == ft.provenance.get("decoder_sha256_after"))'''),
    ("code", '''from sae.metrics import evaluate, format_report
for name in ("sae_base", "sae_ft"):
    print(name); print(format_report(evaluate(WORK / name, WORK / "acts_vla.h5")))'''),
    ("md", "## Steering vectors and their entanglement\n\nPer concept: residual mean difference, PCA, and for "
           "each SAE the latent difference and the decoded top feature. Intervals come from resampling "
           "episodes; the nulls say what |cos| chance gives."),
    ("code", '''from steering.vectors import compute_vectors, save_vectors
from steering.entanglement import entanglement_table, format_scores
saes = {"pretrained": load_sae(WORK / "sae_base"), "finetuned": load_sae(WORK / "sae_ft")}
for concept in PAIRS:
    vectors = compute_vectors(vla, manifests[concept], concept, layer, saes=saes, stride=3)
    save_vectors(vectors, WORK / "vectors" / f"{concept}.safetensors")
table = entanglement_table(sorted((WORK / "vectors").glob("*.safetensors")),
                           [("open", "front"), ("open", "on"), ("on", "front")], WORK / "entanglement",
                           bootstrap=100 if QUICK else 1000, null_samples=100 if QUICK else 1000)
print(format_scores(table["scores"]))
display(Image(filename=str(WORK / "entanglement" / "entanglement_residual.png")))'''),
    ("md", "Read each E against its shuffled-label null: an |cos| inside the null's range says the two concepts "
           "are not separable with this many episodes, whatever the method."),
]

NB3 = [
    ("md", "# 3. Closed-loop rollout comparison\n\nA steering claim is tested by letting the robot act: the same "
           "seeds under every condition (paired), against the unsteered policy and a random-neuron control."),
    ("code", SETUP),
    ("code", '''from interp.token_space import find_cluster, save_cluster
for concept, words in {"fast": ["fast", "quickly", "rapidly"], "slow": ["slow", "slowly", "gently"]}.items():
    save_cluster(find_cluster(vla, words, "knn", size=10).cluster, WORK / f"{concept}.yaml")
from rollouts.experiment import parse_spec, run_experiment
spec = parse_spec({
    "name": "notebook", "model": str(MODEL), "tasks": ["open_drawer"], "episodes": 2 if QUICK else 10,
    "max_steps": 60 if QUICK else 200, "gifs": 1, "seed": 0,
    "conditions": [
        {"name": "unsteered", "type": "unsteered"},
        {"name": "fast", "type": "neurons", "clusters": str(WORK / "fast.yaml"), "alpha": [6.0]},
        {"name": "slow", "type": "neurons", "clusters": str(WORK / "slow.yaml"), "alpha": [6.0]},
        {"name": "random", "type": "random_neurons", "clusters": str(WORK / "fast.yaml"), "alpha": [6.0]},
    ]}, WORK / "spec.yaml")
summary = run_experiment(spec, WORK / "experiment", workers=1, quiet=True)'''),
    ("code", '''rows = []
for point, s in summary["conditions"].items():
    rows.append((point, f"{s['success_rate']:.0%}", f"{s['displacement_per_step'] * 1000:.2f} mm"))
for c in summary["comparisons"]:
    d = c.get("displacement_per_step")
    if d:
        rows.append((f"{c['condition']} vs {c['baseline']}", f"{d['relative_difference']:+.1%}",
                     f"p={d['p_paired_t']:.3g}, d_z={d['cohens_dz']:.2f}"))
for r in rows:
    print(f"{r[0]:<36} {r[1]:>8}  {r[2]}")'''),
    ("code", '''from rollouts.report import build_report
report = build_report(WORK / "experiment")
print("report:", report)'''),
    ("md", "With two episodes per condition nothing here is significant; the report's intervals say so. The "
           "`vla-steer demo` and `benchmarks/RESULTS.md` carry the larger runs."),
]


def build(cells):
    nb = nbf.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.cells = [nbf.v4.new_markdown_cell(src) if kind == "md" else nbf.v4.new_code_cell(src) for kind, src in cells]
    return nb


if __name__ == "__main__":
    for name, cells in (("01_value_vectors_and_clusters", NB1), ("02_sae_geometry_and_entanglement", NB2),
                        ("03_rollout_comparison", NB3)):
        nbf.write(build(cells), HERE / f"{name}.ipynb")
        print("wrote", HERE / f"{name}.ipynb")
