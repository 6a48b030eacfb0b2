"""Atomic writes: a failure mid-write keeps the old file and leaves no temporary file."""

import json

import pytest

from hnr_taichi.files import atomic_open, atomic_write_bytes, atomic_write_json


def test_replace_and_failure_keeps_old_file(tmp_path):
    path = tmp_path / "sub" / "out.json"
    atomic_write_json(path, {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1}
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_open(path, "w") as f:
            f.write('{"a": 2')
            raise RuntimeError("boom")
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in path.parent.iterdir()] == ["out.json"]
    atomic_write_bytes(path, b"x", b"y")
    assert path.read_bytes() == b"xy"


def test_bad_mode():
    with pytest.raises(ValueError, match="mode: expected 'wb' or 'w'"):
        with atomic_open("x", "a"):
            pass


def test_read_json_names_the_argument(tmp_path):
    from hnr_taichi.files import read_json

    good = tmp_path / "a.json"
    good.write_text('{"x": 1}')
    assert read_json(good, "path", "catalog JSON file") == {"x": 1}
    with pytest.raises(ValueError, match="templates: expected an existing template JSON file"):
        read_json(tmp_path / "missing.json", "templates", "template JSON file")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ValueError, match="path: expected valid JSON in"):
        read_json(bad, "path", "house spec .json")
