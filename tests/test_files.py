"""vla_steer.files: the one JSON reader every package uses (its messages name the file and what was
expected), the JSON writer's numpy and path values, and atomic directories."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vla_steer.errors import ModelError, VlaSteerError
from vla_steer.files import (
    atomic_dir,
    parse_yaml,
    read_json,
    read_json_object,
    read_optional_json,
    write_json_atomic,
)


def test_read_json_names_the_file_and_the_problem(tmp_path: Path) -> None:
    expected = "expected a run's config"
    (tmp_path / "dir").mkdir()
    (tmp_path / "bad.json").write_text('{"a": 1,\n oops}')
    (tmp_path / "blob.json").write_bytes(b'{"a": "\x00"}')
    (tmp_path / "list.json").write_text("[1, 2]")
    cases = {
        "missing.json": "missing.json is missing; expected a run's config",
        "dir": "dir: is a directory; expected",
        "bad.json": r"bad.json: not valid JSON \(Expecting property name .* at line 2, column 2\); expected",
        "blob.json": r"blob.json: a binary file \(byte 7 is not UTF-8 text\)",
    }
    for name, message in cases.items():
        with pytest.raises(ModelError, match=message):
            read_json(tmp_path / name, ModelError, expected)
    with pytest.raises(VlaSteerError, match="list.json: holds a JSON list, not an object"):
        read_json_object(tmp_path / "list.json")
    assert read_json(tmp_path / "list.json") == [1, 2]
    with pytest.raises(VlaSteerError, match="^nothing here$"):
        read_json(tmp_path / "missing.json", missing="nothing here")
    assert [read_optional_json(tmp_path / name) for name in ("missing.json", "bad.json", "list.json")] == [
        None,
        None,
        [1, 2],
    ]


def test_written_json_holds_numpy_values_and_paths_as_plain_json(tmp_path: Path) -> None:
    payload = {"n": np.int64(3), "x": np.float32(0.5), "a": np.arange(3), "p": Path("runs/x")}
    path = write_json_atomic(tmp_path / "out" / "p.json", payload)
    assert json.loads(path.read_text()) == {"n": 3, "x": 0.5, "a": [0, 1, 2], "p": "runs/x"}
    assert read_json_object(path) == json.loads(path.read_text())


def test_atomic_dir_replaces_a_directory_only_when_the_body_completes(tmp_path: Path) -> None:
    target = tmp_path / "site"
    with atomic_dir(target) as tmp:
        (tmp / "a.txt").write_text("first")
    with pytest.raises(RuntimeError), atomic_dir(target) as tmp:
        (tmp / "b.txt").write_text("second")
        raise RuntimeError("interrupted")
    assert [p.name for p in target.iterdir()] == ["a.txt"]
    with atomic_dir(target) as tmp:
        (tmp / "b.txt").write_text("second")
    assert [p.name for p in target.iterdir()] == ["b.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["site"]  # no temp or old copy left behind


def test_parse_yaml_refuses_a_key_given_twice_naming_the_line() -> None:
    assert parse_yaml("base: &b {x: 1, y: 2}\nc:\n  <<: *b\n  x: 3\n", "ok.yaml")["c"] == {"x": 3, "y": 2}
    with pytest.raises(VlaSteerError) as err:
        parse_yaml("a: 1\nb:\n  c: 2\n  c: 3\n", "spec.yaml")
    assert str(err.value) == (
        "spec.yaml, line 4, column 3: not valid YAML (found duplicate key 'c' (first given on line 3))"
    )
    with pytest.raises(VlaSteerError, match=r"x\.yaml, line 1, column 4: not valid YAML .*python/object"):
        parse_yaml("a: !!python/object:os.system x\n", "x.yaml")  # the safe loader: no Python tags
