"""How a command runs: the exit codes, one-line errors and warnings, the rule for a run's output
folder, clean-up after a failed start, the verdict on crashed episodes, and progress.

Exit codes: 0 done; 1 the work could not be done (:class:`RunFailed`, e.g. every episode crashed,
or an unexpected exception, with its traceback); 2 a usage or input error (a typer/click usage
error, or a ``VlaSteerError``: its message on one line, no traceback); 130 interrupted (Ctrl-C).

Only typer and the standard library are imported at the top (``vla-steer --help`` stays instant).
"""

from __future__ import annotations

import shlex
import sys
import warnings
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Optional

import typer

DONE, FAILED, USAGE, INTERRUPTED = 0, 1, 2, 130


class RunFailed(Exception):
    """The command could not do its work (the input was fine): exit 1 with this message."""


def one_line(message: object) -> str:
    return "; ".join(line.strip() for line in str(message).splitlines() if line.strip())


def format_warning(
    message: Warning | str, category: type[Warning], filename: str, lineno: int, line: Optional[str] = None
) -> str:
    """A warning as the user reads it: ``warning: <message>``, one line (no library path or source).

    Installed as ``warnings.formatwarning``, not ``showwarning``: a caller that records warnings
    (``warnings.catch_warnings(record=True)``, as pytest does) still records them."""
    return f"warning: {one_line(message)}\n"


def run(app: typer.Typer, argv: Optional[list[str]] = None) -> None:
    """Run the command line ``argv`` (default: ``sys.argv[1:]``) and exit with its code."""
    from vla_steer.errors import VlaSteerError
    from vla_steer.interrupts import latched_interrupts

    formatted = warnings.formatwarning
    warnings.formatwarning = format_warning
    try:
        with latched_interrupts():  # a Ctrl-C swallowed inside native code still stops the long loops
            app(args=argv, prog_name="vla-steer")
    except VlaSteerError as err:
        typer.echo(f"error: {one_line(err)}", err=True)
        sys.exit(USAGE)
    except RunFailed as err:
        typer.echo(f"error: {one_line(err)}", err=True)
        sys.exit(FAILED)
    except KeyboardInterrupt:  # one raised outside a command (typer maps those inside to 130)
        typer.echo("interrupted", err=True)
        sys.exit(INTERRUPTED)
    except SystemExit as done:
        if done.code == INTERRUPTED:
            typer.echo("interrupted", err=True)
        raise
    finally:
        warnings.formatwarning = formatted


def command_line() -> str:
    """This process's command line, as a user would type it (recorded in provenance)."""
    return shlex.join(["vla-steer", *sys.argv[1:]])


# ----- a run's output folder ---------------------------------------------------------------------------
def _inside(path: Path, folder: Path) -> bool:
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


def prepare_run(
    out: Path,
    overwrite: bool,
    reads: Iterable[Optional[Path | str]] = (),
    *,
    resumable: bool = True,
    delete: bool = True,
    also: Iterable[Path] = (),
) -> None:
    """The one rule for a command that writes a run to ``out``, applied before any work.

    ``--overwrite`` deletes ``out`` (and the folders in ``also``, e.g. its checkpoints) to start
    over, and is refused when any of ``reads`` lies in one of them: it never deletes a command's
    input. ``delete=False``: the library deletes it itself, after checking its own inputs. Without
    ``--overwrite``, a ``resumable`` command resumes what ``out`` holds (the library checks that it
    was made with the same settings); one that cannot resume stops when ``out`` is not empty.
    """
    from vla_steer.errors import VlaSteerError

    targets = [Path(out), *map(Path, also)]
    if overwrite:
        for read in (Path(r) for r in reads if r is not None):
            for target in targets:
                if (target.exists() or target.is_symlink()) and _inside(read, target):
                    raise VlaSteerError(
                        f"--overwrite would delete {read}, which this command reads (it is in "
                        f"{target}): choose another --out"
                    )
        if delete:
            for target in targets:
                _remove(target)
        return
    if not resumable and _holds_anything(Path(out)):
        raise VlaSteerError(
            f"{out} exists{' and is not empty' if Path(out).is_dir() else ''}; this command cannot resume a run: "
            "pass --overwrite "
            "to replace it, or choose another --out"
        )


def _holds_anything(path: Path) -> bool:
    return path.is_file() or path.is_symlink() or (path.is_dir() and any(path.iterdir()))


def _remove(path: Path) -> None:
    import shutil

    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


@contextmanager
def removed_on_error(path: Path, keep: Optional[Callable[[Path], bool]] = None) -> Iterator[None]:
    """Bad input leaves nothing behind: a file or folder that did not exist before this command is
    removed again when the command fails, unless ``keep(path)`` says it already holds results."""
    existed = path.exists() or path.is_symlink()
    try:
        yield
    except BaseException:
        if not existed and path.exists() and not (keep is not None and keep(path)):
            _remove(path)
        raise


def holds_episodes(run_dir: Path) -> bool:
    """Whether a run folder logged any episode (a failed run that did is kept, to resume)."""
    from rollouts.runner import EPISODES_FILE

    episodes = run_dir / EPISODES_FILE
    return episodes.is_file() and episodes.stat().st_size > 0


def shards_hold_rows(shard_dir: Path) -> bool:
    """Whether a failed sharded collection committed rows worth resuming."""
    from interp.activations import ActivationStore
    from vla_steer.errors import VlaSteerError

    for path in shard_dir.glob("*.h5"):
        try:
            with ActivationStore(path) as store:
                if store.n_rows:
                    return True
        except VlaSteerError:
            return True  # not ours to judge: keep the folder
    return False


# ----- the verdict on crashed episodes ---------------------------------------------------------------------
def check_crashes(out: Path, conditions: dict[str, dict]) -> None:
    """A condition whose every episode crashed measured nothing: say so (one warning line each); when
    that is every episode of the run, fail (:class:`RunFailed`, exit 1) naming the first error.
    ``conditions``: name -> its summary (``episodes``, ``errors``)."""
    from rollouts.runner import read_episodes

    dead = [point for point, s in conditions.items() if s["episodes"] and s["errors"] == s["episodes"]]
    if not dead:
        return
    errors: dict[str, str] = {}
    for record in read_episodes(out):
        if record.get("error"):
            errors.setdefault(record.get("condition", ""), one_line(record["error"]))
    if len(dead) == len(conditions):
        first = next(iter(errors.values()), "unknown")
        raise RunFailed(
            f"every episode of {out} crashed ({sum(s['episodes'] for s in conditions.values())} "
            f"episodes); nothing was measured. First error: {first} (all in {out}/episodes.jsonl)"
        )
    for point in dead:
        typer.echo(f"warning: every episode of {point} crashed: {errors.get(point, 'unknown')}", err=True)


# ----- progress ------------------------------------------------------------------------------------------
def hide_progress_bars() -> Callable[[], None]:
    """Turn off every tqdm bar this process starts (the libraries' too, e.g. sae-lens's training bar
    or a model's weight loading); returns the function that turns them back on."""
    from tqdm import tqdm

    original = vars(tqdm)["__init__"]
    disable_at = 10  # tqdm(iterable, desc, total, leave, file, ncols, ..., disable)

    def quiet_init(self: Any, *args: Any, **kwargs: Any) -> None:
        if len(args) > disable_at:
            args = (*args[:disable_at], True, *args[disable_at + 1 :])
        else:
            kwargs["disable"] = True
        original.__get__(self, type(self))(*args, **kwargs)

    tqdm.__init__ = quiet_init

    def restore() -> None:
        tqdm.__init__ = original

    return restore


class Stages:
    """Stage-by-stage progress on stderr for work made of a few long steps (no per-item count):
    a tqdm line naming the running stage, with elapsed time; ``--quiet`` turns it off."""

    def __init__(self, desc: str, quiet: bool):
        self.desc, self.quiet, self.bar, self.running = desc, quiet, None, False

    def __enter__(self) -> "Stages":
        from tqdm import tqdm

        self.bar = tqdm(desc=self.desc, unit="stage", disable=self.quiet, bar_format="{desc} ({n_fmt} done, {elapsed})")
        return self

    def __call__(self, stage: str) -> None:
        if self.running:  # the previous stage is done
            self.bar.update(1)
        self.running = True
        self.bar.set_description_str(f"{self.desc}: {stage}")

    def __exit__(self, *exc: object) -> None:
        if exc[0] is None and self.running:
            self.bar.update(1)
            self.bar.set_description_str(f"{self.desc}: done", refresh=False)
        self.bar.close()


@contextmanager
def counting(desc: str, quiet: bool, unit: str = "it", total: Optional[int] = None) -> Iterator[Any]:
    """A tqdm bar for work that reports ``(done, total)``: yields ``tick(done, total)``."""
    from tqdm import tqdm

    with tqdm(desc=desc, unit=unit, total=total, disable=quiet) as bar:

        def tick(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        yield tick
