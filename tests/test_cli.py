"""The CLI: instant help (no heavy imports at module level), tasks listing, clean user errors."""
import subprocess
import sys

HEAVY = ("torch", "mujoco", "h5py", "sae_lens", "matplotlib", "transformers", "gymnasium", "sklearn")


def test_cli_module_imports_nothing_heavy():
    code = "import sys, steering.cli; print(','.join(m for m in %r if m in sys.modules))" % (HEAVY,)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"heavy modules imported by `vla-steer --help`: {out.stdout}"


def test_help_lists_the_commands():
    out = subprocess.run([sys.executable, "-m", "steering.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for command in ("tasks", "collect", "render-demo"):
        assert command in out.stdout


def test_tasks_lists_every_task_and_style():
    from rollouts.tasks import TASKS

    out = subprocess.run([sys.executable, "-m", "steering.cli", "tasks"], capture_output=True, text=True)
    assert out.returncode == 0
    for name, task in TASKS.items():
        assert name in out.stdout and task.instruction in out.stdout
    assert "quickly" in out.stdout and "high" in out.stdout


def test_missing_file_is_a_one_line_error_with_exit_code_2(tmp_path):
    missing = tmp_path / "nope.hdf5"
    out = subprocess.run([sys.executable, "-m", "steering.cli", "render-demo", str(missing), "--out",
                          str(tmp_path / "x.gif")], capture_output=True, text=True)
    assert out.returncode == 2
    assert "nope.hdf5" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
