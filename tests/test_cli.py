"""Command-line interface: outputs, overrides, validation errors, no half-written output."""

import json
import xml.etree.ElementTree as ET

import meshio
import numpy as np
import pytest
from typer.testing import CliRunner

from needleplan.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "run"
    res = runner.invoke(
        app,
        [
            "simulate",
            "--out",
            str(out),
            "--quiet",
            "--set",
            "needle.depth_mm=30",
            "--set",
            "simulation.step_mm=2",
        ],
    )
    assert res.exit_code == 0, res.output
    return out, res.output


def test_simulate_writes_documented_outputs(simulated):
    out, text = simulated
    data = json.loads((out / "result.json").read_text())
    for key in ("targets_initial", "targets_final", "error_mm", "needle", "steps"):
        assert key in data
    for key in ("insertion_point", "direction", "yaw_deg", "pitch_deg", "depth_mm"):
        assert key in data["needle"]
    assert data["needle"]["depth_mm"] == 30.0
    assert len(data["steps"]) == 15
    step = data["steps"][-1]
    assert step["depth_mm"] == pytest.approx(30.0)
    for key in ("axial_force_N", "n_stuck", "n_slipping", "newton_iterations"):
        assert key in step
    # error is consistent with the reported target positions and needle segment
    p = np.array(data["needle"]["insertion_point"])
    v = np.array(data["needle"]["direction"])
    x = np.array(data["targets_final"])
    s = np.clip((x - p) @ v, 0, 30.0)
    assert data["error_mm"] == pytest.approx(np.linalg.norm(x - p - s[:, None] * v, axis=1).sum())
    assert "error" in text and "mm" in text
    assert (out / "force_depth.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_time_series_opens_and_has_fields(simulated):
    out, _ = simulated
    root = ET.parse(out / "insertion.pvd").getroot()
    files = [d.get("file") for d in root.iter("DataSet")]
    times = [float(d.get("timestep")) for d in root.iter("DataSet")]
    assert len(files) == 16 and times[0] == 0.0 and times[-1] == pytest.approx(30.0)
    m = meshio.read(out / files[-1])
    assert set(m.point_data) >= {"displacement_mm", "node_state"}
    assert set(m.cell_data) >= {"region", "cauchy_stress_MPa"}
    ref = m.point_data["reference_position_mm"] + m.point_data["displacement_mm"]
    np.testing.assert_allclose(m.points, ref, atol=1e-9)
    needle = meshio.read(out / "insertion_needle_0015.vtu")
    np.testing.assert_allclose(needle.points[-1], [45.0, 40.0, 30.0], atol=1e-9)


def test_bad_scenario_names_file_field_and_value(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[needle]\nyaw_deg = 'sideways'\n[interaction]\ncutting_force_N = -2\n")
    out = tmp_path / "never"
    res = runner.invoke(app, ["simulate", str(bad), "--out", str(out), "--quiet"])
    assert res.exit_code == 2
    msg = " ".join(res.output.split())
    assert "bad.toml" in msg and "needle.yaw_deg" in msg and "'sideways'" in msg
    assert "interaction.cutting_force_N" in msg and "-2" in msg
    assert not out.exists()
    assert not list(tmp_path.glob(".never*"))


def test_override_errors_are_clear(tmp_path):
    res = runner.invoke(
        app, ["simulate", "--out", str(tmp_path / "o"), "--quiet", "--set", "needle.depth_mm=-5"]
    )
    assert res.exit_code == 2
    assert "needle.depth_mm" in res.output and "-5" in res.output
    res = runner.invoke(
        app, ["simulate", "--out", str(tmp_path / "o"), "--quiet", "--set", "needle.colour=red"]
    )
    assert res.exit_code == 2 and "needle.colour" in res.output


def test_failed_run_leaves_no_output(tmp_path):
    out = tmp_path / "out"
    res = runner.invoke(
        app,
        [
            "simulate",
            "--out",
            str(out),
            "--quiet",
            "--set",
            "targets.points_mm=[[500.0, 0.0, 0.0]]",
        ],
    )
    assert res.exit_code == 2 and "outside the tissue" in res.output
    assert not out.exists()


def test_schema_and_validate(tmp_path):
    res = runner.invoke(app, ["schema", "--output", str(tmp_path / "s.json")])
    assert res.exit_code == 0
    schema = json.loads((tmp_path / "s.json").read_text())
    assert "needle" in schema["properties"]
    sc = tmp_path / "sc.yaml"
    sc.write_text("needle:\n  yaw_deg: 5.0\n")
    res = runner.invoke(app, ["validate", str(sc)])
    assert res.exit_code == 0 and '"yaw_deg": 5.0' in res.output


def test_mesh_command_writes_a_readable_mesh(tmp_path):
    res = runner.invoke(app, ["mesh", str(tmp_path / "m.vtu"), "--set", "mesh.preset=paper"])
    assert res.exit_code == 0, res.output
    from needleplan.mesh.io import read_mesh
    from needleplan.scenario import Scenario

    m = read_mesh(tmp_path / "m.vtu")
    # the paper's 13 mm phantom: 7 x 5 x 5 BCC cells = corners + centres + face centres
    cells = (7, 5, 5)
    corners = (cells[0] + 1) * (cells[1] + 1) * (cells[2] + 1)
    faces = cells[0] * cells[1] + cells[1] * cells[2] + cells[0] * cells[2]
    assert m.n_nodes == corners + cells[0] * cells[1] * cells[2] + 2 * faces
    assert set(np.unique(m.regions)) == {0, 1}
    # the default scenario's mesh is the band mesh around its targets: 5 mm cells near the
    # needle line (x = 45, z = 30 mm), 13 mm far from it
    res = runner.invoke(app, ["mesh", str(tmp_path / "d.vtu")])
    assert res.exit_code == 0, res.output
    d = read_mesh(tmp_path / "d.vtu")
    assert d.n_nodes == Scenario.default().load_mesh().n_nodes > 3 * m.n_nodes
    edges = d.nodes[d.tets[:, 1]] - d.nodes[d.tets[:, 0]]
    mid = 0.5 * (d.nodes[d.tets[:, 1]] + d.nodes[d.tets[:, 0]])
    near = np.hypot(mid[:, 0] - 45.0, mid[:, 2] - 30.0) < 5.0
    far = np.hypot(mid[:, 0] - 45.0, mid[:, 2] - 30.0) > 30.0
    length = np.linalg.norm(edges, axis=1)
    assert length[near].max() < 0.6 * length[far].max()


def test_simulate_a_mesh_read_from_a_file(tmp_path):
    """A 'patient' mesh from a file (here the phantom written as Gmsh), scenario in YAML."""
    from needleplan.mesh.io import write_mesh
    from needleplan.mesh.phantom import box_with_ellipsoid

    write_mesh(tmp_path / "patient.msh", box_with_ellipsoid(element_size_mm=18.0))
    sc = tmp_path / "patient.yaml"
    sc.write_text(
        "mesh:\n  kind: file\n  path: patient.msh\n"
        "supports:\n  fixed: []\n  planes:\n    - {axis: z, value_mm: 0.0}\n"
        "needle:\n  depth_mm: 20.0\n"
        "simulation:\n  step_mm: 2.0\n"
        "targets:\n  points_mm: [[45.0, 60.0, 30.0], [45.0, 55.0, 30.0]]\n"
        "output:\n  time_series: false\n"
    )
    out = tmp_path / "out"
    res = runner.invoke(app, ["simulate", str(sc), "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    data = json.loads((out / "result.json").read_text())
    assert data["mesh"]["n_nodes"] == box_with_ellipsoid(element_size_mm=18.0).n_nodes
    assert len(data["steps"]) == 10
    assert not (out / "insertion.pvd").exists() and (out / "force_depth.png").exists()
    moved = np.subtract(data["targets_final"], data["targets_initial"])
    assert np.all(moved[:, 1] < 0)  # dragged along -y, the insertion direction
    # a missing file is reported with its path
    sc.write_text("mesh:\n  kind: file\n  path: nowhere.vtu\n")
    res = runner.invoke(app, ["simulate", str(sc), "--out", str(out / "x"), "--quiet"])
    assert res.exit_code == 2 and "nowhere.vtu" in res.output


def test_validate_runs_the_checks_of_a_build_and_rejects_non_finite_values(tmp_path):
    sc = tmp_path / "s.toml"
    sc.write_text("[supports]\nfixed = ['nope']\n")
    res = runner.invoke(app, ["validate", str(sc)])
    assert res.exit_code == 2
    assert "s.toml" in res.output and "supports.fixed" in res.output and "'nope'" in res.output
    res = runner.invoke(
        app,
        [
            "validate",
            str(sc),
            "--set",
            "supports.fixed=['bottom']",
            "--set",
            "needle.insertion_point_mm=[nan, 70.0, 30.0]",
        ],
    )
    assert res.exit_code == 2 and "needle.insertion_point_mm.0" in res.output
    binary = tmp_path / "b.toml"
    binary.write_bytes(b"\xff\xfe\x00junk")
    res = runner.invoke(app, ["validate", str(binary)])
    assert res.exit_code == 2 and "b.toml" in res.output and "UTF-8" in res.output


def test_the_cli_starts_without_numpy():
    """Importing the package and the CLI (every command's start-up, the help) loads neither
    numpy nor scipy nor matplotlib: they cost 0.1-1 s and are imported on first use."""
    import subprocess
    import sys

    code = (
        "import sys, needleplan, needleplan.cli, needleplan.errors\n"
        "heavy = [m for m in ('numpy', 'scipy', 'matplotlib') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
