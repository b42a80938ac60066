"""Hostile input: every refusal is fast, clear, a NeedleplanError, and writes nothing.

One test (or a parametrized group) per class of failure found by the issue's hostile-user
session: resource exhaustion, denial of service from small files, late checks, tracebacks,
silent nonsense, unclear messages. Output-folder safety is in test_output_staging.py.
"""

import math
import os
import re
import time

import numpy as np
import pytest
from typer.testing import CliRunner

import needleplan as npl
from needleplan.cli import app
from needleplan.errors import (
    InsertionError,
    MeshError,
    MeshFileError,
    NeedlePathError,
    NeedleplanError,
    PointOutsideMeshError,
    ScenarioError,
    WorkLimitError,
)
from needleplan.mesh.phantom import box_with_ellipsoid
from needleplan.scenario import Scenario, load_scenario
from needleplan.workload import phantom_counts, step_count

runner = CliRunner()


def refused(tmp_path, args, *words, code=2):
    """Run the CLI with ``--out tmp/out``; check exit code, message, nothing written."""
    user = tmp_path / "notes.txt"
    user.write_text("the user's own file")
    before = sorted(p.name for p in tmp_path.iterdir())
    t0 = time.perf_counter()
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "out"), "--quiet"])
    elapsed = time.perf_counter() - t0
    msg = " ".join(res.output.split())
    assert res.exit_code == code, res.output
    assert "Traceback" not in res.output
    for w in words:
        assert w in msg, (w, msg)
    assert not (tmp_path / "out").exists()  # no result appeared
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no staging folder left
    assert user.read_text() == "the user's own file"
    return msg, elapsed


# ------------------------------------------------------------------ 2. resource exhaustion
def test_phantom_counts_match_the_generator():
    for h in (13.0, 9.0, 20.0, 31.0):
        m = box_with_ellipsoid(element_size_mm=h)
        assert phantom_counts([90.0, 70.0, 60.0], h) == (m.n_nodes, m.n_elements)
    m = box_with_ellipsoid([40.0, 30.0, 20.0], [20.0, 15.0, 10.0], [8.0, 6.0, 5.0], 7.0)
    assert phantom_counts([40.0, 30.0, 20.0], 7.0) == (m.n_nodes, m.n_elements)
    # band meshes (the default's), also with a far size finer than the band's 5 mm: the band
    # and the axial size never coarsen the mesh
    band = {"band_centre_xz_mm": (45.0, 30.0), "band_half_width_mm": 10.0}
    for h, r in ((13.0, 1.0), (13.0, 1.5), (4.0, 1.0), (2.5, 1.0)):
        m = box_with_ellipsoid(
            element_size_mm=h, refinement=r, band_element_size_mm=5.0, axial_element_size_mm=6.5,
            **band,
        )
        counted = phantom_counts(
            [90.0, 70.0, 60.0], h, refinement=r, band=(45.0, 30.0, 10.0, 5.0),
            axial_element_size_mm=6.5,
        )
        assert counted == (m.n_nodes, m.n_elements)
        if h < 5.0:
            assert m.n_nodes >= 0.5 * box_with_ellipsoid(element_size_mm=h).n_nodes
    # tiny sizes give huge or infinite counts, never an overflow
    n, e = phantom_counts([90.0, 70.0, 60.0], 1e-300)
    assert n > 1e15 and e > 1e15
    assert math.isinf(phantom_counts([90.0, 70.0, 60.0], 5e-324)[0])


def test_step_count_matches_the_schedule():
    from needleplan.insertion import depth_schedule

    for depth, step in ((55.0, 1.0), (30.0, 2.0), (10.0, 3.0), (5.0, 7.0), (1.0, 0.1)):
        assert step_count(depth, step) == len(depth_schedule(depth, step))
    assert step_count(55.0, 1e-300) > 1e300


@pytest.mark.parametrize(
    ("override", "words"),
    [
        ("mesh.element_size_mm=0.34", ["19 628 786", "mesh.element_size_mm", "limits.max_nodes"]),
        ("mesh.element_size_mm=1e-5", ["mesh.element_size_mm", "limits.max_nodes"]),
        ("mesh.element_size_mm=1e-300", ["mesh.element_size_mm", "limits.max_nodes"]),
        ("simulation.step_mm=1e-9", ["simulation.step_mm", "needle.depth_mm", "max_steps"]),
        ("simulation.step_mm=1e-4", ["550 000 needle steps", "limits.max_steps"]),
        ("mesh.element_size_mm=1.5", ["memory", "limits.max_memory_GB"]),
    ],
)
def test_work_bounds_refuse_in_well_under_a_second(tmp_path, override, words):
    uniform = "mesh.preset=uniform"  # the counts quoted are those of the uniform phantom
    _, elapsed = refused(tmp_path, ["simulate", "--set", uniform, "--set", override], *words)
    assert elapsed < 0.5
    sc = tmp_path / "s.toml"
    key, value = override.split("=")
    section, field = key.split(".")
    preset = 'preset = "uniform"\n' if section == "mesh" else ""
    sc.write_text(f"[{section}]\n{preset}{field} = {value}\n")
    t0 = time.perf_counter()
    res = runner.invoke(app, ["validate", str(sc)])  # validate refuses them too
    assert time.perf_counter() - t0 < 0.5
    assert res.exit_code == 2 and words[-1] in res.output
    with pytest.raises(WorkLimitError) as info:
        load_scenario(None, [uniform, override]).build()
    assert info.value.limit in words[-1]


def test_limits_can_be_raised_and_lowered():
    sc = load_scenario(None, ["limits.max_steps=10", "simulation.step_mm=1.0"])
    with pytest.raises(WorkLimitError, match="limits.max_steps = 10"):
        sc.check_work()
    load_scenario(None, ["limits.max_steps=100"]).check_work()
    small = load_scenario(None, ["limits.max_memory_GB=0.01"])
    with pytest.raises(WorkLimitError, match="max_memory_GB = 0.01"):
        small.check_work()
    raised = ["limits.max_nodes=30000000", "limits.max_elements=200000000"]
    many = load_scenario(None, ["mesh.preset=uniform", "mesh.element_size_mm=0.34", *raised])
    with pytest.raises(WorkLimitError, match="max_memory_GB"):  # next cap: the memory
        many.check_work()


def test_a_memory_refusal_says_when_pardiso_would_fit():
    """50 669 nodes on the plain SuperLU path need about 21 GB (calibrated model), with Pardiso
    about 5.7 GB: under a 10 GB cap the refusal says so; under 2 GB it does not."""
    mesh = ["mesh.preset=uniform", "mesh.element_size_mm=2.5533"]
    mesh.append('simulation.linear_solver="scipy"')
    sc = load_scenario(None, [*mesh, "limits.max_memory_GB=10"])
    # (about 5.7 GB where numba is installed, 5.5 GB without: the libraries' base)
    with pytest.raises(WorkLimitError, match=r"needleplan\[fast\].*about 5\.[5-7] GB") as info:
        sc.check_work()
    assert "limits.max_memory_GB = 10" in str(info.value)
    assert re.search(r"needs about 2[01]\.\d GB", str(info.value))
    with pytest.raises(WorkLimitError) as info:
        load_scenario(None, [*mesh, "limits.max_memory_GB=2"]).check_work()
    assert "needleplan[fast]" not in str(info.value)


# ------------------------------------------------------------------ 3. small hostile files
def test_yaml_aliases_are_refused_at_once(tmp_path):
    lol = tmp_path / "lol.yaml"
    lines = ["a0: &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    for k in range(1, 9):
        lines.append(f"a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * 10) + "]")
    lol.write_text("\n".join(lines) + "\n")  # 10^9 elements when expanded
    assert lol.stat().st_size < 1000
    msg, elapsed = refused(tmp_path, ["simulate", str(lol)], "lol.yaml", "aliases", "line 2")
    assert elapsed < 0.5


def test_many_invalid_targets_list_a_capped_error(tmp_path):
    sc = tmp_path / "t.json"
    sc.write_text('{"targets": {"points_mm": [' + ",".join(['[1, 2, "x"]'] * 100_000) + "]}}")
    msg, elapsed = refused(tmp_path, ["simulate", str(sc)], "100000 problem(s)", "and 99980 more")
    assert msg.count("targets.points_mm.") == 20
    assert elapsed < 10.0


def test_many_valid_targets_are_refused_by_the_cap(tmp_path):
    sc = tmp_path / "t.json"
    sc.write_text('{"targets": {"points_mm": [' + ",".join(["[45, 35, 30]"] * 100_000) + "]}}")
    refused(tmp_path, ["simulate", str(sc)], "100 000 targets", "limits.max_targets")


def test_printed_target_table_is_capped(tmp_path):
    pts = [[45.0, 35.0 - 0.5 * k, 30.0] for k in range(25)]
    out = tmp_path / "o"
    res = runner.invoke(
        app,
        ["simulate", "--out", str(out), "--quiet"]
        + ["--set", f"targets.points_mm={pts}", "--set", "needle.depth_mm=5"]
        + ["--set", "simulation.step_mm=5", "--set", "output.time_series=false"],
    )
    assert res.exit_code == 0, res.output
    assert "target 20:" in res.output and "target 21:" not in res.output
    assert "and 5 more targets" in res.output
    import json

    assert len(json.loads((out / "result.json").read_text())["target_errors_mm"]) == 25


def test_deep_nesting_is_a_scenario_error(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    refused(tmp_path, ["simulate", str(deep)], "deep.json")


# ------------------------------------------------------------------ 6. no tracebacks
def test_optional_solver_is_checked_at_validation(tmp_path):
    from needleplan.fem.linsolve import available_linear_solvers

    if "pardiso" in available_linear_solvers():
        pytest.skip("pypardiso is installed")
    refused(
        tmp_path,
        ["simulate", "--set", "simulation.linear_solver='pardiso'"],
        "simulation.linear_solver",
        "needleplan[fast]",
    )


def test_schema_to_a_bad_place_is_a_message(tmp_path):
    res = runner.invoke(app, ["schema", "--output", "/proc/needleplan/s.json"])
    assert res.exit_code == 2 and "--output" in res.output and "Traceback" not in res.output
    (tmp_path / "f").write_text("x")
    res = runner.invoke(app, ["schema", "--output", str(tmp_path / "f" / "s.json")])
    assert res.exit_code == 2 and "--output" in res.output
    assert (tmp_path / "f").read_text() == "x"


def test_memory_error_is_a_message(tmp_path, monkeypatch):
    import needleplan.api

    def boom(*a, **k):
        raise MemoryError

    monkeypatch.setattr(needleplan.api, "simulate_insertion", boom)
    refused(tmp_path, ["simulate"], "ran out of memory", "limits.max_memory_GB")


def test_unexpected_failures_are_one_line_and_debug_shows_them(tmp_path, monkeypatch):
    import needleplan.api

    def bug(*a, **k):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(needleplan.api, "simulate_insertion", bug)
    refused(tmp_path, ["simulate"], "internal error", "ZeroDivisionError", "--debug", code=3)
    res = runner.invoke(app, ["--debug", "simulate", "--out", str(tmp_path / "o"), "--quiet"])
    assert isinstance(res.exception, ZeroDivisionError)
    assert not (tmp_path / "o").exists()


def test_zero_load_static_solve_returns_the_reference_state():
    mesh = box_with_ellipsoid(element_size_mm=20.0)
    held = mesh.node_sets["bottom"]
    material = npl.NeoHookean(lam=1.0, mu=0.1)
    res = npl.solve_static(mesh, material, held, np.zeros((held.size, 3)))
    assert np.all(res.displacement == 0) and np.all(res.reaction == 0)
    assert np.abs(res.stress).max() == 0.0  # the stress-free reference state
    res = npl.solve_static(
        mesh, material, held, np.zeros((held.size, 3)), np.zeros((mesh.n_nodes, 3))
    )
    assert np.all(res.displacement == 0)


# ------------------------------------------------------------------ 7. silent nonsense
@pytest.mark.parametrize(
    ("overrides", "words"),
    [
        # through the back face, heading out of the tissue
        (["needle.insertion_point_mm=[45.0, 0.0, 30.0]"], ["points out of the tissue", "180.0"]),
        # sliding along a side face
        (["needle.insertion_point_mm=[0.0, 35.0, 30.0]"], ["runs along the surface", "90.0"]),
        # a depth that runs 80 mm past the back face
        (["needle.depth_mm=150"], ["needle.depth_mm", "leave the tissue at depth 70.00 mm"]),
        # leaving through a side face
        (["needle.yaw_deg=60", "needle.depth_mm=80"], ["leave the tissue at depth 51.96 mm"]),
        # off the surface, in the air
        (["needle.insertion_point_mm=[45.0, 75.0, 30.0]"], ["not on the tissue surface"]),
        (["targets.points_mm=[[45, 35, 30], [100, 0, 0]]"], ["target 2 at [100, 0, 0]"]),
    ],
)
def test_needle_in_air_is_refused(tmp_path, overrides, words):
    args = ["simulate"] + [a for o in overrides for a in ("--set", o)]
    refused(tmp_path, args, *words)
    with pytest.raises(NeedlePathError):
        load_scenario(None, overrides).build()


def test_leaving_depth_is_where_the_needle_meets_the_surface():
    # independent: the line p + s v meets the plane x = 90 at s = (90 - 45) / sin(yaw)
    sc = load_scenario(None, ["needle.yaw_deg=60", "needle.depth_mm=80"])
    with pytest.raises(NeedlePathError, match=f"{45 / np.sin(np.radians(60)):.2f} mm"):
        sc.build()
    # a depth just short of it is accepted
    load_scenario(None, ["needle.yaw_deg=60", "needle.depth_mm=51.9"]).build()


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("[needle]\ndepth_mm = true\n", ["needle.depth_mm", "valid number", "True"]),
        ("[needle]\nyaw_deg = '5'\n", ["needle.yaw_deg", "valid number"]),
        ("[output]\nforce_plot = 'yes'\n", ["output.force_plot", "valid boolean"]),
        ("[optimizer]\nmax_iterations = 3.0\n", ["optimizer.max_iterations", "valid integer"]),
        (
            "[material.regions.a]\nlabel = 1.5\nlambda_MPa = 1.0\nmu_MPa = 0.1\n",
            ["material.regions.a.label", "valid integer"],
        ),
    ],
)
def test_strict_types(tmp_path, text, words):
    sc = tmp_path / "s.toml"
    sc.write_text(text)
    refused(tmp_path, ["simulate", str(sc)], "s.toml", *words)


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("d.yaml", "needle:\n  depth_mm: 40.0\nneedle:\n  yaw_deg: 3.0\n"),
        ("d.json", '{"needle": {"depth_mm": 40.0}, "needle": {"yaw_deg": 3.0}}'),
        ("d.toml", "[needle]\ndepth_mm = 40.0\n[needle]\nyaw_deg = 3.0\n"),
    ],
)
def test_duplicate_keys_are_refused(tmp_path, name, text):
    (tmp_path / name).write_text(text)
    msg, _ = refused(tmp_path, ["simulate", str(tmp_path / name)], name)
    assert "duplicate" in msg.lower() or "redefine" in msg.lower() or "declared" in msg.lower()


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n"])
def test_empty_scenario_file_is_refused(tmp_path, text):
    (tmp_path / "e.toml").write_text(text)
    refused(tmp_path, ["simulate", str(tmp_path / "e.toml")], "e.toml", "empty")


@pytest.mark.parametrize("sets", ["", ",", "0", "10", "5-1", "x"])
def test_reproduce_needs_real_sets(tmp_path, sets):
    msg, elapsed = refused(tmp_path, ["reproduce", "--sets", sets], "--sets")
    assert elapsed < 0.5


def test_api_requires_integer_indices():
    mesh = box_with_ellipsoid(element_size_mm=20.0)
    with pytest.raises(MeshError, match="integers"):
        npl.TetMesh(mesh.nodes, mesh.tets, regions=mesh.regions + 0.5)
    with pytest.raises(MeshError, match="integers"):
        npl.TetMesh(mesh.nodes, mesh.tets, node_sets={"a": [0.5, 1.0]})
    with pytest.raises(MeshError, match="integers"):
        npl.TetMesh(mesh.nodes, mesh.tets, regions=np.ones(mesh.n_elements, dtype=bool))
    held = mesh.node_sets["bottom"]
    with pytest.raises(MeshError, match="integers"):
        npl.solve_static(
            mesh, npl.NeoHookean(lam=1.0, mu=0.1), held + 0.25, np.ones((held.size, 3))
        )
    from needleplan.insertion import Tissue

    with pytest.raises(MeshError, match="integers"):
        Tissue(mesh, npl.NeoHookean(lam=1.0, mu=0.1), held.astype(float) + 0.5)
    # exact integers stored as floats are accepted, unchanged
    m2 = npl.TetMesh(mesh.nodes, mesh.tets, regions=mesh.regions.astype(float))
    np.testing.assert_array_equal(m2.regions, mesh.regions)


# ------------------------------------------------------------------ 8. clearer messages
def test_targets_are_numbered_from_one_in_errors():
    from needleplan.needle.targets import MaterialPoints

    mesh = box_with_ellipsoid(element_size_mm=20.0)
    pts = MaterialPoints([[45.0, 35.0, 30.0], [45.0, 35.0, 30.0], [200.0, 0.0, 0.0]])
    with pytest.raises(NeedlePathError, match=r"target\(s\) 3 of 3"):
        pts.locate(mesh.nodes, mesh.tets)


def test_quality_guard_rejection_is_worded_as_such():
    from needleplan.insertion import simulate_insertion

    sc = load_scenario(
        None,
        [
            "simulation.min_dihedral_deg=59.9",
            "needle.depth_mm=5",
            'interaction.model="nodal"',  # the guard belongs to the paper's node relocation
            "mesh.element_size_mm=13",
        ],
    )
    p = sc.build()
    with pytest.raises(InsertionError, match="mesh-quality guard min_dihedral_deg = 59.9"):
        simulate_insertion(p.tissue, p.pose, p.law, p.targets, p.settings)


def test_folder_and_fifo_are_not_reported_missing(tmp_path):
    (tmp_path / "d.toml").mkdir()
    refused(tmp_path, ["simulate", str(tmp_path / "d.toml")], "is a folder")
    if hasattr(os, "mkfifo"):
        os.mkfifo(tmp_path / "f.toml")
        _, elapsed = refused(tmp_path, ["simulate", str(tmp_path / "f.toml")], "not a regular")
        assert elapsed < 1.0  # not blocked reading the FIFO
    mesh_dir = tmp_path / "m.vtu"
    mesh_dir.mkdir()
    sc = Scenario.model_validate({"mesh": {"kind": "file", "path": str(mesh_dir)}})
    with pytest.raises(MeshFileError, match="is a folder"):
        sc.build()


def test_utf8_bom_is_accepted(tmp_path):
    sc = tmp_path / "bom.toml"
    sc.write_bytes(b"\xef\xbb\xbf[needle]\ndepth_mm = 40.0\n")
    assert load_scenario(sc).needle.depth_mm == 40.0


def test_meshio_failures_carry_a_reason(tmp_path):
    bad = tmp_path / "bad.vtu"
    bad.write_text("")
    from needleplan.mesh.io import read_mesh

    with pytest.raises(MeshError) as info:
        read_mesh(bad)
    text = str(info.value)
    assert "bad.vtu" in text and not text.rstrip(")").endswith(": ")
    assert "as vtu:" in text and len(text.split("as vtu:")[1].strip()) > 3


def test_messages_are_not_wrapped_off_a_terminal(tmp_path):
    res = runner.invoke(
        app, ["simulate", "--out", str(tmp_path / "o"), "--quiet", "--set", "needle.depth_mm=150"]
    )
    assert res.exit_code == 2
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and len(lines[0]) > 120


def test_library_messages_name_no_cli_flags():
    from needleplan.scenario import parse_override

    with pytest.raises(ScenarioError) as info:
        parse_override("no-equals-sign")
    assert "--" not in str(info.value)


def test_one_error_hierarchy_with_old_import_paths():
    from needleplan import errors
    from needleplan.insertion import InsertionError as E1
    from needleplan.mesh.locate import PointOutsideMeshError as E3
    from needleplan.scenario import ScenarioError as E2

    assert (E1, E2, E3) == (errors.InsertionError, errors.ScenarioError, PointOutsideMeshError)
    for cls in (E1, E2, E3, WorkLimitError, NeedlePathError, MeshFileError, errors.OutputError):
        assert issubclass(cls, NeedleplanError)


@pytest.mark.slow
def test_memory_estimate_bounds_a_measured_insertion():
    import json
    import subprocess
    import sys

    from needleplan.workload import estimate_memory_bytes

    if not os.path.exists("/proc/self/status"):
        pytest.skip("needs /proc/self/status (VmHWM)")
    # VmHWM: peak resident memory of this process image (ru_maxrss would include the forked
    # pytest process's before exec)
    code = (
        "import json, re; import needleplan as npl;"
        "from needleplan.scenario import load_scenario;"
        "sc = load_scenario(None, ['mesh.preset=paper']);"
        "r, p = npl.simulate(sc, keep_frames=True); m = p.tissue.mesh;"
        "print(json.dumps([m.n_nodes, m.n_elements, len(r.steps),"
        " 1024 * int(re.search(r'VmHWM:\\s*(\\d+)', open('/proc/self/status').read())[1])]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    n, m, steps, peak = json.loads(out.stdout)
    estimate = estimate_memory_bytes(
        n, m, steps, keep_frames=True, element="nodal_volume_tet", solver="auto"
    )
    # a whole insertion (what the model is calibrated on): conservative, not absurdly so
    print(f"peak {peak / 2**20:.0f} MiB, estimate {estimate / 2**20:.0f} MiB")
    assert peak <= estimate <= 3 * peak


def test_memory_model_follows_the_solver_and_bounds_the_published_peaks(monkeypatch):
    """The calibrated model (workload.MEMORY_MODEL) against peaks measured on whole insertions
    (BENCHMARKS.md, benchmarks/results/bench_insertion_memory.md): above each, by less than 2x;
    Pardiso's below SuperLU's; 'auto' is Pardiso's where pypardiso is installed."""
    import importlib.util

    from needleplan import workload
    from needleplan.workload import estimate_memory_bytes, memory_model_solver

    # the peaks were measured with numba installed (the [fast] extra): its base
    base = workload.BASE_BYTES
    measured_base = {"scipy": base["plain"] + base["numba"]}
    measured_base["pardiso"] = measured_base["scipy"] + base["pardiso"]
    monkeypatch.setattr(
        workload, "base_memory_bytes", lambda solver: measured_base[memory_model_solver(solver)]
    )

    MiB = 2.0**20
    measured = [  # nodes, elements, element, solver, peak MiB
        (50669, 270304, "nodal_volume_tet", "pardiso", 4329),
        (19881, 101792, "nodal_volume_tet", "scipy", 4945),
        (19881, 101792, "linear_tet", "pardiso", 1052),
        (10114, 49820, "linear_tet", "scipy", 821),
        (993, 3984, "nodal_volume_tet", "scipy", 289),
    ]
    for n, m, element, solver, peak in measured:
        est = estimate_memory_bytes(n, m, element=element, solver=solver) / MiB
        assert peak <= est <= 2 * peak, (n, element, solver, est, peak)
    for element in ("linear_tet", "nodal_volume_tet"):
        sizes = [estimate_memory_bytes(n, 5.0 * n, element=element) for n in (1e3, 1e4, 1e5)]
        assert sizes == sorted(sizes)
        assert estimate_memory_bytes(1e5, 5e5, element=element, solver="pardiso") < sizes[-1]
    has = importlib.util.find_spec("pypardiso") is not None
    assert memory_model_solver("auto") == ("pardiso" if has else "scipy")
    assert memory_model_solver("my-registered-solver") == "scipy"  # the larger model


@pytest.mark.parametrize("pts", ["[[45, 35, 30]]", "[[45, 35, 30], [45, 35, 30]]"])
def test_optimizer_needs_two_distinct_targets(tmp_path, pts):
    refused(tmp_path, ["optimize", "--set", f"targets.points_mm={pts}"], "targets.points_mm", "two")


def test_mesh_and_schema_outputs_below_a_file_are_messages(tmp_path):
    (tmp_path / "f").write_text("user data")
    for args in (
        ["mesh", str(tmp_path / "f" / "m.vtu")],
        ["schema", "-o", str(tmp_path / "f" / "s.json")],
    ):
        res = runner.invoke(app, args)
        msg = " ".join(res.output.split())
        assert res.exit_code == 2 and "is a file, not a folder" in msg, msg
        assert "default scenario" not in msg and ".tmp" not in msg
    assert (tmp_path / "f").read_text() == "user data"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]
