"""Tests of the JSON results files."""

from __future__ import annotations

import enum
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from needleplan.output import read_json, to_jsonable, write_json


class Kind(enum.Enum):
    RIGID = "rigid"


@dataclass
class Result:
    name: str
    error_mm: float
    tip: np.ndarray
    history: list[float] = field(default_factory=list)
    out: Path = Path("runs/a")


def test_numpy_types_convert():
    obj = {
        "f64": np.float64(1.5),
        "f32": np.float32(0.25),
        "i64": np.int64(7),
        "u8": np.uint8(3),
        "b": np.bool_(True),
        "arr": np.arange(6, dtype=np.int32).reshape(2, 3),
        "farr": np.array([0.5, np.nan, np.inf]),
        "barr": np.array([True, False]),
        "path": Path("a") / "b.vtu",
        "tuple": (1, np.int16(2)),
        "set": {3, 1, 2},
        "enum": Kind.RIGID,
        np.int64(5): "numpy key",
        2: "int key",
    }
    out = to_jsonable(obj)
    assert out == {
        "f64": 1.5,
        "f32": 0.25,
        "i64": 7,
        "u8": 3,
        "b": True,
        "arr": [[0, 1, 2], [3, 4, 5]],
        "farr": [0.5, None, None],
        "barr": [True, False],
        "path": str(Path("a") / "b.vtu"),
        "tuple": [1, 2],
        "set": [1, 2, 3],
        "enum": "rigid",
        "5": "numpy key",
        "2": "int key",
    }
    assert type(out["f64"]) is float and type(out["i64"]) is int and type(out["b"]) is bool
    assert all(type(v) is int for row in out["arr"] for v in row)


def test_nan_becomes_null(tmp_path):
    p = write_json(tmp_path / "r.json", {"a": float("nan"), "b": np.nan, "c": [1.0, math.inf]})
    text = p.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"a": None, "b": None, "c": [1.0, None]}


def test_dataclass_round_trip(tmp_path):
    r = Result("set 1", np.float64(0.42), np.array([1.0, 2.0, 3.0]), [5.0, 1.0, np.nan])
    p = write_json(tmp_path / "sub" / "dir" / "result.json", {"results": [r, r], "n": 2})
    assert p == tmp_path / "sub" / "dir" / "result.json"
    expected = {
        "name": "set 1",
        "error_mm": 0.42,
        "tip": [1.0, 2.0, 3.0],
        "history": [5.0, 1.0, None],
        "out": str(Path("runs/a")),
    }
    back = read_json(p)
    assert back == {"results": [expected, expected], "n": 2}
    assert back == to_jsonable({"results": [r, r], "n": 2})
    assert p.read_text().startswith('{\n  "results": [')  # indent=2
    assert [q.name for q in p.parent.iterdir()] == ["result.json"]  # no temp file


def test_plain_round_trip_exact(tmp_path):
    obj = {"x": [0.1, 1e-300, -2.5e17], "s": "µm ≠ mm", "none": None, "nested": {"k": [[]]}}
    assert read_json(write_json(tmp_path / "o.json", obj)) == obj


def test_unsupported_type_names_location_and_writes_nothing(tmp_path):
    with pytest.raises(TypeError, match=r"\$\['runs'\]\[1\].*complex"):
        write_json(tmp_path / "bad.json", {"runs": [1.0, 1 + 2j]})
    with pytest.raises(TypeError, match="object"):
        to_jsonable({"o": object()})
    assert list(tmp_path.iterdir()) == []


def test_failed_write_keeps_old_file(tmp_path):
    p = write_json(tmp_path / "r.json", {"v": 1})
    with pytest.raises(TypeError):
        write_json(p, {"v": object()})
    assert read_json(p) == {"v": 1}
