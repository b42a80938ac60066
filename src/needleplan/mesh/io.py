"""Mesh file I/O: the only module of the package that talks to meshio.

Reading keeps the linear tetrahedra of a file and drops everything else (surface triangles,
lines, points, and nodes referenced by no tet). Writing is atomic: the file (and any side file,
such as the ``.h5`` of an XDMF file) is written into a temporary directory beside the target and
moved into place only once complete, so a failed write leaves no half-written file.

Conventions in files:

- region labels: cell data ``"region"`` (int32); on reading, the first present of ``"region"``,
  ``"gmsh:physical"``, ``"medit:ref"``, ``"CellEntityIds"`` (or a field named by the caller);
- node sets: point data ``"nodeset:<name>"`` (uint8, 1 for members); on reading also meshio
  ``point_sets`` (for example Abaqus NSETs);
- Gmsh ``.msh`` is always written as binary MSH 2.2, with ``gmsh:physical`` = ``gmsh:geometrical``
  = region + offset (tags must be positive) and region names as physical names. (meshio's ASCII
  Gmsh writer produces unreadable files with numpy 2, and its MSH 4.1 writer drops physical tags.)

Units: mm (coordinates are stored as they are).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import meshio
import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.errors import MeshError, MeshFileError
from needleplan.mesh.tetmesh import TetMesh, _format_indices, signed_volumes

#: Cell-data fields tried, in order, for region labels when none is named.
REGION_FIELDS: tuple[str, ...] = ("region", "gmsh:physical", "medit:ref", "CellEntityIds")
#: Prefix of the point-data fields that store node sets.
NODESET_PREFIX = "nodeset:"

_GMSH_FORMATS = {"gmsh", "gmsh22"}


def orient_tets(nodes: ArrayLike, tets: ArrayLike) -> NDArray[np.int64]:
    """Reorder tets to positive (right-handed) orientation.

    Parameters
    ----------
    nodes : array_like, shape (n, 3)
        Node coordinates, mm.
    tets : array_like of int, shape (m, 4)
        Node indices of each tet, either orientation.

    Returns
    -------
    numpy.ndarray of int64, shape (m, 4)
        A copy of ``tets`` with the last two nodes swapped in every element of negative signed
        volume; positive and zero-volume elements are unchanged.
    """
    nodes_a = np.asarray(nodes, dtype=np.float64)
    out = np.array(tets, dtype=np.int64, copy=True)
    neg = signed_volumes(nodes_a, out) < 0.0
    out[neg] = out[neg][:, [0, 1, 3, 2]]
    return out


# ---------------------------------------------------------------------------------- reading
def _integer_labels(values: NDArray[Any], what: str) -> NDArray[np.int64]:
    v = np.asarray(values)
    if v.ndim > 1:
        if v.shape[1:] != (1,) * (v.ndim - 1):
            raise MeshError(f"{what} must hold one label per cell, got shape {v.shape}")
        v = v.reshape(-1)
    if not np.issubdtype(v.dtype, np.integer):
        if not np.issubdtype(v.dtype, np.number) or not np.all(np.isfinite(v)):
            raise MeshError(f"{what} must hold integer labels")
        if not np.all(np.equal(np.mod(v, 1), 0)):
            raise MeshError(f"{what} must hold integer labels, found non-integer values")
    return v.astype(np.int64)


def from_meshio(
    m: meshio.Mesh,
    region_field: str | None = None,
    source: str = "<meshio.Mesh>",
    *,
    orient: bool = False,
) -> TetMesh:
    """Convert a :class:`meshio.Mesh` to a :class:`~needleplan.mesh.tetmesh.TetMesh`.

    Parameters
    ----------
    m : meshio.Mesh
        The mesh; only its ``"tetra"`` cell blocks are kept (in order).
    region_field : str, optional
        Cell-data field holding integer region labels. Default: the first present of
        :data:`REGION_FIELDS`, else all labels 0.
    source : str
        Name of the origin (file path) used in every error message.
    orient : bool
        Reorder negatively oriented tets (see :func:`orient_tets`) instead of rejecting them.

    Returns
    -------
    TetMesh
        Nodes referenced by no tet are dropped and the rest renumbered in their original order.
        Node sets come from point data ``"nodeset:<name>"`` and from ``m.point_sets``; region
        names from Gmsh physical names of dimension 3.

    Raises
    ------
    MeshError
        If there are no tetrahedra (the message lists the cell types found), coordinates are
        not 3-D or are NaN/infinite at referenced nodes, indices are out of range, a named
        region field is missing or not integer, or an element is inverted or degenerate; every
        message starts with ``source``.
    """
    points = np.asarray(m.points)
    blocks = [i for i, c in enumerate(m.cells) if c.type == "tetra"]
    if not blocks:
        found = sorted({c.type for c in m.cells})
        raise MeshError(
            f"{source}: no tetrahedra (cell type 'tetra') found; cell types found: "
            f"{', '.join(found) if found else 'none'}. needleplan needs linear 4-node tets."
        )
    if points.ndim != 2 or points.shape[1] != 3:
        raise MeshError(f"{source}: node coordinates must be 3-D, got shape {points.shape}")
    tets = np.concatenate([np.asarray(m.cells[i].data, dtype=np.int64) for i in blocks], axis=0)
    n_points = points.shape[0]
    bad = np.flatnonzero(np.any((tets < 0) | (tets >= n_points), axis=1))
    if bad.size:
        raise MeshError(
            f"{source}: tets reference node indices outside 0..{n_points - 1} in elements "
            f"{_format_indices(bad)}"
        )

    # Region labels.
    cell_data = m.cell_data or {}
    if region_field is not None:
        if region_field not in cell_data:
            raise MeshError(
                f"{source}: no cell-data field {region_field!r}; fields found: "
                f"{sorted(cell_data) or 'none'}"
            )
        chosen: str | None = region_field
    else:
        chosen = next((f for f in REGION_FIELDS if f in cell_data), None)
    regions: NDArray[np.int64] | None = None
    if chosen is not None:
        regions = _integer_labels(
            np.concatenate([np.asarray(cell_data[chosen][i]).reshape(-1) for i in blocks]),
            f"{source}: region field {chosen!r}",
        )

    # Region names from Gmsh physical names of volumes.
    region_names: dict[int, str] = {}
    for name, value in (m.field_data or {}).items():
        v = np.asarray(value).reshape(-1)
        if v.size != 2 or int(v[1]) != 3 or regions is None:
            continue
        tag = int(v[0])
        if chosen == "gmsh:physical":
            region_names[tag] = str(name)
        elif "gmsh:physical" in cell_data:
            phys = np.concatenate(
                [np.asarray(cell_data["gmsh:physical"][i]).reshape(-1) for i in blocks]
            )
            labels = np.unique(regions[phys == tag])
            if labels.size == 1:
                region_names[int(labels[0])] = str(name)

    # Drop unreferenced nodes, renumbering the rest in order.
    used = np.zeros(n_points, dtype=bool)
    used[tets.ravel()] = True
    bad = np.flatnonzero(used & ~np.all(np.isfinite(points), axis=1))
    if bad.size:
        raise MeshError(
            f"{source}: node coordinates are NaN or infinite at nodes {_format_indices(bad)} "
            f"(numbering of the file, from 0)"
        )
    new_index = np.cumsum(used) - 1
    nodes = points[used].astype(np.float64)
    tets = new_index[tets]

    node_sets: dict[str, NDArray[np.int64]] = {}
    for name, idx in (m.point_sets or {}).items():
        idx_a = np.asarray(idx, dtype=np.int64).reshape(-1)
        idx_a = idx_a[(idx_a >= 0) & (idx_a < n_points)]
        node_sets[str(name)] = new_index[idx_a[used[idx_a]]]
    for key, data in (m.point_data or {}).items():
        if not key.startswith(NODESET_PREFIX):
            continue
        flag = np.asarray(data).reshape(n_points, -1)[:, 0] != 0
        node_sets[key[len(NODESET_PREFIX) :]] = np.flatnonzero(flag[used])

    if orient:
        tets = orient_tets(nodes, tets)
    try:
        return TetMesh(nodes, tets, regions, node_sets, region_names)
    except MeshError as exc:
        raise MeshError(f"{source}: {exc}") from exc


def _formats_from_path(path: Path) -> list[str]:
    """Return meshio format names for a file name; Gmsh first for ``.msh`` (meshio: ANSYS)."""
    from meshio import _helpers

    try:
        formats = list(_helpers._filetypes_from_path(path))
    except meshio.ReadError as exc:
        raise MeshError(
            f"{path}: cannot tell the mesh format from the file name; use an extension meshio "
            f"knows (.vtu, .vtk, .msh, .xdmf, .mesh, .inp, ...) or give file_format"
        ) from exc
    if "gmsh" in formats:
        formats.remove("gmsh")
        formats.insert(0, "gmsh")
    return formats


def _meshio_read(path: Path, file_format: str | None) -> meshio.Mesh:
    """Call meshio's readers directly (``meshio.read`` calls ``sys.exit`` on some failures)."""
    from meshio import _helpers

    formats = [file_format] if file_format else _formats_from_path(path)
    problems = []
    for fmt in formats:
        reader = _helpers.reader_map.get(fmt)
        if reader is None:
            problems.append(f"unknown format {fmt!r}")
            continue
        try:
            return reader(str(path))
        except Exception as exc:  # any reader failure becomes a MeshError
            reason = str(exc).strip()
            if reason:
                problems.append(f"as {fmt}: {type(exc).__name__}: {reason}")
            else:
                problems.append(f"as {fmt}: not a valid {fmt} file ({type(exc).__name__})")
    raise MeshError(f"{path}: cannot read the mesh file ({'; '.join(problems)})")


def read_mesh(
    path: str | os.PathLike[str],
    region_field: str | None = None,
    *,
    file_format: str | None = None,
    orient: bool = False,
) -> TetMesh:
    """Read a tetrahedral mesh from any format meshio reads (VTU, VTK, Gmsh, XDMF, Medit, ...).

    Parameters
    ----------
    path : str or path-like
        The mesh file; coordinates are taken as mm.
    region_field : str, optional
        Cell-data field with the region labels (see :func:`from_meshio` for the default).
    file_format : str, optional
        meshio format name, when the extension does not tell it.
    orient : bool
        Reorder negatively oriented tets instead of rejecting them.

    Returns
    -------
    TetMesh
        See :func:`from_meshio`.

    Raises
    ------
    MeshFileError
        If the file does not exist or is not a regular file (a FileNotFoundError and MeshError).
    MeshError
        If the file cannot be read or does not hold a valid tet mesh; the message names the file.
    """
    p = Path(path)
    if p.is_dir():
        raise MeshFileError(f"{p}: is a folder, not a mesh file")
    if not p.exists():
        raise MeshFileError(f"mesh file not found: {p}")
    if not p.is_file():
        raise MeshFileError(f"{p}: is not a regular file (a FIFO, socket or device)")
    return from_meshio(_meshio_read(p, file_format), region_field, str(p), orient=orient)


# ---------------------------------------------------------------------------------- writing
def _deduce_format(path: Path, file_format: str | None) -> str:
    return file_format if file_format else _formats_from_path(path)[0]


def _check_data(
    data: Mapping[str, ArrayLike] | None, size: int, what: str, reserved: tuple[str, ...]
) -> dict[str, NDArray[Any]]:
    out: dict[str, NDArray[Any]] = {}
    for name, value in (data or {}).items():
        if name in reserved or name.startswith(NODESET_PREFIX):
            raise MeshError(f"{what} field name {name!r} is reserved for the mesh itself")
        arr = np.asarray(value)
        if arr.ndim == 0 or arr.shape[0] != size:
            raise MeshError(
                f"{what} field {name!r} must have {size} rows (one per "
                f"{'node' if what == 'point-data' else 'element'}), got shape {arr.shape}"
            )
        out[str(name)] = arr
    return out


def to_meshio(
    mesh: TetMesh,
    point_data: Mapping[str, ArrayLike] | None = None,
    cell_data: Mapping[str, ArrayLike] | None = None,
    *,
    file_format: str | None = None,
) -> meshio.Mesh:
    """Convert a :class:`~needleplan.mesh.tetmesh.TetMesh` to a :class:`meshio.Mesh`.

    Parameters
    ----------
    mesh : TetMesh
        The mesh (nodes in mm).
    point_data : mapping of str to array_like, optional
        Extra node fields, each of shape (n,) or (n, k).
    cell_data : mapping of str to array_like, optional
        Extra element fields, each of shape (m,) or (m, k).
    file_format : str, optional
        meshio format name; ``"gmsh"``/``"gmsh22"`` add ``gmsh:physical``,
        ``gmsh:geometrical`` and physical names, ``"medit"`` adds ``medit:ref``.

    Returns
    -------
    meshio.Mesh
        One ``"tetra"`` block, cell data ``"region"`` (int32), point data
        ``"nodeset:<name>"`` (uint8 0/1) for every node set, plus the extra fields.

    Raises
    ------
    MeshError
        If an extra field has the wrong number of rows or a reserved name.
    """
    pd = _check_data(point_data, mesh.n_nodes, "point-data", ())
    cd = _check_data(cell_data, mesh.n_elements, "cell-data", REGION_FIELDS + ("gmsh:geometrical",))
    for name, idx in mesh.node_sets.items():
        flag = np.zeros(mesh.n_nodes, dtype=np.uint8)
        flag[idx] = 1
        pd[NODESET_PREFIX + name] = flag
    regions = mesh.regions.astype(np.int32)
    cells: dict[str, list[NDArray[Any]]] = {"region": [regions]}
    cells.update({k: [v] for k, v in cd.items()})
    field_data: dict[str, NDArray[Any]] = {}
    if file_format in _GMSH_FORMATS:
        offset = 1 - int(regions.min()) if regions.min() < 1 else 0
        tags = (regions + offset).astype(np.int32)
        cells["gmsh:physical"] = [tags]
        cells["gmsh:geometrical"] = [tags]
        for label, name in mesh.region_names.items():
            field_data[str(name)] = np.array([int(label) + offset, 3], dtype=np.int32)
    elif file_format == "medit":
        cells["medit:ref"] = [regions]
    return meshio.Mesh(
        np.asarray(mesh.nodes, dtype=np.float64),
        [("tetra", np.asarray(mesh.tets, dtype=np.int64))],
        point_data=pd,
        cell_data=cells,
        field_data=field_data,
    )


def write_mesh(
    path: str | os.PathLike[str],
    mesh: TetMesh,
    point_data: Mapping[str, ArrayLike] | None = None,
    cell_data: Mapping[str, ArrayLike] | None = None,
    file_format: str | None = None,
) -> Path:
    """Write a mesh (and optional fields) atomically in any format meshio writes.

    Parameters
    ----------
    path : str or path-like
        Target file; the format comes from the extension (``.vtu``, ``.vtk``, ``.msh``,
        ``.xdmf``, ...) unless ``file_format`` is given. Its directory must exist.
    mesh : TetMesh
        The mesh (nodes in mm).
    point_data : mapping of str to array_like, optional
        Extra node fields (n,) or (n, k).
    cell_data : mapping of str to array_like, optional
        Extra element fields (m,) or (m, k).
    file_format : str, optional
        meshio format name. Gmsh is always written as binary MSH 2.2.

    Returns
    -------
    pathlib.Path
        The path written. For XDMF the heavy data goes to ``<stem>.h5`` in the same directory.

    Raises
    ------
    MeshError
        If the directory does not exist, the format is unknown, a field is invalid, or the
        writer fails; the message names the file, and no partial file is left behind (an
        existing file of that name is kept unchanged).

    Notes
    -----
    The file is written into a hidden directory ``.<name>.*.tmp`` beside the target, then moved
    into place with :func:`os.replace` (side files such as the XDMF ``.h5`` first, the main file
    last). Only a killed process can leave that directory behind.
    """
    target = Path(path)
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise MeshError(f"{target}: cannot write the mesh, directory {parent} does not exist")
    fmt = _deduce_format(target, file_format)
    kwargs: dict[str, Any] = {}
    if fmt in _GMSH_FORMATS:
        fmt, kwargs = "gmsh22", {"binary": True}
    try:
        m = to_meshio(mesh, point_data, cell_data, file_format=fmt)
    except MeshError as exc:
        raise MeshError(f"{target}: {exc}") from exc
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=parent))
    try:
        tmp_target = tmpdir / target.name
        try:
            meshio.write(tmp_target, m, file_format=fmt, **kwargs)
        except Exception as exc:
            raise MeshError(
                f"{target}: writing the mesh as {fmt} failed: {type(exc).__name__}: {exc}"
            ) from exc
        if not tmp_target.is_file():
            raise MeshError(f"{target}: the {fmt} writer produced no file")
        # Side files first (for example the .h5 of an XDMF file), the main file last.
        for side in sorted(tmpdir.iterdir()):
            if side != tmp_target:
                os.replace(side, parent / side.name)
        os.replace(tmp_target, target)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    return target
