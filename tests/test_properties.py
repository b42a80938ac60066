"""Property tests (hypothesis): arbitrary scenario fields, meshes and needle poses either work
or fail with a documented NeedleplanError, never with an unhandled exception.

Small meshes and few, derandomized examples keep them fast and reproducible.
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import needleplan as npl
from needleplan.errors import MeshError, NeedlePathError, NeedleplanError
from needleplan.mesh.phantom import box_with_ellipsoid
from needleplan.needle.pose import NeedlePose, direction_from_angles
from needleplan.needle.validity import MIN_ENTRY_ANGLE_DEG, check_needle_path
from needleplan.scenario import load_scenario

FAST = settings(
    max_examples=30,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

FIELDS = [
    "mesh.preset",
    "mesh.element_size_mm",
    "mesh.size_mm",
    "mesh.prostate_semi_axes_mm",
    "mesh.prostate_centre_mm",
    "mesh.snap_interface",
    "mesh.kind",
    "mesh.path",
    "material.model",
    "material.regions.prostate.label",
    "material.regions.prostate.mu_MPa",
    "supports.fixed",
    "needle.insertion_point_mm",
    "needle.yaw_deg",
    "needle.pitch_deg",
    "needle.depth_mm",
    "needle.length_mm",
    "interaction.static_friction_N_per_mm",
    "interaction.kinetic_friction_N_per_mm",
    "simulation.step_mm",
    "simulation.newton_max_iterations",
    "simulation.linear_solver",
    "targets.points_mm",
    "output.time_series",
    "limits.max_nodes",
    "limits.max_memory_GB",
    "unknown.field",
]

# TOML literals: numbers of every kind, booleans, strings, arrays, tables
SCALARS = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "0", "-1", "1e-300", "1e300", "true", "false"]),
    st.floats(allow_nan=False, allow_infinity=False, width=32).map(repr),
    st.integers(-(10**20), 10**20).map(str),
    st.text(alphabet="abc xyz-_./", max_size=8).map(lambda s: repr(s)),
)
VALUES = st.one_of(
    SCALARS,
    st.lists(SCALARS, max_size=4).map(lambda xs: "[" + ", ".join(xs) + "]"),
    st.lists(st.lists(SCALARS, min_size=3, max_size=3), max_size=3).map(
        lambda xs: "[" + ", ".join("[" + ", ".join(x) + "]" for x in xs) + "]"
    ),
    st.just("{a = 1}"),
    st.just("no toml at all [["),
    st.sampled_from(["[1e300, 1e300, 1e300]", "[1e-300, 1e-300, 1e-300]", "[[1e300, 0, 0]]"]),
)


# plausible values, so that some combinations validate and build
GOOD = {
    "mesh.preset": ["'band'", "'paper'", "'uniform'"],
    "mesh.element_size_mm": ["13.0", "20", "30.0", "5.5"],
    "mesh.size_mm": ["[90.0, 70.0, 60.0]", "[60, 80, 50]", "[20.0, 20.0, 20.0]"],
    "mesh.prostate_semi_axes_mm": ["[10.0, 10.0, 10.0]", "[30, 40, 30]"],
    "mesh.snap_interface": ["false"],
    "material.model": ["'linear'"],
    "material.regions.prostate.mu_MPa": ["0.05"],
    "needle.insertion_point_mm": ["[45.0, 70.0, 30.0]", "[10.0, 70.0, 50.0]", "[1e9, 70, 30]"],
    "mesh.prostate_centre_mm": ["[1e9, 1e9, 1e9]", "[0.0, 0.0, 0.0]"],
    "needle.yaw_deg": ["30.0", "-80", "89"],
    "needle.pitch_deg": ["-30.0", "45"],
    "needle.depth_mm": ["10.0", "69.0", "71"],
    "simulation.step_mm": ["0.5", "20"],
    "targets.points_mm": ["[[45.0, 35.0, 30.0]]", "[[45, 60, 30], [45, 50, 30]]"],
    "limits.max_memory_GB": ["0.2"],
}
FIELD_VALUE = st.sampled_from(FIELDS).flatmap(
    lambda f: st.tuples(st.just(f), st.one_of(VALUES, st.sampled_from(GOOD.get(f, ["1.0"]))))
)


GOOD_VALUE = st.sampled_from(sorted(GOOD)).flatmap(
    lambda f: st.tuples(st.just(f), st.sampled_from(GOOD[f]))
)


@FAST
@given(st.one_of(st.lists(FIELD_VALUE, min_size=1, max_size=3), st.lists(GOOD_VALUE, max_size=4)))
def test_any_field_values_validate_or_fail_with_a_needleplan_error(pairs):
    overrides = ["mesh.preset=uniform", *(f"{k}={v}" for k, v in pairs)]
    try:
        sc = load_scenario(None, overrides)
        sc.check_work()
        sc.build()
    except NeedleplanError:
        pass


PLAUSIBLE = st.fixed_dictionaries(
    {
        "mesh.element_size_mm": st.floats(16.0, 40.0),
        "needle.insertion_point_mm": st.tuples(
            st.floats(2.0, 88.0), st.sampled_from([70.0] * 5 + [69.0, 0.0]), st.floats(2, 58)
        ),
        "needle.yaw_deg": st.floats(-60.0, 60.0),
        "needle.pitch_deg": st.floats(-60.0, 60.0),
        "needle.depth_mm": st.floats(0.5, 25.0),
        "simulation.step_mm": st.floats(2.0, 20.0),
        "interaction.puncture_force_N": st.floats(0.0, 3.0),
        "targets.points_mm": st.lists(
            st.tuples(st.floats(-2, 88), st.floats(2, 68), st.floats(2, 62)),
            min_size=1,
            max_size=3,
        ),
    }
)


def _toml(v):
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(float(v))


@pytest.mark.slow
@settings(max_examples=15, deadline=None, derandomize=True)
@given(PLAUSIBLE)
def test_plausible_scenarios_run_or_fail_with_a_documented_error(fields):
    overrides = ["mesh.preset=uniform", *(f"{k}={_toml(v)}" for k, v in fields.items())]
    overrides += ["output.time_series=false"]
    try:
        result, problem = npl.simulate(load_scenario(None, overrides))
    except NeedleplanError:
        return
    # a run that was accepted is physical: the tip stayed inside the undeformed block
    tip = result.pose.insertion_point + result.pose.depth_mm * result.pose.direction
    assert np.all(tip > -1e-9) and np.all(tip < np.array([90.0, 70.0, 60.0]) + 1e-9)
    assert np.all(np.isfinite(result.targets_final))
    assert len(result.steps) >= 1


# ------------------------------------------------------------------ meshes
COORDS = st.one_of(
    st.floats(-10, 10), st.sampled_from([math.nan, math.inf, 0.0, 1.0, 1e-12, 1e300])
)


@FAST
@given(
    nodes=st.lists(st.lists(COORDS, min_size=3, max_size=3), min_size=0, max_size=8),
    tets=st.lists(st.lists(st.integers(-2, 9), min_size=4, max_size=4), min_size=0, max_size=5),
    float_tets=st.booleans(),
)
def test_arbitrary_arrays_make_a_mesh_or_a_mesh_error(nodes, tets, float_tets):
    t = np.array(tets, dtype=float if float_tets else np.int64).reshape(-1, 4)
    if float_tets and t.size:
        t[0, 0] += 0.5
    try:
        mesh = npl.TetMesh(np.array(nodes, dtype=float).reshape(-1, 3), t)
    except MeshError:
        return
    # accepted meshes are valid: finite, positively oriented, every node used
    from needleplan.mesh.tetmesh import signed_volumes

    assert np.all(np.isfinite(mesh.nodes))
    assert np.all(signed_volumes(mesh.nodes, mesh.tets) > 0)
    assert np.unique(mesh.tets).size == mesh.n_nodes


@FAST
@given(data=st.binary(max_size=300), suffix=st.sampled_from([".vtu", ".vtk", ".msh", ".xdmf"]))
def test_arbitrary_mesh_files_read_or_fail_with_a_mesh_error(tmp_path_factory, data, suffix):
    from needleplan.mesh.io import read_mesh

    path = tmp_path_factory.mktemp("m") / f"m{suffix}"
    path.write_bytes(data)
    with pytest.raises(MeshError):
        read_mesh(path)


# ------------------------------------------------------------------ needle poses
MESH = box_with_ellipsoid(element_size_mm=15.0)
SIZE = np.array([90.0, 70.0, 60.0])


def _box_exit(p, v):
    """Distance along v from p (inside or on the box) to where the ray leaves the box."""
    with np.errstate(divide="ignore"):
        t = np.where(v > 0, (SIZE - p) / v, np.where(v < 0, -p / v, np.inf))
    return float(t.min())


@FAST
@given(
    x=st.floats(1.0, 89.0),
    z=st.floats(1.0, 59.0),
    yaw=st.floats(-89.0, 89.0),
    pitch=st.floats(-89.0, 89.0),
    depth=st.floats(0.1, 200.0),
)
def test_pose_check_agrees_with_the_box_geometry(x, z, yaw, pitch, depth):
    p = np.array([x, 70.0, z])
    v = direction_from_angles(yaw, pitch)
    inward = -v[1]  # cosine with the inward normal (0, -1, 0) of the front face
    exit_depth = _box_exit(p, v)
    assume(abs(depth - exit_depth) > 1e-6 * exit_depth)
    assume(abs(inward - math.sin(math.radians(MIN_ENTRY_ANGLE_DEG))) > 1e-9)
    try:
        path = check_needle_path(MESH, NeedlePose(p, v, depth))
    except NeedlePathError as exc:
        if inward <= math.sin(math.radians(MIN_ENTRY_ANGLE_DEG)):
            assert exc.field == "heading"
        else:
            assert exc.field == "depth" and depth > exit_depth
            assert f"{exit_depth:.2f} mm" in str(exc)
        return
    assert inward > math.sin(math.radians(MIN_ENTRY_ANGLE_DEG)) and depth < exit_depth
    assert path.exit_depth_mm == pytest.approx(exit_depth, rel=1e-9)


@FAST
@given(
    p=st.tuples(st.floats(-20, 110), st.floats(-20, 90), st.floats(-20, 80)),
    yaw=st.floats(-89.0, 89.0),
    pitch=st.floats(-89.0, 89.0),
    depth=st.floats(0.1, 100.0),
)
def test_any_pose_is_accepted_or_refused_with_a_field(p, yaw, pitch, depth):
    pose = NeedlePose(np.array(p), direction_from_angles(yaw, pitch), depth)
    try:
        check_needle_path(MESH, pose)
    except NeedlePathError as exc:
        assert exc.field in ("insertion_point", "heading", "depth")
        return
    # accepted: start on the surface (within the tolerance) and tip strictly inside the box
    tip = pose.insertion_point + depth * pose.direction
    assert np.all(tip > 0) and np.all(tip < SIZE)
