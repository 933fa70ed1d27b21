"""Every command's paths checked before it does any work or writes anything: its ``--out`` (the right
kind, writable, not one of its inputs, not the working directory or a folder holding an input) and
each input it names (there, of the right kind, and opening as what it should be).

:class:`steering.cli.options._Command` calls :func:`check_paths` before a command's body runs. An
output is the option ``--out``; what it must be is the ``kind`` given to :func:`steering.cli.options.out`.
An input is any other option whose value names an existing path; one whose name is in
:data:`INPUT_KINDS` is also opened by the library's own loader (a truncated or foreign file is
refused here, before a model loads).

Only the standard library is imported at the top (``vla-steer --help`` stays instant).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Optional

FILE, DIR = "file", "directory"  # as options.py names them


# ----- outputs ----------------------------------------------------------------------------------------
def check_output(out: Path, kind: Optional[str], reads: list[Path], may_be_input: bool = False) -> None:
    """Refuse (VlaSteerError naming ``--out``) an output of the wrong ``kind`` (FILE, DIR or None:
    either), one that cannot be written, the working directory or a folder above it, an input
    (unless ``may_be_input``: the command writes beside what it reads) or a folder holding one."""
    from vla_steer.errors import VlaSteerError

    shown = f"--out {out}"
    if out.is_dir() and kind == FILE:
        raise VlaSteerError(f"{shown} is a directory; expected a file to write")
    if out.exists() and not out.is_dir() and kind == DIR:
        raise VlaSteerError(f"{shown} is a file; expected a directory (or a path to create one)")
    here, target = Path.cwd().resolve(), out.resolve()
    if out.is_dir() or kind != FILE:
        if target == here or target in here.parents:
            raise VlaSteerError(f"{shown} is the working directory or a folder above it; choose a folder of its own")
    for read in reads:
        source = read.resolve()
        if source == target and not may_be_input:
            raise VlaSteerError(f"{shown} is an input of this command; choose another --out")
        if target in source.parents:
            raise VlaSteerError(f"{shown} holds {read}, an input of this command; choose another --out")
    _check_writable(out, shown)


def _check_writable(out: Path, shown: str) -> None:
    """The nearest existing folder at or above ``out`` takes a new file (probed with an unnamed
    temporary file: the check works for root too, and leaves nothing)."""
    from vla_steer.errors import VlaSteerError

    place = out if out.is_dir() else out.parent
    while not place.exists() and place != place.parent:
        place = place.parent
    if not place.is_dir():
        raise VlaSteerError(f"{shown}: {place} is a file, so nothing can be created under it")
    try:
        with tempfile.TemporaryFile(dir=place):
            pass
    except OSError as err:
        raise VlaSteerError(f"{shown}: cannot write in {place} ({err.strerror or err})") from None


# ----- inputs -----------------------------------------------------------------------------------------
def _demos(path: Path) -> None:
    from rollouts.datasets import demo_files, open_demos

    for file in demo_files(path):
        open_demos(file).close()


def _store(path: Path) -> None:
    from interp.activations import ActivationStore

    ActivationStore(path).close()


def _sae(path: Path) -> None:
    from sae.io import check_sae_dir

    check_sae_dir(path)


def _vectors(path: Path) -> None:
    """A vectors file, or a folder of them (not an empty one)."""
    from steering.vectors import VectorsError, load_vectors

    files = sorted(path.glob("*.safetensors")) if path.is_dir() else [path]
    if not files:
        raise VectorsError(f"{path} holds no vectors files (*.safetensors); expected a folder of them or one file")
    for file in files:
        load_vectors(file)


def _vectors_file(path: Path) -> None:
    from steering.vectors import load_vectors

    load_vectors(path)


def _manifest(path: Path) -> None:
    from steering.vectors import load_manifest

    load_manifest(path)


def _spec(path: Path) -> None:
    from steering.experiment.validation import load_spec

    load_spec(path)


def _steer_spec(path: Path) -> None:
    from steering.experiment.validation import load_steer_spec

    load_steer_spec(path)


def _text(path: Path) -> None:
    from vla_steer.files import read_text_file

    if not read_text_file(path, expected="expected a text file, one sequence per line").strip():
        from vla_steer.errors import VlaSteerError

        raise VlaSteerError(f"{path}: holds no text; expected one sequence per line")


def _clusters(path: Path) -> None:
    from interp.token_space import check_cluster_file

    check_cluster_file(path)


def _top_tokens(path: Path) -> None:
    from interp.value_vectors import read_top_tokens

    read_top_tokens(path)


def _run(path: Path) -> None:
    from steering.experiment.report import check_run_dir

    check_run_dir(path)


def _study(path: Path) -> None:
    from steering.experiment.findings import check_study

    check_study(path)


def _functional(path: Path) -> None:
    from steering.experiment.functional import load_functional

    load_functional(path)


def _tuning(path: Path) -> None:
    from steering.experiment.steer_specs import sweep_conditions

    sweep_conditions(path)


def _model(path: Path) -> None:
    from interp.adapters.inspect import check_model_dir

    check_model_dir(path)


def _folder(path: Path) -> None:
    from vla_steer.errors import VlaSteerError

    if not path.is_dir():
        raise VlaSteerError(f"{path} is not a directory; expected a folder a vla-steer command wrote")


#: Option name (the parameter's) -> what its path must open as. One name means one kind of file in
#: every command (see options.py); a path option not named here is checked to exist only.
INPUT_KINDS: dict[str, Callable[[Path], None]] = {
    "demos": _demos,
    "source": _demos,
    "a": _demos,
    "b": _demos,
    "acts": _store,
    "eval_acts": _store,
    "sae": _sae,
    "vectors": _vectors,
    "vectors_file": _vectors_file,
    "manifest": _manifest,
    "clusters": _clusters,
    "like": _clusters,
    "steer": _steer_spec,
    "spec": _spec,
    "text": _text,
    "run": _run,
    "tuning": _tuning,
    "top_tokens": _top_tokens,
    "sweeps": _folder,
    "studies": _study,
    "functional": _functional,
    "model": _model,
    "base_lm": _model,
}


#: Values of a path option that name no file: evaluate's two baseline policies.
NOT_PATHS = {"model": ("random", "expert")}


def check_input(name: str, path: Path, flag: str = "") -> None:
    """Refuse (VlaSteerError naming the file, and ``flag``, the option, where the loader's message
    does not name the file) an input that is missing or does not open as what the option ``name``
    reads."""
    from vla_steer.errors import VlaSteerError

    flag = flag or f"--{name.replace('_', '-')}"
    if str(path) in NOT_PATHS.get(name, ()):
        return
    check = INPUT_KINDS.get(name)
    if check is None and not path.exists():
        raise VlaSteerError(f"{flag} {path} does not exist")
    if path.exists() and not os.access(path, os.R_OK):
        raise VlaSteerError(f"{flag} {path} cannot be read (permission denied)")
    if check is None:
        return
    try:
        check(path)
    except VlaSteerError as err:
        message = str(err)
        raise type(err)(message if str(path) in message else f"{flag} {path}: {message}") from None


def _paths(value: Any) -> Iterator[Path]:
    if isinstance(value, (list, tuple)):
        for item in value:
            yield from _paths(item)
    elif isinstance(value, Path):
        yield value
    elif isinstance(value, str) and value:
        yield Path(value.partition("=")[2] or value)  # NAME=DIR (e.g. vectors --sae) names DIR


def _exists(path: Path) -> bool:
    try:
        return path.exists()
    except OSError:  # a value that is no path (a sentence longer than a file name may be)
        return False


def _shown_name(param: Any) -> str:
    """``--demos`` for an option, ``RUN`` for an argument."""
    opts = getattr(param, "opts", None) or [""]
    return opts[0] if opts[0].startswith("-") else param.name.upper()


def _path_options(params: list[Any]) -> set[str]:
    """The parameters whose values are paths (Path or a list of Path annotations), and the model."""
    names = set()
    for param in params:
        annotation = str(getattr(getattr(param, "type_descriptor", None), "annotation", ""))
        if "Path" in annotation or param.name in ("model", "sae"):
            names.add(param.name)
    return names


def check_paths(params: list[Any], values: dict[str, Any], output_kinds: dict[str, Any]) -> None:
    """The checks above for one command: ``params`` its click parameters, ``values`` what they were
    given, ``output_kinds`` the option name -> ``(kind, may_be_input)`` of each output."""
    declared = {p.name: _shown_name(p) for p in params}
    path_options = _path_options(params)
    inputs = [
        (name, path)
        for name, value in values.items()
        if name not in output_kinds and value is not None
        for path in _paths(value)
    ]
    reads = [path for _, path in inputs if _exists(path)]
    for name, (kind, may_be_input) in output_kinds.items():  # outputs first: nothing is read for a bad one
        out = values.get(name)
        if out is not None:
            chosen = kind(values) if callable(kind) else kind
            check_output(Path(out), chosen, reads, may_be_input)
    for name, path in inputs:
        if name in path_options:
            check_input(name, path, declared.get(name, ""))
