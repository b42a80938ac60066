"""Mesh file I/O: round trips, read errors naming the file, atomic writes."""

import os

import meshio
import numpy as np
import pytest

from needleplan.errors import MeshError
from needleplan.mesh import TetMesh, box_with_ellipsoid, orient_tets, read_mesh, write_mesh
from needleplan.mesh import io as mio


@pytest.fixture(scope="module")
def phantom():
    return box_with_ellipsoid()


def _dir_listing(path):
    return sorted(os.listdir(path))


@pytest.mark.parametrize("ext", [".vtu", ".vtk", ".msh", ".xdmf"])
def test_round_trip(tmp_path, phantom, ext):
    path = tmp_path / f"phantom{ext}"
    disp = np.arange(phantom.n_nodes * 3, dtype=float).reshape(-1, 3) * 1e-3
    strain = np.linspace(0, 1, phantom.n_elements)
    write_mesh(path, phantom, point_data={"u": disp}, cell_data={"strain": strain})
    back = read_mesh(path)
    np.testing.assert_allclose(back.nodes, phantom.nodes, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(back.tets, phantom.tets)
    np.testing.assert_array_equal(back.regions, phantom.regions)
    assert set(back.node_sets) == set(phantom.node_sets)
    for name, idx in phantom.node_sets.items():
        np.testing.assert_array_equal(back.node_sets[name], idx)
    # Extra data is in the file.
    raw = meshio.read(path)
    np.testing.assert_allclose(raw.point_data["u"], disp)
    np.testing.assert_allclose(np.concatenate(raw.cell_data["strain"]).ravel(), strain)
    expected_files = {f"phantom{ext}"} | ({"phantom.h5"} if ext == ".xdmf" else set())
    assert set(_dir_listing(tmp_path)) == expected_files  # no temp files left


def test_gmsh_is_binary_22_with_physical_tags_and_names(tmp_path, phantom):
    path = tmp_path / "p.msh"
    write_mesh(path, phantom)
    head = path.read_bytes()[:40]
    assert head.startswith(b"$MeshFormat\n2.2 1 8\n")
    raw = meshio.read(path)
    phys = np.concatenate(raw.cell_data["gmsh:physical"])
    np.testing.assert_array_equal(phys, phantom.regions + 1)
    np.testing.assert_array_equal(np.concatenate(raw.cell_data["gmsh:geometrical"]), phys)
    assert {k: tuple(v) for k, v in raw.field_data.items()} == {
        "surrounding": (1, 3),
        "prostate": (2, 3),
    }
    back = read_mesh(path)
    assert back.region_names == {0: "surrounding", 1: "prostate"}
    # Reading the physical tags instead of our "region" field.
    by_phys = read_mesh(path, region_field="gmsh:physical")
    np.testing.assert_array_equal(by_phys.regions, phantom.regions + 1)
    assert by_phys.region_names == {1: "surrounding", 2: "prostate"}


def _tet_pair():
    nodes = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    return nodes, tets


@pytest.mark.parametrize("field", ["gmsh:physical", "medit:ref", "CellEntityIds", "region"])
def test_region_field_defaults(tmp_path, field):
    nodes, tets = _tet_pair()
    path = tmp_path / "r.vtu"
    meshio.write(path, meshio.Mesh(nodes, [("tetra", tets)], cell_data={field: [np.array([7, 3])]}))
    np.testing.assert_array_equal(read_mesh(path).regions, [7, 3])


def test_region_field_priority_and_missing(tmp_path):
    nodes, tets = _tet_pair()
    path = tmp_path / "r.vtu"
    cd = {
        "CellEntityIds": [np.array([5, 5])],
        "region": [np.array([1, 2])],
        "mat": [np.array([8, 9])],
    }
    meshio.write(path, meshio.Mesh(nodes, [("tetra", tets)], cell_data=cd))
    np.testing.assert_array_equal(read_mesh(path).regions, [1, 2])
    np.testing.assert_array_equal(read_mesh(path, region_field="mat").regions, [8, 9])
    with pytest.raises(MeshError, match=rf"{path}.*no cell-data field 'tissue'.*mat"):
        read_mesh(path, region_field="tissue")
    meshio.write(path, meshio.Mesh(nodes, [("tetra", tets)]))
    np.testing.assert_array_equal(read_mesh(path).regions, [0, 0])


def test_only_triangles_names_file(tmp_path):
    path = tmp_path / "surface.vtu"
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    meshio.write(path, meshio.Mesh(pts, [("triangle", np.array([[0, 1, 2]]))]))
    with pytest.raises(MeshError) as exc:
        read_mesh(path)
    msg = str(exc.value)
    assert str(path) in msg and "no tetrahedra" in msg and "triangle" in msg


def test_inverted_element_names_file_and_element(tmp_path):
    nodes, tets = _tet_pair()
    bad = tets.copy()
    bad[1] = bad[1, [0, 1, 3, 2]]
    path = tmp_path / "inv.vtk"
    meshio.write(path, meshio.Mesh(nodes, [("tetra", bad)]))
    with pytest.raises(MeshError, match=rf"{path}: 1 inverted elements .*: 1\b"):
        read_mesh(path)
    fixed = read_mesh(path, orient=True)
    assert np.all(fixed.volumes() > 0)
    np.testing.assert_array_equal(orient_tets(nodes, bad), tets)


def test_unreferenced_nodes_dropped(tmp_path):
    nodes, tets = _tet_pair()
    # Surface-only points interleaved: file nodes 0, 2, 4 are extra; tets use the others.
    extra = np.array([[5.0, 5, 5], [6, 6, 6], [7, 7, 7]])
    pts = np.vstack([extra[0], nodes[0], extra[1], nodes[1:], extra[2]])
    file_index = np.array([1, 3, 4, 5, 6])
    tri = np.array([[0, 2, 7]])
    flag = np.zeros(len(pts), dtype=np.uint8)
    flag[[0, 3, 6]] = 1  # file nodes 0 (dropped), 3 -> 1, 6 -> 4
    m = meshio.Mesh(
        pts,
        [("triangle", tri), ("tetra", file_index[tets])],
        point_data={"nodeset:marked": flag},
        cell_data={"region": [np.array([9]), np.array([1, 2])]},
    )
    path = tmp_path / "extra.vtu"
    meshio.write(path, m)
    back = read_mesh(path)
    assert back.n_nodes == 5
    np.testing.assert_array_equal(back.nodes, nodes)
    np.testing.assert_array_equal(back.tets, tets)
    np.testing.assert_array_equal(back.regions, [1, 2])
    np.testing.assert_array_equal(back.node_set("marked"), [1, 4])


def test_nan_coordinates_name_file(tmp_path):
    nodes, tets = _tet_pair()
    nodes[3, 2] = np.nan
    path = tmp_path / "nan.vtu"
    meshio.write(path, meshio.Mesh(nodes, [("tetra", tets)]))
    with pytest.raises(MeshError, match=rf"{path}: node coordinates are NaN.* 3"):
        read_mesh(path)


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.vtu"):
        read_mesh(tmp_path / "nothere.vtu")
    junk = tmp_path / "junk.vtu"
    junk.write_text("not a mesh")
    with pytest.raises(MeshError, match=rf"{junk}: cannot read"):
        read_mesh(junk)
    unknown = tmp_path / "mesh.unknownext"
    unknown.write_text("x")
    with pytest.raises(MeshError, match="unknownext"):
        read_mesh(unknown)


@pytest.mark.parametrize("ext", [".vtk", ".xdmf", ".vtu"])
def test_failed_write_leaves_nothing(tmp_path, phantom, ext):
    path = tmp_path / f"out{ext}"
    bad = {"z": np.ones(phantom.n_nodes, dtype=complex)}  # meshio cannot store complex here
    with pytest.raises(MeshError, match=rf"{path}: writing the mesh"):
        write_mesh(path, phantom, point_data=bad)
    assert _dir_listing(tmp_path) == []


def test_failed_write_keeps_existing_file(tmp_path, phantom, monkeypatch):
    path = tmp_path / "keep.vtu"
    write_mesh(path, phantom)
    before = path.read_bytes()

    def half_writer(filename, mesh, file_format=None, **kwargs):
        with open(filename, "wb") as fh:
            fh.write(b"<VTKFile partial")
        raise OSError("disk full")

    monkeypatch.setattr(mio.meshio, "write", half_writer)
    with pytest.raises(MeshError, match=rf"{path}.*disk full"):
        write_mesh(path, phantom.with_nodes(phantom.nodes * 2))
    assert path.read_bytes() == before
    assert _dir_listing(tmp_path) == ["keep.vtu"]


def test_write_argument_errors_name_file(tmp_path, phantom):
    path = tmp_path / "a.vtu"
    with pytest.raises(MeshError, match=rf"{path}.*'u' must have {phantom.n_nodes} rows"):
        write_mesh(path, phantom, point_data={"u": np.zeros(3)})
    with pytest.raises(MeshError, match=rf"{path}.*reserved"):
        write_mesh(path, phantom, cell_data={"region": np.zeros(phantom.n_elements)})
    with pytest.raises(MeshError, match="does not exist"):
        write_mesh(tmp_path / "no" / "a.vtu", phantom)
    with pytest.raises(MeshError, match="format"):
        write_mesh(tmp_path / "a.weird", phantom)
    assert _dir_listing(tmp_path) == []


def test_to_from_meshio_in_memory(phantom):
    m = mio.to_meshio(phantom)
    assert m.cell_data["region"][0].dtype == np.int32
    assert m.point_data["nodeset:front"].dtype == np.uint8
    back = mio.from_meshio(m)
    assert isinstance(back, TetMesh)
    np.testing.assert_array_equal(back.nodes, phantom.nodes)
    np.testing.assert_array_equal(back.regions, phantom.regions)
