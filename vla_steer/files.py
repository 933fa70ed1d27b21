"""Files every package writes and reads: atomic writes (every artifact appears complete or not at
all), JSON both ways, content digests and provenance, run identity, the episode log, the run lock."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterable, Iterator

from vla_steer.errors import RunInUseError, VlaSteerError


# ---- atomic writes ----------------------------------------------------------------------------
def _temp_beside(path: Path, kind: str = "tmp") -> Path:
    """A hidden name beside ``path``, unique to this process (same directory: the rename is atomic)."""
    return path.with_name(f".{path.name}.{kind}-{os.getpid()}")


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temp path beside `path`; rename it over `path` only if the body completes.

    Same directory so the rename is atomic; BaseException so Ctrl-C also cleans up, and a file
    already at `path` is untouched until the new one is complete.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_beside(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_dir(path: Path | str) -> Iterator[Path]:
    """Yield a temp directory beside ``path``; it replaces ``path`` only if the body completes
    (an existing directory stays intact until then)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_beside(path)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
        old = _temp_beside(path, "old")
        if path.exists():
            os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_text_atomic(path: Path | str, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def save_figure(fig: Any, path: Path | str, dpi: int | str = 120, **savefig: Any) -> Path:
    """Write a matplotlib figure as PNG atomically, then close it (``savefig``: more of
    ``Figure.savefig``'s options, e.g. ``bbox_inches``; ``dpi="figure"``: the figure's own)."""
    import matplotlib.pyplot as plt

    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, **savefig)
    plt.close(fig)
    return path


# ---- JSON -------------------------------------------------------------------------------------
def json_default(obj: Any) -> Any:
    """``json.dumps``'s ``default``: numpy scalars and arrays (and tensors), and paths, as plain JSON."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json_atomic(path: Path | str, payload: Any, indent: int = 2) -> Path:
    """Write ``payload`` to ``path`` as indented JSON (numpy values and paths as :func:`json_default`), atomically."""
    return write_text_atomic(path, json.dumps(payload, indent=indent, default=json_default) + "\n")


def read_text_file(
    path: Path | str, error: type[Exception] = VlaSteerError, expected: str = "", missing: str | None = None
) -> str:
    """The UTF-8 text of the file ``path``. A directory, a missing or unreadable file and a binary one
    (a NUL byte, or bytes that are not UTF-8) raise ``error``, its message naming the file and ending
    in ``expected`` (what the file should be); ``missing`` replaces the whole message of a missing file."""
    path = Path(path)
    end = f"; {expected}" if expected else ""
    if path.is_dir():
        raise error(f"{path}: is a directory{end}")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise error(missing or f"{path} is missing{end}") from None
    except OSError as err:
        raise error(f"{path}: cannot be read ({err.strerror or err}){end}") from None
    try:
        if b"\x00" in data:
            raise UnicodeDecodeError("utf-8", data, data.index(b"\x00"), data.index(b"\x00") + 1, "NUL byte")
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise error(f"{path}: a binary file (byte {err.start} is not UTF-8 text){end}") from None


def parse_yaml(text: str, path: Path | str, error: type[Exception] = VlaSteerError) -> Any:
    """The YAML document in ``text`` (read from ``path``), by PyYAML's safe loader (no Python tags),
    refusing a mapping that gives a key twice (YAML would keep the last silently). A syntax error or
    a duplicate key raises ``error`` naming the file, line and column: ``spec.yaml, line 3, column 5:
    not valid YAML (found duplicate key 'alpha' ...)``."""
    import yaml

    try:
        return yaml.load(text, Loader=_strict_yaml_loader())
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f", line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        parts = [getattr(err, "context", None), getattr(err, "problem", None)]
        problem = " ".join(("; ".join(p for p in parts if p) or str(err)).split())
        raise error(f"{path}{where}: not valid YAML ({problem})") from None


def _strict_yaml_loader() -> type:
    import yaml

    class StrictLoader(yaml.SafeLoader):
        def construct_mapping(self, node: Any, deep: bool = False) -> dict:
            if isinstance(node, yaml.MappingNode):
                seen: dict[Any, Any] = {}
                for key_node, _ in node.value:
                    if key_node.tag == "tag:yaml.org,2002:merge":  # `<<:` merges; explicit keys override it
                        continue
                    key = self.construct_object(key_node, deep=True)
                    try:
                        first = seen.setdefault(key, key_node)
                    except TypeError:  # an unhashable key: the base class says so
                        continue
                    if first is not key_node:
                        raise yaml.constructor.ConstructorError(
                            None,
                            None,
                            f"found duplicate key {key!r} (first given on line {first.start_mark.line + 1})",
                            key_node.start_mark,
                        )
            return super().construct_mapping(node, deep)

    return StrictLoader


def read_json(
    path: Path | str, error: type[Exception] = VlaSteerError, expected: str = "", missing: str | None = None
) -> Any:
    """The JSON value in the file ``path``; ``error`` as :func:`read_text_file` raises it, and where
    the text is not JSON (naming the line and column)."""
    text = read_text_file(path, error, expected, missing)
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        end = f"; {expected}" if expected else ""
        raise error(f"{path}: not valid JSON ({err.msg} at line {err.lineno}, column {err.colno}){end}") from None


def read_json_object(
    path: Path | str, error: type[Exception] = VlaSteerError, expected: str = "", missing: str | None = None
) -> dict[str, Any]:
    """:func:`read_json` of a file that must hold a JSON object."""
    value = read_json(path, error, expected, missing)
    if not isinstance(value, dict):
        end = f"; {expected}" if expected else ""
        raise error(f"{path}: holds a JSON {type(value).__name__}, not an object{end}")
    return value


def read_optional_json(path: Path | str) -> Any | None:
    """The JSON value in ``path``, or None where the file is missing, unreadable or not JSON (for
    files a reader can do without)."""
    try:
        return read_json(path)
    except VlaSteerError:
        return None


def toolkit_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vla-steer")
    except PackageNotFoundError:
        return "0+unknown"


def file_sha256(path: Path | str) -> str:
    """Content hash of a source file, for provenance records."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def provenance(sources: list[Path | str] | tuple = (), **extra: Any) -> dict[str, Any]:
    """What every artifact records about how it was made: version, inputs' hashes, config, seed."""
    return {"vla_steer_version": toolkit_version(), "sources": {str(p): file_sha256(p) for p in sources}, **extra}


# ---- content digests ------------------------------------------------------------------------
WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth", ".ckpt", ".npz", ".npy", ".h5", ".msgpack", ".gguf", ".onnx")
#: Files with a weights suffix that hold no weights (the golden check's stored inputs).
NOT_WEIGHTS = ("golden.safetensors",)


def named_digest(named: Iterable[tuple[str, str]]) -> str:
    """One SHA-256 over ``(name, digest)`` pairs, in name order: a folder's files by relative name,
    a store's sources by file name."""
    digest = hashlib.sha256()
    for name, sha in sorted(named):
        digest.update(name.encode() + b"\0" + sha.encode() + b"\n")
    return digest.hexdigest()


def tree_sha256(path: Path | str, suffixes: tuple[str, ...] | None = None, exclude: tuple[str, ...] = ()) -> str:
    """Content hash of a file, or of a directory's files (relative names and contents, sorted).

    ``suffixes`` keeps only the files whose names end so (e.g. a model's weights); a directory with
    none of them is hashed whole, so the digest never silently covers nothing. ``exclude``: file
    names left out (e.g. ``golden.safetensors``, inputs rather than weights).
    """
    path = Path(path)
    if path.is_file():
        return file_sha256(path)
    files = sorted(p for p in path.rglob("*") if p.is_file() and not p.name.startswith(".") and p.name not in exclude)
    if suffixes is not None:
        files = [p for p in files if p.name.endswith(suffixes)] or files
    return named_digest((p.relative_to(path).as_posix(), file_sha256(p)) for p in files)


def weights_sha256(model_dir: Path | str) -> str:
    """A model directory's weights digest: its weight files (golden inputs left out) by relative
    name and content. What runs, activation stores and shipped SAEs record as the model's identity."""
    return tree_sha256(model_dir, WEIGHT_SUFFIXES, exclude=NOT_WEIGHTS)


def weights_bytes(model: Path | str | None) -> int:
    """The size of a model directory's weight files (0 for None or a name that is not a directory)."""
    if model is None or not Path(model).is_dir():
        return 0
    return sum(p.stat().st_size for p in Path(model).rglob("*") if p.is_file() and p.name.endswith(WEIGHT_SUFFIXES))


# ---- what a file's numbers and fields must be ---------------------------------------------------
#: The largest safetensors header read (the format's own reader allows 100 MB).
MAX_SAFETENSORS_HEADER = 100_000_000


def check_safetensors(path: Path | str, error: type[Exception] = VlaSteerError, expected: str = "") -> dict[str, Any]:
    """The header of the safetensors file ``path`` (tensor name -> dtype, shape, data_offsets; the
    ``__metadata__`` strings), read without its tensors. A header that is not JSON, or tensors that
    run past the end of the file (a truncated copy) or leave part of it uncovered, raise ``error``
    naming the file; ``expected`` ends the message (what the file should be)."""
    path = Path(path)
    end = f"; {expected or 'expected a safetensors file'}"
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            length = int.from_bytes(f.read(8), "little")
            if size < 8 or not 2 <= length <= min(MAX_SAFETENSORS_HEADER, size - 8):
                raise error(f"{path}: not a safetensors file (a {size}-byte file, header length {length}){end}")
            header = json.loads(f.read(length))
    except FileNotFoundError:
        raise error(f"{path} is missing{end}") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory{end}") from None
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise error(f"{path}: its safetensors header is not JSON (a damaged file){end}") from None
    except OSError as err:
        raise error(f"{path}: cannot be read ({err.strerror or err}){end}") from None
    if not isinstance(header, dict):
        raise error(f"{path}: its safetensors header is not a JSON object{end}")
    spans = [t.get("data_offsets") for k, t in header.items() if k != "__metadata__" and isinstance(t, dict)]
    if len(spans) != len(header) - ("__metadata__" in header) or not all(
        isinstance(s, list) and len(s) == 2 and all(isinstance(v, int) for v in s) for s in spans
    ):
        raise error(f"{path}: its safetensors header has entries without data_offsets{end}")
    data = size - 8 - length
    stored = max((stop for _, stop in spans), default=0)
    if stored != data:
        state = "truncated" if stored > data else "longer than its tensors"
        raise error(f"{path}: {state} (its tensors need {stored} bytes after the header, the file holds {data}){end}")
    return header


def count_nonfinite(tensor: Any) -> int:
    """How many entries of a float tensor (torch or NumPy) are nan or inf; 0 for other dtypes."""
    if hasattr(tensor, "is_floating_point"):  # torch, imported only by whoever holds a tensor
        import torch

        return int((~torch.isfinite(tensor)).sum()) if tensor.is_floating_point() else 0
    import numpy as np

    array = np.asarray(tensor)
    return int((~np.isfinite(array)).sum()) if np.issubdtype(array.dtype, np.floating) else 0


def check_finite(tensors: Any, where: Path | str, error: type[Exception] = VlaSteerError) -> None:
    """Refuse (``error`` naming ``where`` and the tensor) a tensor holding nan or inf: ``tensors`` is a
    mapping of names to tensors (a state dict, a safetensors file's contents)."""
    for name, tensor in tensors.items():
        bad = count_nonfinite(tensor)
        if bad:
            raise error(
                f"{where}: tensor {name!r} holds {bad} non-finite value(s) (nan or inf); expected finite numbers"
            )


def check_fields(
    cls: type, data: Any, source: Path | str, error: type[Exception] = VlaSteerError, zero_ok: tuple[str, ...] = ()
) -> None:
    """Check a JSON object read for the dataclass ``cls`` (a model's config.json) against its fields'
    types before it is built: ``data`` must be an object; an int field takes a whole number (not a
    bool), >= 1 unless named in ``zero_ok`` (then >= 0); a float field a finite number; a bool
    field true or false; a str field a string; a ``tuple[X, ...]`` field a list of X. ``error``
    names ``source``, the key, the value and what was expected."""
    import dataclasses
    import math
    import typing

    if not isinstance(data, dict):
        raise error(f"{source}: holds a JSON {type(data).__name__}, not an object; expected a {cls.__name__}")
    hints = typing.get_type_hints(cls)

    def wrong(key: str, value: Any, expected: str) -> Exception:
        return error(f"{source}: key {key!r} is {value!r}; expected {expected}")

    def check(key: str, value: Any, kind: Any) -> None:
        origin = typing.get_origin(kind)
        if origin is tuple:
            if not isinstance(value, (list, tuple)):
                raise wrong(key, value, "a list")
            for item in value:
                check(key, item, typing.get_args(kind)[0])
        elif kind is bool and not isinstance(value, bool):
            raise wrong(key, value, "true or false")
        elif kind is int and (isinstance(value, bool) or not isinstance(value, int) or value < (key not in zero_ok)):
            raise wrong(key, value, f"a whole number >= {0 if key in zero_ok else 1}")
        elif kind is float and (
            isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
        ):
            raise wrong(key, value, "a finite number")
        elif kind is str and not isinstance(value, str):
            raise wrong(key, value, "a string")

    for field in dataclasses.fields(cls):
        if field.name in data:
            check(field.name, data[field.name], hints[field.name])


# ---- run directories that resume ---------------------------------------------------------------
class RunMismatchError(VlaSteerError):
    """A resume into a directory whose recorded identity (model, inputs, settings) differs."""


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    """Nested mappings and lists as dotted keys (``model.weights_sha256``, ``conditions[1].alpha``)."""
    if isinstance(value, dict) and value:
        out: dict[str, Any] = {}
        for key, item in value.items():
            out.update(_flatten(item, f"{prefix}.{key}" if prefix else str(key)))
        return out
    if isinstance(value, list) and value:
        out = {}
        for i, item in enumerate(value):
            out.update(_flatten(item, f"{prefix}[{i}]"))
        return out
    return {prefix: value}


def _shown(value: Any, missing: bool = False) -> str:
    if missing:
        return "(not recorded)"
    text = json.dumps(value, default=json_default)
    return text if len(text) <= 100 else text[:97] + "..."


def identity_changes(existing: dict, wanted: dict, ignore: tuple[str, ...] = ()) -> list[str]:
    """``key: was OLD, now NEW`` for every (flattened) key whose recorded value differs."""
    old = _flatten(json.loads(json.dumps(existing, default=json_default)))
    new = _flatten(json.loads(json.dumps(wanted, default=json_default)))
    skip = lambda key: key.split(".")[0].split("[")[0] in ignore  # noqa: E731
    keys = [
        k for k in dict.fromkeys([*new, *old]) if not skip(k) and (k not in old or k not in new or old[k] != new[k])
    ]
    return [f"{k} was {_shown(old.get(k), k not in old)}, now {_shown(new.get(k), k not in new)}" for k in keys]


def check_or_write_identity(path: Path | str, wanted: dict, what: str, ignore: tuple[str, ...] = ()) -> None:
    """A run directory belongs to one identity: ``path`` (its config.json) is written on the first
    run and compared key by key on every resume; a difference raises naming the key, old and new
    value. Keys in ``ignore`` (episode counts, GIF counts, the toolkit version) may change."""
    path = Path(path)
    if path.exists():
        existing = read_json(path, RunMismatchError, "pass --overwrite to start over")
        changes = identity_changes(existing if isinstance(existing, dict) else {}, wanted, ignore)
        if changes:
            more = f" (and {len(changes) - 4} more)" if len(changes) > 4 else ""
            raise RunMismatchError(
                f"{path}: this run directory holds a different {what}: "
                f"{'; '.join(changes[:4])}{more}; pass --overwrite to start over, "
                "or use another --out"
            )
        return
    write_json_atomic(path, wanted)


def clear_run(out_dir: Path | str, names: tuple[str, ...]) -> None:
    """``--overwrite``: remove a run's own files and folders (only those named), nothing else."""
    import shutil

    for name in names:
        target = Path(out_dir) / name
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        else:
            target.unlink(missing_ok=True)


RUN_LOCK_FILE = ".vla-steer.lock"


@contextmanager
def run_lock(run_dir: Path | str) -> Iterator[None]:
    """Hold a run directory for this process while it writes there.

    Two processes resuming one run would each redo the missing records and append them twice (or
    one would ``--overwrite`` the other's files): the second one gets a :class:`RunInUseError`
    before it touches anything. An advisory ``flock`` on a file the run keeps (never cleared by
    ``--overwrite``); the kernel releases it when the process exits, however it exits.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / RUN_LOCK_FILE, "a") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunInUseError(
                f"{run_dir}: another process is writing this run (it holds {RUN_LOCK_FILE}); "
                "let it finish or stop it before resuming, or write to another --out"
            ) from None
        yield


class JsonlLog:
    """An append-only JSON-lines file that a run resumes (``episodes.jsonl``): one flushed line per
    record, so an interrupted run loses at most the record being written.

    ``resume()`` first repairs the tail: a last line without its newline is kept if it is a
    complete JSON object (the newline is added) and cut otherwise, so the next record never gets
    glued to a fragment. Then it returns every record. Use as a context manager to ``append``.
    """

    def __init__(self, path: Path | str, what: str = "record"):
        self.path, self.what = Path(path), what
        self._sink: Any = None

    def read(self) -> Iterator[dict]:
        """The records; a torn last line is skipped, any other line that is not a JSON object raises
        (VlaSteerError naming the file and line), as does a file that is not text."""
        if not self.path.exists():
            return
        expected = f"expected one {self.what} per line, a JSON object"
        lines = read_text_file(self.path, expected=expected).splitlines()
        for number, line in enumerate(lines, 1):
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                record = None
            if isinstance(record, dict):
                yield record
            elif number != len(lines):
                raise VlaSteerError(f"{self.path}: line {number} is not a JSON object ({expected})")

    def repair_tail(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if not data or data.endswith(b"\n"):
            return
        start = data.rfind(b"\n") + 1
        try:
            complete = isinstance(json.loads(data[start:]), dict)
        except (json.JSONDecodeError, UnicodeDecodeError):
            complete = False
        with open(self.path, "r+b") as f:
            if complete:
                f.seek(0, os.SEEK_END)
                f.write(b"\n")
            else:
                f.truncate(start)

    def resume(self) -> list[dict]:
        self.repair_tail()
        return list(self.read())

    def __enter__(self) -> "JsonlLog":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.repair_tail()
        self._sink = open(self.path, "a")
        return self

    def append(self, record: dict) -> None:
        self._sink.write(json.dumps(record, default=json_default) + "\n")
        self._sink.flush()

    def __exit__(self, *exc: object) -> None:
        self._sink.close()
        self._sink = None
