"""The numbered examples run and reproduce their reference numbers."""

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_example_01_uniaxial_compression_matches_closed_form():
    out = load("ex01_uniaxial_compression").run()
    assert out["lateral_stretch"] == pytest.approx(out["lateral_stretch_exact"], rel=1e-8)
    assert out["force_N"] == pytest.approx(out["force_exact_N"], rel=1e-8)
    assert out["force_exact_N"] == pytest.approx(-0.0151684650 * 400, rel=1e-7)
