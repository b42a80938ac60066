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


def test_example_02_planner_with_a_custom_model():
    ex = load("ex02_plan_with_your_own_model")
    out = ex.run()
    assert out["converged"] == 1.0 and out["simulations"] <= 6
    assert out["final_error_mm"] < 0.05 * out["first_error_mm"]
    # independent check: rebuild the plan from its printed numbers, re-simulate it with the
    # toy model and measure target-to-segment distances by dense sampling
    import numpy as np

    from needleplan.needle.pose import NeedlePose, direction_from_angles

    v = direction_from_angles(out["yaw_deg"], out["pitch_deg"])
    entry = np.array([out["entry_x_mm"], 70.0, out["entry_z_mm"]])
    x = ex.toy_tissue(NeedlePose(entry, v, out["depth_mm"]))
    s = np.linspace(0.0, out["depth_mm"], 100001)
    line = entry + s[:, None] * v
    dist = sum(np.min(np.linalg.norm(line - p, axis=1)) for p in x)
    assert dist == pytest.approx(out["final_error_mm"], abs=1e-3)
