"""A full-size pi0.5 and an OpenVLA-7B-shaped Llama stack on this CPU: build time, memory, time per act.

pi0.5: lerobot's own ``PI05Policy`` at its published configuration (``PI05Config`` defaults:
PaliGemma ``gemma_2b`` knowledge expert, ``gemma_300m`` action expert, 224 px cameras, a
200-token prompt, a 50-step chunk, 10 denoising steps), ``dtype="bfloat16"`` (lerobot keeps the
SigLIP tower, its projector and the norms in fp32 itself), random weights, nothing downloaded:
the configs are built in code and the tokenizer is a local word-level one. The layers are built
under ``torch.set_default_dtype(torch.bfloat16)``, so no fp32 copy of a bf16 weight ever exists.

OpenVLA-7B-shaped: ``LlamaForCausalLM`` at OpenVLA-7B's widths (d_model 4096, d_ffn 11008, 32
heads, vocabulary 32064) with ``--layers`` of its 32 layers (bf16), OpenVLA's projector widths
(2176 -> 8704 -> 4096 -> 4096), and as vision backbone a stand-in: one 14-px patch convolution of
the 6-channel 224 px image to the fused DINOv2+SigLIP width (256 patches, as the real one gives;
the real backbone's weights are not built). Numbers for all 32 layers are extrapolated from the
built ones and labelled so.

Per model, in a fresh process each (so one model's memory never counts against the other):

- build: wall time and peak RSS while the policy and its processors are built;
- act (the baseline of the rows below): ``adapter.act`` after ``adapter.reset()``, i.e. one full
  plan (pi0.5: prefix pass + 10 denoising steps; OpenVLA: prefill + 7 greedy action tokens);
- capture: the same act inside ``interp.hooks.capture`` of ``resid`` at every knowledge-expert
  layer, all positions, every pass, streamed to a running per-site sum (``on_record``, ``keep=False``);
- steer: the same act inside ``interp.hooks.add_vector`` at one middle layer's ``resid``;
  act / capture / steer run interleaved ``--reps`` times and the median is reported;
- vocab: the value vectors of one layer projected on the vocabulary, streamed top-10
  (``interp.value_vectors.project_value_vectors``);
- a row of ``--acts`` acts: RSS after each (it must not grow).

Peak RSS per phase comes from a thread sampling ``/proc/self/status`` VmRSS every 5 ms; the
process peak (``ru_maxrss``) is reported beside it. Weights: the bytes of every distinct
parameter and buffer tensor, in the dtype each has.

Run (in the lerobot profile: its overlay first on PYTHONPATH)::

    PYTHONPATH=.profiles/lerobot-0.6.1 .venv/bin/python benchmarks/full_size.py \\
        [--acts 20] [--reps 3] [--layers 4] [--skip-vocab] [--only pi05|openvla] [--tiny]

``--tiny`` builds both at toy sizes (a smoke test of this script, seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")

GIB = 2**30
TASK = "pick up the bowl and put it in the drawer"
OPENVLA_LAYERS = 32
MEMORY_GOAL, CAPTURE_GOAL = 1.3, 0.10

PI05_SIZES = {
    "full": dict(image=224, cameras=2, state_dim=8, action_dim=7),
    "tiny": dict(image=56, cameras=2, state_dim=8, action_dim=7),
}
OPENVLA_SIZES = {
    "full": dict(d_model=4096, d_ffn=11008, heads=32, vocab=32064, vision=2176, patch=14, image=224),
    "tiny": dict(d_model=64, d_ffn=128, heads=4, vocab=32064, vision=48, patch=14, image=56),
}


# ---- memory -------------------------------------------------------------------------------------
def vm_rss() -> int:
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) * 1024 for line in status if line.startswith("VmRSS"))


class RssMonitor:
    """Samples VmRSS every few ms on a thread; :meth:`phase` reports the peak and wall time of a block."""

    def __init__(self, interval_s: float = 0.005) -> None:
        self.interval_s, self.peak, self._stop = interval_s, vm_rss(), threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.peak = max(self.peak, vm_rss())

    @contextmanager
    def phase(self, into: dict[str, float]) -> Iterator[None]:
        """Sets ``into["seconds"]`` and ``into["peak_rss"]`` (bytes) for the block."""
        self.peak = vm_rss()
        start = time.perf_counter()
        yield
        into["seconds"] = time.perf_counter() - start
        into["peak_rss"] = max(self.peak, vm_rss())

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def weight_bytes(module: Any) -> int:
    """Bytes of every distinct parameter and buffer (tied weights counted once)."""
    seen: dict[int, int] = {}
    for tensor in [*module.parameters(), *module.buffers()]:
        seen[tensor.data_ptr()] = tensor.numel() * tensor.element_size()
    return sum(seen.values())


def dtype_bytes(module: Any) -> dict[str, float]:
    """GiB of parameters per dtype."""
    out: dict[str, float] = {}
    seen: set[int] = set()
    for tensor in module.parameters():
        if tensor.data_ptr() not in seen:
            seen.add(tensor.data_ptr())
            key = str(tensor.dtype).removeprefix("torch.")
            out[key] = out.get(key, 0.0) + tensor.numel() * tensor.element_size() / GIB
    return out


@contextmanager
def default_dtype(dtype: Any) -> Iterator[None]:
    import torch

    saved = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(saved)


def word_tokenizer() -> Any:
    """A local word-level tokenizer (BOS prepended, like PaliGemma's and Llama's): the prompt words,
    the 256 state-bin numbers, and a pad token."""
    from tokenizers import Tokenizer
    from tokenizers.models import WordLevel
    from tokenizers.pre_tokenizers import Whitespace
    from tokenizers.processors import TemplateProcessing
    from transformers import PreTrainedTokenizerFast

    words = ["<unk>", "<s>", "</s>", "<pad>", *(str(i) for i in range(256))]
    words += "In What action should the robot take to ? Out : Task , State ; Action".split() + TASK.split()
    vocab = {word: index for index, word in enumerate(dict.fromkeys(words))}
    backend = Tokenizer(WordLevel(vocab, unk_token="<unk>"))
    backend.pre_tokenizer = Whitespace()
    backend.post_processor = TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    return PreTrainedTokenizerFast(
        tokenizer_object=backend, bos_token="<s>", eos_token="</s>", unk_token="<unk>", pad_token="<pad>"
    )


# ---- the two models -----------------------------------------------------------------------------
class Built:
    """An adapter, the observation its act takes, and how it names its layers."""

    def __init__(self, adapter: Any, observation: dict, group: str, notes: dict[str, Any]) -> None:
        self.adapter, self.observation, self.group, self.notes = adapter, observation, group, notes


def build_pi05(size: str) -> Built:
    from interp.adapters import lerobot_compat

    lerobot_compat.install()
    import torch
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors

    from interp.adapters import PI05Adapter

    s = PI05_SIZES[size]
    cameras = [f"observation.images.cam{i}" for i in range(s["cameras"])]
    features = {key: PolicyFeature(FeatureType.VISUAL, (3, s["image"], s["image"])) for key in cameras}
    features["observation.state"] = PolicyFeature(FeatureType.STATE, (s["state_dim"],))
    tiny = {} if size == "full" else dict(image_resolution=(s["image"], s["image"]), tokenizer_max_length=32)
    config = PI05Config(
        input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (s["action_dim"],))},
        dtype="bfloat16",
        device="cpu",
        push_to_hub=False,
        **tiny,
    )
    torch.manual_seed(0)
    shrink = nullcontext() if size == "full" else lerobot_compat.tiny_pi05(vocab_size=400)
    with default_dtype(torch.bfloat16), shrink:
        policy = PI05Policy(config).eval()
    # lerobot's dtype reaches only the two experts; its projections around them stay fp32 (small)
    for name, part in policy.model.named_children():
        if name != "paligemma_with_expert":
            part.float()
    tokenizer = word_tokenizer()
    stats = {
        key: _identity_stats(s[dim]) for key, dim in (("observation.state", "state_dim"), ("action", "action_dim"))
    }
    with lerobot_compat.paligemma_tokenizer(tokenizer):
        pre, post = make_pi05_pre_post_processors(config, dataset_stats=stats)
    g = torch.Generator().manual_seed(1)
    observation = {key: torch.rand(3, s["image"], s["image"], generator=g) for key in cameras}
    observation["observation.state"] = torch.rand(s["state_dim"], generator=g) * 1.8 - 0.9
    adapter = PI05Adapter(policy, tokenizer, preprocessor=pre, postprocessor=post)
    notes = dict(
        cameras=len(cameras),
        image=s["image"],
        prompt_tokens=config.tokenizer_max_length,
        chunk=config.chunk_size,
        denoise_steps=config.num_inference_steps,
    )
    return Built(adapter, observation, "knowledge", notes)


def _identity_stats(dim: int) -> dict:
    import torch

    ones = torch.ones(dim)
    return {"mean": 0 * ones, "std": ones, "min": -ones, "max": ones, "q01": -ones, "q99": ones}


def build_openvla(size: str, n_layers: int) -> Built:
    from interp.adapters import lerobot_compat

    lerobot_compat.seed_torchvision_registrations()  # the overlay's torchvision beside CPU torch
    import torch
    from torch import nn
    from transformers import LlamaConfig, LlamaForCausalLM

    from interp.adapters import OpenVLAAdapter

    s = OPENVLA_SIZES[size]

    class PatchBackbone(nn.Module):
        """Stand-in for DINOv2+SigLIP: 224 px, 6 channels -> 256 patches at the fused width."""

        def __init__(self) -> None:
            super().__init__()
            self.patches = nn.Conv2d(6, s["vision"], s["patch"], stride=s["patch"])

        def forward(self, pixels: torch.Tensor) -> torch.Tensor:
            return self.patches(pixels).flatten(2).transpose(1, 2)

    class OpenVLAShaped(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.vision_backbone = PatchBackbone()
            d, v = s["d_model"], s["vision"]
            self.projector = nn.Sequential(
                nn.Linear(v, 4 * v), nn.GELU(), nn.Linear(4 * v, d), nn.GELU(), nn.Linear(d, d)
            )
            self.language_model = LlamaForCausalLM(
                LlamaConfig(
                    vocab_size=s["vocab"],
                    hidden_size=d,
                    intermediate_size=s["d_ffn"],
                    num_hidden_layers=n_layers,
                    num_attention_heads=s["heads"],
                    num_key_value_heads=s["heads"],
                    max_position_embeddings=2048,
                    bos_token_id=1,
                    eos_token_id=2,
                    tie_word_embeddings=False,
                )
            )

    torch.manual_seed(0)
    with default_dtype(torch.bfloat16):
        module = OpenVLAShaped().eval()
    stats = {"q01": [-1.0] * 7, "q99": [1.0] * 7, "mask": [True] * 6 + [False]}
    adapter = OpenVLAAdapter(module, word_tokenizer(), stats)
    g = torch.Generator().manual_seed(1)
    observation = {"pixel_values": torch.rand(1, 6, s["image"], s["image"], generator=g)}
    layer_bytes = weight_bytes(module.language_model.model.layers[0])
    notes = dict(
        layers_built=n_layers,
        layer_bytes=layer_bytes,
        other_bytes=weight_bytes(module) - n_layers * layer_bytes,
        image_patches=(s["image"] // s["patch"]) ** 2,
        action_tokens=adapter.action_dim,
    )
    return Built(adapter, observation, "language", notes)


# ---- measuring ----------------------------------------------------------------------------------
def one_act(built: Built) -> Any:
    """A full plan: the adapter's queue and the policy's are dropped first; seed 0 for the flow noise."""
    import torch

    reset = getattr(built.adapter, "reset", None)
    if callable(reset):
        reset()
    torch.manual_seed(0)
    return built.adapter.act(built.observation, TASK)


def capture_every_layer(built: Built) -> tuple[Callable[[], Any], dict[str, int]]:
    """A context factory for capture at every layer's resid (streamed to running sums) and its tally."""
    from interp.hooks import capture, sites

    tally = {"records": 0, "values": 0}
    sums: dict[Any, Any] = {}

    def on_record(record: Any) -> None:
        flat = record.value.reshape(-1, record.value.shape[-1]).float()
        sums[record.site] = flat.sum(0) + sums.get(record.site, 0)
        tally["records"] += 1
        tally["values"] += flat.shape[0]

    layers = range(built.adapter.group(built.group).n_layers)
    site_list = sites("resid", layers, built.group)

    def context() -> Any:
        return capture(built.adapter, site_list, positions="all", phase="every_step", on_record=on_record, keep=False)

    return context, tally


def steer_one_layer(built: Built) -> tuple[Callable[[], Any], int]:
    import torch

    from interp.hooks import Site, add_vector

    spec = built.adapter.group(built.group)
    layer = (spec.n_layers - 1) // 2  # not the last: pi0.5's action expert reads only each layer's keys/values
    vector = torch.randn(spec.d_model, generator=torch.Generator().manual_seed(2))
    return (lambda: add_vector(built.adapter, Site("resid", layer, built.group), vector, scale=4.0)), layer


def timed_acts(built: Built, monitor: RssMonitor, reps: int) -> dict[str, Any]:
    """Plain, capture and steered acts interleaved ``reps`` times (medians; peaks over all reps)."""
    import numpy as np

    capture_ctx, tally = capture_every_layer(built)
    steer_ctx, steer_layer = steer_one_layer(built)
    runs: dict[str, list[dict[str, float]]] = {"act": [], "capture": [], "steer": []}
    actions: dict[str, Any] = {}
    for _ in range(reps):
        for name, context in (("act", nullcontext), ("capture", capture_ctx), ("steer", steer_ctx)):
            phase: dict[str, float] = {}
            with monitor.phase(phase), context():
                actions[name] = np.asarray(one_act(built))
            runs[name].append(phase)
            print(f"  {name}: {phase['seconds']:.2f} s, peak {phase['peak_rss'] / GIB:.2f} GiB", file=sys.stderr)
    out = {
        name: dict(
            seconds=statistics.median(r["seconds"] for r in rows),
            all_seconds=[r["seconds"] for r in rows],
            peak_rss=max(r["peak_rss"] for r in rows),
        )
        for name, rows in runs.items()
    }
    out["capture"].update(records_per_act=tally["records"] // reps, positions_per_act=tally["values"] // reps)
    out["steer"].update(layer=steer_layer, action_changed=bool(not np.allclose(actions["act"], actions["steer"])))
    out["capture"]["action_unchanged"] = bool(np.array_equal(actions["act"], actions["capture"]))
    return out


def vocab_projection(built: Built, monitor: RssMonitor) -> dict[str, Any]:
    from interp.value_vectors import project_value_vectors

    spec = built.adapter.group(built.group)
    layer = spec.n_layers // 2
    phase: dict[str, Any] = {}
    with monitor.phase(phase):
        top = project_value_vectors(built.adapter, top_k=10, layers=[layer], group=built.group)
    phase.update(
        layer=layer, d_ffn=spec.d_ffn, vocab=int(built.adapter.unembedding().shape[0]), rows=len(top), top_k=top.top_k
    )
    return phase


def acts_in_a_row(built: Built, n: int) -> dict[str, Any]:
    seconds, rss = [], []
    for i in range(n):
        start = time.perf_counter()
        one_act(built)
        seconds.append(time.perf_counter() - start)
        rss.append(vm_rss())
        print(f"  act {i + 1}/{n}: {seconds[-1]:.2f} s, RSS {rss[-1] / GIB:.3f} GiB", file=sys.stderr)
    return dict(seconds=seconds, rss=rss, growth=rss[-1] - rss[0])


def measure(model: str, args: argparse.Namespace) -> dict[str, Any]:
    import torch

    size = "tiny" if args.tiny else "full"
    monitor = RssMonitor()
    result: dict[str, Any] = dict(model=model, size=size, threads=torch.get_num_threads(), rss_start=vm_rss())
    build: dict[str, Any] = {}
    with monitor.phase(build):
        built = build_pi05(size) if model == "pi05" else build_openvla(size, args.layers)
    module = built.adapter.module
    build.update(weights=weight_bytes(module), by_dtype=dtype_bytes(module), rss_after=vm_rss())
    result.update(build=build, notes=built.notes)
    print(f"{model}: built in {build['seconds']:.1f} s, weights {build['weights'] / GIB:.2f} GiB", file=sys.stderr)
    warm: dict[str, Any] = {}
    with monitor.phase(warm):
        one_act(built)
    result["first_act"] = warm
    result.update(timed_acts(built, monitor, args.reps))
    if not args.skip_vocab:
        result["vocab"] = vocab_projection(built, monitor)
        print(f"  vocab: {result['vocab']['seconds']:.1f} s", file=sys.stderr)
    result["row"] = acts_in_a_row(built, args.acts)
    result["ru_maxrss"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    monitor.close()
    return result


# ---- the table ----------------------------------------------------------------------------------
def gib(n: float) -> str:
    return f"{n / GIB:.2f}"


def table(results: list[dict[str, Any]]) -> str:
    head = "| model | row | build s | weights GiB | peak RSS GiB | ratio | per-act s | vs baseline |"
    lines = [head, "|" + "---|" * 8]
    for r in results:
        lines += _model_rows(r)
    return "\n".join(lines)


def _model_rows(r: dict[str, Any]) -> list[str]:
    weights, base = r["build"]["weights"], r["act"]["seconds"]
    name = r["model"] if r["model"] == "pi05" else f"openvla-7b-shaped ({r['notes']['layers_built']} layers)"

    def row(label: str, build: str, peak: float, seconds: str, versus: str) -> str:
        cells = [name, label, build, gib(weights), gib(peak), f"{peak / weights:.2f}", seconds, versus]
        return "| " + " | ".join(cells) + " |"

    def overhead(key: str) -> str:
        return f"{r[key]['seconds'] / base - 1:+.1%} vs act"

    out = [
        row("build", f"{r['build']['seconds']:.1f}", r["build"]["peak_rss"], "", ""),
        row("first act (warm-up)", "", r["first_act"]["peak_rss"], f"{r['first_act']['seconds']:.2f}", ""),
        row(f"act (baseline, median of {len(r['act']['all_seconds'])})", "", r["act"]["peak_rss"], f"{base:.2f}", ""),
        row(
            "capture resid, every layer",
            "",
            r["capture"]["peak_rss"],
            f"{r['capture']['seconds']:.2f}",
            overhead("capture"),
        ),
        row(
            f"steer resid, layer {r['steer']['layer']}",
            "",
            r["steer"]["peak_rss"],
            f"{r['steer']['seconds']:.2f}",
            overhead("steer"),
        ),
    ]
    if "vocab" in r:
        v = r["vocab"]
        label = f"vocab top-{v['top_k']}, layer {v['layer']} ({v['d_ffn']} x {v['vocab']})"
        out.append(
            row(label, "", v["peak_rss"], f"{v['seconds']:.1f} (whole layer)", f"{v['seconds'] / base:.1f}x act")
        )
    acts = r["row"]
    mean = statistics.fmean(acts["seconds"])
    label = f"{len(acts['seconds'])} acts in a row (RSS {gib(acts['rss'][0])} -> {gib(acts['rss'][-1])})"
    out.append(row(label, "", max(acts["rss"]), f"{mean:.2f} (mean)", f"{mean / base - 1:+.1%} vs act"))
    if r["model"] == "openvla":
        out += _extrapolated(r, name)
    return out


def _extrapolated(r: dict[str, Any], name: str) -> list[str]:
    """All 32 layers, extrapolated from the built ones: weights and RSS add the missing layers' bytes;
    time per act scales with the layer count (an upper bound: the vision stand-in and head do not)."""
    n, layer = r["notes"]["layers_built"], r["notes"]["layer_bytes"]
    if n >= OPENVLA_LAYERS:
        return []
    missing = (OPENVLA_LAYERS - n) * layer
    weights = r["build"]["weights"] + missing
    peak = r["act"]["peak_rss"] + missing
    seconds = r["act"]["seconds"] * OPENVLA_LAYERS / n
    return [
        f"| {name} | EXTRAPOLATED to 32 layers: act | | {gib(weights)} | {gib(peak)} | {peak / weights:.2f} "
        f"| {seconds:.1f} | x{OPENVLA_LAYERS}/{n} of measured |"
    ]


# ---- driver -------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--acts", type=int, default=20, help="acts in a row for the memory-growth check")
    parser.add_argument("--reps", type=int, default=3, help="interleaved act / capture / steer repetitions")
    parser.add_argument("--layers", type=int, default=4, help="Llama layers built of OpenVLA-7B's 32")
    parser.add_argument("--skip-vocab", action="store_true", help="skip the vocabulary projection")
    parser.add_argument("--only", choices=("pi05", "openvla"), help="run one model only")
    parser.add_argument("--tiny", action="store_true", help="toy sizes: a smoke test of this script")
    parser.add_argument("--json", type=Path, help="also write the raw results here")
    parser.add_argument("--child", choices=("pi05", "openvla"), help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def run_child(model: str, argv: list[str]) -> dict[str, Any]:
    """One model in a fresh process; its last stdout line is its JSON result."""
    done = subprocess.run([sys.executable, __file__, *argv, "--child", model], stdout=subprocess.PIPE, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{model}: the measuring process failed (exit {done.returncode})")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    if args.child:
        print(json.dumps(measure(args.child, args)))
        return
    models = [args.only] if args.only else ["pi05", "openvla"]
    child = [f"--acts={args.acts}", f"--reps={args.reps}", f"--layers={args.layers}"]
    child += ["--skip-vocab"] * args.skip_vocab + ["--tiny"] * args.tiny
    results = [run_child(model, child) for model in models]
    print(table(results))
    for r in results:
        print(
            f"{r['model']}: weights by dtype (GiB) {r['build']['by_dtype']}; RSS at start {gib(r['rss_start'])} GiB; "
            f"process peak (ru_maxrss) {gib(r['ru_maxrss'])} GiB; torch threads {r['threads']}; notes {r['notes']}; "
            f"capture {r['capture']['records_per_act']} records / "
            f"{r['capture']['positions_per_act']} positions per act, "
            f"action unchanged by capture: {r['capture']['action_unchanged']}; "
            f"steered action differs: {r['steer']['action_changed']}; "
            f"RSS growth over the row: {r['row']['growth'] / 2**20:+.1f} MiB"
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
