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


def test_example_03_implant_plan_meets_the_prescription_on_the_rested_anatomy():
    import numpy as np

    from needleplan.dosimetry import MODEL_6711, CylinderY, DoseGrid, Ellipsoid
    from needleplan.implant import load_plan
    from needleplan.implant.inverse import evaluate_lattice, lattice_needles
    from needleplan.implant.run import compute_dose

    plan = load_plan(EXAMPLES / "implant_prostate.toml")
    n = len(plan.needles)
    seeds = {"planned": ([plan.planned_seeds(k) for k in range(n)], [np.array([0, -1, 0])] * n)}
    dose = compute_dose(plan, seeds)
    d, m = dose.doses["planned"], dose.masks["prostate"]
    assert np.mean(d[m] >= 145.0) >= 0.95  # V100 >= 95 %
    assert np.sort(d[m])[::-1][int(np.ceil(0.9 * m.sum())) - 1] >= 145.0  # D90 >= 100 %
    assert 40 <= m.sum() / 1000 <= 50  # the phantom's prostate, about 46 cm^3
    # the committed plan is the documented inverse-planning step's choice
    prostate = Ellipsoid((45.0, 25.0, 30.0), (25.0, 22.0, 20.0))
    needles = lattice_needles(
        prostate, 70.0, margin_mm=2.0, seed_pitch_mm=7.5, urethra=CylinderY((45.0, 30.0), 3.0)
    )
    assert [nd["hole_mm"] for nd in needles] == [nd.hole_mm for nd in plan.needles]
    for a, b in zip(needles, plan.needles, strict=True):
        np.testing.assert_allclose(a["seed_depths_mm"], b.seed_depths_mm, atol=0.005)
    pts = DoseGrid.covering([0, 0, 0], [90, 70, 60], 1.0).points()
    s, *_ = evaluate_lattice(needles, 70.0, pts[prostate.contains(pts)], 145.0, 0.96, MODEL_6711)
    assert plan.seeds.air_kerma_strength_U == pytest.approx(s, abs=1e-4)
