"""A reduced run of the paper's experiment (coarse mesh, two sets) through the CLI."""

import json

import pytest
from typer.testing import CliRunner

from needleplan.cli import app
from needleplan.experiments.paper import PAPER_TABLE_II, set_targets, target_sets

runner = CliRunner()


def test_target_grid_numbering():
    sets = target_sets()
    assert sets[1] == (35.0, 40.0) and sets[5] == (45.0, 30.0) and sets[9] == (55.0, 20.0)
    t = set_targets(5)
    assert t.tolist() == [[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]]
    assert sorted(PAPER_TABLE_II) == list(range(1, 10))


@pytest.fixture(scope="module")
def reduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro") / "r"
    res = runner.invoke(
        app,
        [
            "reproduce",
            "--out",
            str(out),
            "--quiet",
            "--sets",
            "5,9",
            "--baseline-sets",
            "9",
            "--max-evaluations",
            "8",
            "--workers",
            "2",
            "--set",
            "mesh.element_size_mm=18",
            "--set",
            "simulation.step_mm=2",
        ],
    )
    assert res.exit_code == 0, res.output
    return out, res.output


def test_reduced_reproduce_writes_the_report(reduced):
    out, text = reduced
    data = json.loads((out / "reproduce.json").read_text())
    assert [s["set"] for s in data["sets"]] == [5, 9]
    for s in data["sets"]:
        for key in (
            "set",
            "targets",
            "iterations",
            "first_error_mm",
            "last_error_mm",
            "insertion_point",
            "yaw_deg",
            "pitch_deg",
            "depth_mm",
        ):
            assert key in s
        assert s["stop_reason"] in ("converged", "cycle")
        assert s["last_error_mm"] < s["first_error_mm"]
        assert s["last_error_mm"] < 1.0
        assert s["iterations"] == len(s["history"])
        assert s["insertion_point"][1] == pytest.approx(70.0)
        # the plan is a simulated pose: the last one when converged, else the best one
        errors = [h["error_mm"] for h in s["history"]]
        plan_error = errors[-1] if s["converged"] else min(errors)
        assert s["last_error_mm"] == pytest.approx(plan_error)
    assert [s["set"] for s in data["linear"]] == [5, 9]
    assert [s["set"] for s in data["paper_rule"]] == [5, 9]  # the undamped comparison
    assert "(d) The paper's exact update" in (out / "comparison.md").read_text()
    assert data["nelder_mead"][0]["n_simulations"] <= 9
    for name in (
        "table2.md",
        "table3.md",
        "comparison.md",
        "fig5_target_grid.png",
        "error_history.png",
        "fig4_set5.png",
    ):
        assert (out / name).stat().st_size > 100
    assert "| 5 |" in (out / "table2.md").read_text()
    assert "Table II" in text and "| 9 |" in text
