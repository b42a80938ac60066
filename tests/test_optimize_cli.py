"""`needleplan optimize` on a tiny mesh: plan.json reports residual, step and robustness."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from needleplan.cli import app
from needleplan.needle.pose import NeedlePose, direction_from_angles

runner = CliRunner()
TINY = ["--set", "mesh.preset=uniform", "--set", "mesh.element_size_mm=22"]
TINY += ["--set", "simulation.step_mm=2"]


def test_plan_json_reports_residual_step_and_robustness(tmp_path):
    res = runner.invoke(app, ["optimize", "--out", str(tmp_path / "p"), "--quiet", *TINY])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "p" / "plan.json").read_text())
    its = data["iterations"]
    for it in its:
        for key in ("residual", "step", "residual_ratio", "step_ratio", "damping_weight"):
            assert key in it
        # the step is the residual times the damping weight
        for name, r in it["residual"].items():
            assert it["step"][name] == pytest.approx(it["damping_weight"] * r, abs=1e-12)
    # each simulated pose is the previous one plus its (damped) step
    for a, b in zip(its[:-1], its[1:], strict=True):
        for name, x in a["parameters"].items():
            assert b["parameters"][name] == pytest.approx(x + a["step"][name], abs=1e-9)
    plan = data["plan"]
    assert data["converged"] == plan["residual_converged"] == (plan["residual_ratio"] <= 1.0)
    if data["stop_reason"] == "stalled":
        assert its[-1]["step_converged"] and not its[-1]["residual_converged"]
    assert its[plan["iteration"] - 1]["error_mm"] == plan["error_mm"]
    rob = data["robustness"]
    assert len(rob["perturbations"]) == 6 and rob["plan_error_mm"] == pytest.approx(
        plan["error_mm"]
    )
    # each perturbed pose differs from the plan in one parameter only
    for p in rob["perturbations"]:
        for name in ("yaw_deg", "pitch_deg", "depth_mm"):
            expected = plan[name] + (p["delta"] if name == p["parameter"] else 0.0)
            assert p[name] == pytest.approx(expected, abs=1e-9)
    # the plan in the file is a real pose: its direction follows from its angles
    pose = NeedlePose(
        np.array(plan["insertion_point"]),
        direction_from_angles(plan["yaw_deg"], plan["pitch_deg"]),
        plan["depth_mm"],
    )
    np.testing.assert_allclose(pose.direction, plan["direction"], atol=1e-12)
    assert "Robustness, error mm with depth -0.5" in res.output


def test_robustness_can_be_turned_off(tmp_path):
    res = runner.invoke(
        app, ["optimize", "--out", str(tmp_path / "p"), "--quiet", "--no-robustness", *TINY]
    )
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "p" / "plan.json").read_text())["robustness"] is None
