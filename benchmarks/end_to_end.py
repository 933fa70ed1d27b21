"""Episodes per second as users run them: whole `vla-steer` commands at ``--batch 1`` against the
defaults (``--batch 16``, a worker process per core), start-up included, in one run; then where
the time goes.

Baseline (named): each workload's own command with ``--batch 1`` (the one-episode loop, in one
process), run in the same session, in alternating order with the default (``--rounds 2``: A B B A),
so a load that drifts biases neither; ``--extra`` adds settings (e.g. ``'--workers 1'``: the
default batch in one process). Measured: the wall clock of the command from its start to its exit.

Workloads:
  evaluate    ``vla-steer evaluate --model tiny-vla-default --task stove_on --episodes 64 --seed 4242``
              (a task with failures that run to the 400-step limit: the tail of a batch)
  steered     the same task, 32 episodes, ``--steer`` the shipped faster preset
  conditions  ``vla-steer experiment run``: 20 conditions (unsteered, the first speed presets' block-0
              directions at 10 and 9 alphas) on stove_on, ``--episodes`` each, 300 steps
  demo        the demo's experiment (``DEMO/experiment/spec.json``; ``make demo`` writes it), when
              ``--demo DEMO`` is given

Where the time goes (``--profile``, in this process, the evaluate workload): start-up (imports,
the model's load and golden check), then per setting the policy's calls, physics, rendering, the
policy's thread waiting for envs (batched: the envs step on their own thread meanwhile), idle rows
(row slots offered but not run, as a share) and writing the run's files.

Run: ``python benchmarks/end_to_end.py [--only evaluate steered conditions] [--episodes 8]
[--rounds 2] [--demo runs/demo [--demo-episodes 10]] [--extra '--workers 1'] [--profile]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PRESETS = ROOT / "steering" / "presets" / "tiny-vla-default"
CLI = [sys.executable, "-m", "steering.cli"]


def evaluate_command(out: Path, episodes: int = 64, steer: Path | None = None) -> list[str]:
    command = [*CLI, "evaluate", "--model", "tiny-vla-default", "--task", "stove_on"]
    command += ["--episodes", str(episodes), "--seed", "4242", "--out", str(out), "--quiet"]
    return command + (["--steer", str(steer)] if steer else [])


def conditions_spec(folder: Path, episodes: int) -> Path:
    """20 conditions: unsteered, the block-0 speed directions (the first presets') at 10 and 9 alphas."""
    direction = {"type": "vector", "layer": 0, "positions": "instruction", "phase": "prefill"}
    conditions = [{"name": "unsteered", "type": "unsteered"}]
    conditions.append({**direction, "name": "faster", "vectors": "faster_L0.safetensors", "alpha": list(range(1, 11))})
    conditions.append({**direction, "name": "slower", "vectors": "slower_L0.safetensors", "alpha": list(range(1, 10))})
    spec = {
        "name": "twenty_conditions",
        "model": "tiny-vla-default",
        "base_dir": str(PRESETS),
        "tasks": ["stove_on"],
        "episodes": episodes,
        "seed": 5000,
        "max_steps": 300,
        "gifs": 0,
        "conditions": conditions,
    }
    path = folder / "twenty_conditions.json"
    path.write_text(json.dumps(spec))
    return path


def workloads(folder: Path, args: argparse.Namespace) -> dict[str, callable]:
    """name -> (out -> command)."""
    out = {
        "evaluate": lambda run: evaluate_command(run),
        "steered": lambda run: evaluate_command(run, 32, PRESETS / "faster.yaml"),
        "conditions": lambda run: [
            *CLI,
            "experiment",
            "run",
            str(conditions_spec(folder, args.episodes)),
            "--out",
            str(run),
            "--quiet",
        ],
    }
    if args.demo:
        spec = demo_spec(Path(args.demo), folder, args.demo_episodes)
        out["demo"] = lambda run: [*CLI, "experiment", "run", str(spec), "--out", str(run), "--quiet"]
    return {name: make for name, make in out.items() if not args.only or name in args.only}


def demo_spec(demo: Path, folder: Path, episodes: int | None) -> Path:
    """The demo's experiment spec (``make demo`` writes it), with ``episodes`` per cell where given."""
    path = demo / "experiment" / "spec.json"
    if not path.is_file():
        sys.exit(f"--demo {demo}: no experiment/spec.json there (make demo writes it)")
    spec = json.loads(path.read_text())
    spec["episodes"] = episodes or spec["episodes"]
    copy = folder / "demo_spec.json"
    copy.write_text(json.dumps(spec))
    return copy


def timed(command: list[str]) -> float:
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return time.perf_counter() - start


def compare(folder: Path, args: argparse.Namespace) -> None:
    """Each workload under each setting, rounds in alternating order; seconds and ratios to --batch 1."""
    settings = {"--batch 1": ["--batch", "1"], "default": [], **{extra: extra.split() for extra in args.extra}}
    print(f"{'workload':<12}" + "".join(f"{name + ' (s)':>22}" for name in settings) + "  ratios to --batch 1")
    for name, make in workloads(folder, args).items():
        seconds = dict.fromkeys(settings, 0.0)
        order = list(settings)
        for round_ in range(args.rounds):
            for i, setting in enumerate(order if round_ % 2 == 0 else order[::-1]):
                seconds[setting] += timed(make(folder / f"{name}-{round_}-{i}") + settings[setting])
        mean = {setting: total / args.rounds for setting, total in seconds.items()}
        ratios = "  ".join(f"{setting}: {mean['--batch 1'] / mean[setting]:.2f}x" for setting in order[1:])
        print(f"{name:<12}" + "".join(f"{mean[s]:>22.1f}" for s in order) + f"  {ratios}", flush=True)


# ----- where the time goes ------------------------------------------------------------------------
def profile(folder: Path) -> None:
    """The evaluate workload in this process, its time split, at batch 1 and at the default."""
    start = time.perf_counter()
    import torch  # noqa: F401  (the imports a command pays for)

    from interp.adapters.inspect import LoadOptions
    from interp.adapters.loader import load_policy
    from interp.models import resolve_model
    from rollouts.runner import EvalConfig, evaluate
    from steering.cli.options import DEFAULT_BATCH

    imported = time.perf_counter()
    model = str(resolve_model("tiny-vla-default"))
    policy = load_policy(model, 4242, LoadOptions(False, None))
    loaded = time.perf_counter()
    print(f"start-up: imports {imported - start:.1f} s, model load and golden check {loaded - imported:.1f} s")
    config = EvalConfig("stove_on", "", 64, 4242)
    for batch in (1, DEFAULT_BATCH):
        with _Meters(policy) as meters:
            wall = time.perf_counter()
            evaluate(policy, config, folder / f"profile-{batch}", quiet=True, model=model, batch=batch)
            wall = time.perf_counter() - wall
        print(f"batch {batch:>3}: {wall:.1f} s; " + meters.describe(wall))


class _Meters:
    """Timers around the policy's calls, the env's physics and rendering, the runner's waits and the
    run's writes, for the duration of a ``with`` (the methods are restored after)."""

    def __init__(self, policy):
        from rollouts import batched, env
        from vla_steer.files import JsonlLog

        self.targets = [
            (type(policy), "act", "policy"),
            (type(policy), "act_batch", "policy"),
            (env.TabletopEnv, "render_camera", "render"),
            (env.TabletopEnv, "step", "env"),
            (env.TabletopEnv, "reset", "env"),
            (JsonlLog, "append", "write"),
        ]
        self.seconds = dict.fromkeys(["policy", "render", "env", "write"], 0.0)
        self.runners: list = []  # the runners' own stats: waits and row slots
        runner_init = batched.LockstepRunner.__init__

        def init(runner, *args, **kwargs):
            runner_init(runner, *args, **kwargs)
            self.runners.append(runner)

        self._init = (batched.LockstepRunner, "__init__", init)
        self._saved: list = []

    def __enter__(self) -> _Meters:
        import threading

        depth = threading.local()
        for owner, name, meter in self.targets:
            original = getattr(owner, name)
            self._saved.append((owner, name, original))
            setattr(owner, name, self._timed(original, meter, depth))
        owner, name, init = self._init
        self._saved.append((owner, name, getattr(owner, name)))
        setattr(owner, name, init)
        return self

    def _timed(self, original, meter: str, depth):
        def timed(*args, **kwargs):
            nested = getattr(depth, meter, 0)  # act -> act_batch is one call
            setattr(depth, meter, nested + 1)
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                setattr(depth, meter, nested)
                if not nested:
                    self.seconds[meter] += time.perf_counter() - start

        return timed

    def __exit__(self, *exc) -> None:
        for owner, name, original in reversed(self._saved):
            setattr(owner, name, original)

    def describe(self, wall: float) -> str:
        s = self.seconds
        physics = s["env"] - s["render"]
        parts = [f"policy {s['policy']:.1f}", f"physics {physics:.1f}", f"rendering {s['render']:.1f}"]
        wait = sum(r.stats.wait_s for r in self.runners)
        slots, steps = sum(r.stats.slots for r in self.runners), sum(r.stats.steps for r in self.runners)
        parts += [f"waiting for envs {wait:.1f}", f"writing {s['write']:.2f}"]
        idle = f"idle rows {1 - steps / slots:.0%} of {slots} row slots" if slots else "one row, never idle"
        beside = max(0.0, s["policy"] + s["env"] - wall)
        return ", ".join(parts) + f" s; env work beside the policy {beside:.1f} s; {idle}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="*", help="workloads: evaluate steered conditions demo")
    parser.add_argument("--episodes", type=int, default=8, help="episodes per condition of 'conditions'")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--demo", help="a demo directory (make demo): adds its experiment")
    parser.add_argument("--demo-episodes", type=int, help="episodes per cell of the demo's experiment (its own: 30)")
    parser.add_argument("--extra", nargs="*", default=[], help="more settings, e.g. '--workers 1'")
    parser.add_argument("--profile", action="store_true", help="where the evaluate workload's time goes")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="end_to_end") as tmp:
        folder = Path(tmp)
        if args.profile:
            profile(folder)
        if args.only != []:
            compare(folder, args)


if __name__ == "__main__":
    main()
