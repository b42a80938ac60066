"""The mesh-convergence study: extrapolation against known sequences, and a tiny CLI run."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from needleplan.cli import app
from needleplan.experiments.convergence import extrapolate, refined
from needleplan.scenario import Scenario


def test_richardson_recovers_limit_and_order():
    h = np.array([8.0, 5.0, 3.0, 2.0])
    q = 2.0 + 3.0 * h**1.5
    ex = extrapolate(h, q)
    assert ex["value"] == pytest.approx(2.0, rel=1e-6)
    assert ex["order"] == pytest.approx(1.5, rel=1e-4)
    assert ex["monotone"]


def test_oscillating_sequence_is_not_extrapolated():
    ex = extrapolate([4.0, 2.0, 1.0], [1.0, 1.2, 1.1])
    assert ex["order"] is None and not ex["monotone"]
    assert ex["value"] == 1.1  # the finest
    assert ex["spread"] == pytest.approx(0.2 / 1.1)


def test_refinement_two_halves_every_element_size():
    base = Scenario.default()
    m1 = base.build().tissue.mesh
    m2 = refined(base.model_dump(mode="json"), 2.0).build().tissue.mesh
    ratio = np.median(m1.edge_lengths()) / np.median(m2.edge_lengths())
    assert ratio == pytest.approx(2.0, rel=0.05)


def test_convergence_cli_writes_study(tmp_path):
    out = tmp_path / "conv"
    res = CliRunner().invoke(
        app,
        [
            "convergence",
            "--out",
            str(out),
            "--sets",
            "5",
            "--refinements",
            "1,1.2,1.4",
            "--reoptimize-up-to",
            "1",
            "--workers",
            "1",
            "--quiet",
            "--set",
            "mesh.preset=uniform",
            "--set",
            "mesh.element_size_mm=22",
            "--set",
            "simulation.step_mm=6",
            "--set",
            'material.element="linear_tet"',
            "--set",
            "optimizer.max_iterations=2",
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads((out / "convergence.json").read_text())
    kinds = sorted({t["kind"] for t in data["tasks"]})
    assert kinds == ["coarse_plan", "plan", "unoptimized"]
    sm = data["summary"]["5"]
    assert len(sm["h_mm"]) == 3 and sm["h_mm"][0] > sm["h_mm"][-1]
    # the base-mesh plan inserted into the base mesh reproduces the plan's own error: the
    # pose rebuilt from the plan's parameters equals the planned one to round-off (the
    # parameters -> pose map is not an exact inverse at the last bit), and the insertion's
    # answers are determined to the Newton tolerance (a 1e-15 change of the pose moves the
    # targets by about 1e-8 mm), so the errors agree to that, not bitwise
    base_plan = sm["plans"]["1.0"]
    coarse = next(
        t for t in data["tasks"] if t["kind"] == "coarse_plan" and t["refinement"] == 1.0
    )
    np.testing.assert_allclose(coarse["parameters"], base_plan["parameters"], atol=1e-9)
    assert sm["coarse_plan_error_mm"]["1.0"] == pytest.approx(base_plan["error_mm"], abs=1e-6)
    assert (out / "convergence.png").stat().st_size > 1000
    assert "extrapolated" in (out / "convergence.md").read_text()


def test_a_plan_whose_depth_update_leaves_the_block_stops_inside_it():
    """Strong friction drags set 1's distal target so far that the paper's depth update asks for
    a tip beyond the 70 mm block; the study's plan stops the tip 2 mm inside, as reproduce does,
    instead of failing the whole study."""
    from needleplan.experiments.convergence import StudyTask, front, refined, run_study_task
    from needleplan.experiments.paper import set_targets
    from needleplan.needle.validity import depth_inside
    from needleplan.planning.linefit import pose_from_parameters
    from needleplan.scenario import apply_overrides, default_raw

    raw = apply_overrides(
        default_raw(),
        [
            "mesh.preset=uniform",
            "mesh.element_size_mm=22",
            "simulation.step_mm=6",
            'material.element="linear_tet"',
            "optimizer.max_iterations=3",
            "interaction.kinetic_friction_N_per_mm=0.8",
            "interaction.static_friction_N_per_mm=0.9",
        ],
    )
    out = run_study_task(StudyTask(1, 1.0, "plan", raw))
    sc = refined(raw, 1.0).with_targets(set_targets(1))
    pose = pose_from_parameters(np.asarray(out["parameters"]), front(sc))
    limit = depth_inside(sc.build().tissue.mesh, pose)
    assert pose.depth_mm <= limit + 1e-9
    assert pose.depth_mm == pytest.approx(limit, abs=1e-6)  # the clamp acted
