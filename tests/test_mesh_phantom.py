"""The default phantom: sizes, exact volumes, region volume, quality, symmetry, node sets."""

import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from needleplan.mesh import box_with_ellipsoid, element_size_for_nodes, min_dihedral_angle
from needleplan.mesh.phantom import _bcc_node_count, _cells_per_axis

BOX = (90.0, 70.0, 60.0)
CENTRE = np.array([45.0, 25.0, 30.0])
SEMI = np.array([25.0, 22.0, 20.0])
ELLIPSOID_VOLUME = 4 / 3 * np.pi * 25 * 22 * 20  # 46077 mm^3


@pytest.fixture(scope="module")
def default():
    return box_with_ellipsoid()


@pytest.fixture(scope="module")
def fine():
    return box_with_ellipsoid(element_size_mm=5.0)


def test_default_size_near_paper(default):
    assert 500 <= default.n_nodes <= 700 and 2000 <= default.n_elements <= 3000
    # Documented counts: 7 x 5 x 5 cells.
    assert (default.n_nodes, default.n_elements) == (653, 2480)
    # Independent count: corners 8*6*6, centres 7*5*5, boundary-face centres 2*(35+25+35) = 190;
    # 4 tets per face of the grid: interior faces 6*5*5 + 7*4*5 + 7*5*4 = 430, boundary 190.
    assert default.n_nodes == 288 + 175 + 190
    assert default.n_elements == 4 * (430 + 190)


@pytest.mark.parametrize("mesh_name", ["default", "fine"])
def test_volumes_positive_and_sum_to_box(mesh_name, request):
    mesh = request.getfixturevalue(mesh_name)
    v = mesh.volumes()
    assert v.min() > 0
    assert v.sum() == pytest.approx(90 * 70 * 60, rel=1e-9)
    lo, hi = mesh.bounding_box()
    np.testing.assert_array_equal(lo, 0.0)
    np.testing.assert_array_equal(hi, BOX)


def test_prostate_volume_converges(default, fine):
    err_default = abs(default.volumes()[default.regions == 1].sum() / ELLIPSOID_VOLUME - 1)
    err_fine = abs(fine.volumes()[fine.regions == 1].sum() / ELLIPSOID_VOLUME - 1)
    assert err_default < 0.15
    assert err_fine < 0.03
    assert set(np.unique(default.regions)) == {0, 1}
    assert default.region_names == {0: "surrounding", 1: "prostate"}
    # Labels follow the centroid rule.
    lev = (((default.centroids() - CENTRE) / SEMI) ** 2).sum(axis=1)
    np.testing.assert_array_equal(default.regions, (lev < 1).astype(int))


def test_quality_bound(default, fine):
    for mesh in (default, fine):
        assert min_dihedral_angle(mesh.nodes, mesh.tets).min() >= 12.0
    plain = box_with_ellipsoid(snap_interface=False)
    # Unsnapped BCC in 12.9 x 14 x 12 mm cells: min dihedral about 40 deg.
    assert min_dihedral_angle(plain.nodes, plain.tets).min() > 35.0


def test_snapping_puts_nodes_on_ellipsoid_and_keeps_boundary(default):
    plain = box_with_ellipsoid(snap_interface=False)
    lev_s = (((default.nodes - CENTRE) / SEMI) ** 2).sum(axis=1)
    lev_p = (((plain.nodes - CENTRE) / SEMI) ** 2).sum(axis=1)
    assert np.sum(np.abs(lev_s - 1) < 1e-12) >= 20
    assert np.sum(np.abs(lev_p - 1) < 1e-12) == 0
    moved = np.flatnonzero(np.any(default.nodes != plain.nodes, axis=1))
    np.testing.assert_allclose(lev_s[moved], 1.0, rtol=1e-12)
    # Boundary nodes never move; moves are radial from the centre (parallel offsets).
    assert not np.isin(moved, default.boundary_nodes()).any()
    a = default.nodes[moved] - CENTRE
    b = plain.nodes[moved] - CENTRE
    np.testing.assert_allclose(np.linalg.norm(np.cross(a, b), axis=1), 0.0, atol=1e-9)
    np.testing.assert_array_equal(default.tets, plain.tets)


def test_deterministic(default):
    again = box_with_ellipsoid()
    np.testing.assert_array_equal(again.nodes, default.nodes)
    np.testing.assert_array_equal(again.tets, default.tets)
    np.testing.assert_array_equal(again.regions, default.regions)
    for name in default.node_sets:
        np.testing.assert_array_equal(again.node_sets[name], default.node_sets[name])


@pytest.mark.parametrize("h", [13.0, 7.0])
@pytest.mark.parametrize(("axis", "plane"), [(0, 45.0), (2, 30.0)])
def test_mirror_symmetry(h, axis, plane):
    mesh = box_with_ellipsoid(element_size_mm=h)
    mirrored = mesh.nodes.copy()
    mirrored[:, axis] = 2 * plane - mirrored[:, axis]
    dist, perm = cKDTree(mesh.nodes).query(mirrored)
    assert dist.max() < 1e-9
    assert np.unique(perm).size == mesh.n_nodes  # a permutation
    key = np.sort(mesh.tets, axis=1)
    key_m = np.sort(perm[mesh.tets], axis=1)
    order = np.lexsort(key.T[::-1])
    order_m = np.lexsort(key_m.T[::-1])
    np.testing.assert_array_equal(key[order], key_m[order_m])  # elements map to elements
    # ... with the same region label.
    np.testing.assert_array_equal(mesh.regions[order], mesh.regions[order_m])


@pytest.mark.parametrize(
    ("name", "axis", "value"),
    [
        ("left", 0, 0.0),
        ("right", 0, 90.0),
        ("back", 1, 0.0),
        ("front", 1, 70.0),
        ("bottom", 2, 0.0),
        ("top", 2, 60.0),
    ],
)
def test_node_sets_on_and_cover_planes(default, name, axis, value):
    idx = default.node_set(name)
    np.testing.assert_array_equal(default.nodes[idx, axis], value)
    np.testing.assert_array_equal(idx, np.flatnonzero(default.nodes[:, axis] == value))
    # Boundary faces with all three nodes in the set tile the face of the block.
    faces = default.boundary_faces()
    on = np.isin(faces, idx).all(axis=1)
    x = default.nodes[faces[on]]
    cross = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    dims = [d for d in range(3) if d != axis]
    assert 0.5 * np.linalg.norm(cross, axis=1).sum() == pytest.approx(
        BOX[dims[0]] * BOX[dims[1]], rel=1e-12
    )
    outward = 1.0 if value > 0 else -1.0
    assert np.all(cross[:, axis] * outward > 0)


def test_front_face_area_from_boundary(default):
    faces = default.boundary_faces()
    x = default.nodes[faces]
    n = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]) / 2
    front_faces = np.abs(x[:, :, 1] - 70.0).max(axis=1) < 1e-12
    assert n[front_faces, 1].sum() == pytest.approx(90 * 60, rel=1e-12)
    assert set(np.unique(faces[front_faces])) == set(default.node_set("front").tolist())


@pytest.mark.parametrize("target", [600, 5000, 60000, 250000])
def test_element_size_for_nodes(target):
    h = element_size_for_nodes(target)
    count = int(_bcc_node_count(_cells_per_axis(np.array(BOX), h)))
    assert abs(count / target - 1) < 0.25
    if target <= 5000:
        assert box_with_ellipsoid(element_size_mm=h).n_nodes == count


def test_large_mesh_fast_and_valid():
    h = element_size_for_nodes(100_000)
    t0 = time.perf_counter()
    mesh = box_with_ellipsoid(element_size_mm=h)
    elapsed = time.perf_counter() - t0
    assert 100_000 <= mesh.n_nodes <= 125_000
    assert elapsed < 15.0  # about 1-2 s on a laptop core
    assert mesh.volumes().min() > 0
    assert min_dihedral_angle(mesh.nodes, mesh.tets).min() >= 12.0
    pv = mesh.volumes()[mesh.regions == 1].sum()
    assert pv == pytest.approx(ELLIPSOID_VOLUME, rel=0.01)


def test_other_geometry_and_bad_arguments():
    mesh = box_with_ellipsoid(
        size_mm=(40, 30, 20), centre_mm=(10, 15, 10), semi_axes_mm=(12, 8, 9), element_size_mm=3
    )
    assert mesh.volumes().min() > 0
    assert mesh.volumes().sum() == pytest.approx(40 * 30 * 20, rel=1e-9)
    assert min_dihedral_angle(mesh.nodes, mesh.tets).min() >= 12.0
    one = box_with_ellipsoid(element_size_mm=1000.0)
    assert (one.n_nodes, one.n_elements) == (15, 24)
    with pytest.raises(ValueError, match="element_size_mm"):
        box_with_ellipsoid(element_size_mm=0)
    with pytest.raises(ValueError, match="semi_axes_mm"):
        box_with_ellipsoid(semi_axes_mm=(1, -1, 1))
    with pytest.raises(ValueError, match="more than"):
        box_with_ellipsoid(element_size_mm=0.05)


@pytest.mark.parametrize(
    "band", [None, (45.0, 30.0, 8.0, 4.0), (20.0, 50.0, 12.0, 3.0), (45.0, 30.0, 60.0, 6.0)]
)
@pytest.mark.parametrize("refinement", [1.0, 1.5])
def test_closed_form_counts_equal_the_built_mesh(band, refinement):
    from needleplan import workload
    from needleplan.mesh.phantom import box_with_ellipsoid

    size, centre, semi = [90.0, 70.0, 60.0], [45.0, 25.0, 30.0], [25.0, 22.0, 20.0]
    kw = (
        {}
        if band is None
        else dict(
            band_centre_xz_mm=band[:2], band_half_width_mm=band[2], band_element_size_mm=band[3]
        )
    )
    mesh = box_with_ellipsoid(
        size,
        centre,
        semi,
        element_size_mm=13.0,
        refinement=refinement,
        axial_element_size_mm=6.0,
        **kw,
    )
    n, m = workload.phantom_counts(
        size, 13.0, refinement=refinement, band=band, axial_element_size_mm=6.0
    )
    assert (n, m) == (mesh.n_nodes, mesh.n_elements)


def test_band_without_centre_follows_the_targets():
    from needleplan.scenario import load_scenario

    targets = "targets.points_mm=[[30.0,35.0,20.0],[34.0,25.0,24.0]]"
    sc = load_scenario(None, ["mesh.band={half_width_mm=6.0,element_size_mm=3.0}", targets])
    # centred on the targets' x-z box (32, 22), widened by its half extent 2 mm
    assert sc.mesh.band_box(sc.targets.points_mm) == (32.0, 22.0, 8.0)
    mesh = sc.load_mesh()
    edge = (np.abs(mesh.nodes[:, 1] - 70.0) < 1e-9) & (np.abs(mesh.nodes[:, 2]) < 1e-9)
    x = np.unique(np.round(mesh.nodes[edge, 0], 9))  # lattice corners on the front-bottom edge
    fine = np.diff(x)[(x[:-1] >= 24.0 - 1e-9) & (x[1:] <= 40.0 + 1e-9)]
    assert fine.size >= 5 and fine.max() <= 3.0 * 1.1  # ~3 mm cells (16 mm / 5) in [24, 40]
    assert np.diff(x).max() > 8.0  # coarse far away
    fixed = load_scenario(None, ["mesh.band={centre_xz_mm=[45.0,30.0]}", targets])
    assert fixed.mesh.band_box(fixed.targets.points_mm) == (45.0, 30.0, 10.0)


def test_with_targets_moves_a_following_band():
    from needleplan.scenario import load_scenario

    sc = load_scenario(None, ["mesh.band={half_width_mm=6.0,element_size_mm=3.0}"])
    moved = sc.with_targets([[20.0, 30.0, 40.0]])
    assert sc.mesh.band_box(sc.targets.points_mm) == (45.0, 30.0, 6.0)
    assert moved.mesh.band_box(moved.targets.points_mm) == (20.0, 40.0, 6.0)
    assert moved.targets.points_mm == [[20.0, 30.0, 40.0]]


def test_band_preset_is_the_band_mesh_and_composes_with_refinement():
    from needleplan.scenario import PhantomMesh, load_scenario

    explicit = [
        "mesh.preset=uniform",  # no preset fields: exactly these
        "mesh.element_size_mm=13",
        "mesh.band={half_width_mm=10,element_size_mm=5}",
        "mesh.axial_element_size_mm=6.5",
    ]
    # a preset override resets what came before it: the 8 mm is gone
    preset = load_scenario(None, ["mesh.element_size_mm=8", "mesh.preset=band"]).mesh
    ref = load_scenario(None, explicit).mesh
    assert preset.element_size_mm == 13.0 and preset.band == ref.band
    assert preset.axial_element_size_mm == 6.5 and ref.preset == "uniform"
    targets = load_scenario(None, []).targets.points_mm
    a, b = preset.load(targets_mm=targets), ref.load(targets_mm=targets)
    assert a.n_nodes == b.n_nodes and np.array_equal(a.tets, b.tets)
    # the default scenario, and a phantom with no preset field, are the band mesh
    assert load_scenario(None, []).mesh == preset == PhantomMesh()
    coarse = load_scenario(None, ["mesh.preset=paper"]).mesh.load(targets_mm=targets)
    assert a.n_nodes > 3 * coarse.n_nodes == 3 * 653  # the band is there
    # overrides after the preset change it; the preset leaves the refinement alone
    fine = load_scenario(None, ["mesh.preset=band", "mesh.refinement=1.5"]).mesh
    assert fine.refinement == 1.5
    ref_fine = load_scenario(None, [*explicit, "mesh.refinement=1.5"]).mesh
    assert fine.load(targets_mm=targets).n_nodes == ref_fine.load(targets_mm=targets).n_nodes
    assert load_scenario(None, ["mesh.element_size_mm=8"]).mesh.band == ref.band
    # in a file, fields given beside the preset win over the preset's
    assert PhantomMesh.model_validate({"preset": "band", "element_size_mm": 9}).element_size_mm == 9
    paper = PhantomMesh.model_validate({"preset": "paper"})
    assert paper.band is None and paper.element_size_mm == 13.0 and paper.refinement == 1.0
    # preset = null: the fields alone (no band)
    assert PhantomMesh.model_validate({"preset": None}).band is None
