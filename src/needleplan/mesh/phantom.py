"""The built-in default phantom: a tissue block with an ellipsoidal prostate, meshed with BCC tets.

The mesh is a body-centred-cubic (BCC) tetrahedralization of a box: nodes at the corners and
centres of ``nx * ny * nz`` cells; every interior cell face shared by two cells gives 4 tets
(the two cell centres and an edge of the face), every boundary face gives a face-centre node and
4 tets (cell centre, face centre and an edge of the face). The lattice has the mirror symmetries
of the box (no diagonal bias), so a needle on a symmetry plane stays on it. Optionally, nodes
near the ellipsoid are snapped radially onto it so that the material interface follows element
faces; a node moves only if every element touching it stays positive with a minimum dihedral
angle of at least :data:`MIN_SNAP_DIHEDRAL_DEG`.

Units: mm. Deterministic: the same arguments give bit-identical meshes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from needleplan.mesh.quality import min_dihedral_angle
from needleplan.mesh.tetmesh import TetMesh, signed_volumes

#: Default block size (x, y, z) in mm; the needle enters through the face y = size[1].
DEFAULT_SIZE_MM: tuple[float, float, float] = (90.0, 70.0, 60.0)
#: Default prostate centre in mm.
DEFAULT_CENTRE_MM: tuple[float, float, float] = (45.0, 25.0, 30.0)
#: Default prostate semi-axes in mm.
DEFAULT_SEMI_AXES_MM: tuple[float, float, float] = (25.0, 22.0, 20.0)
#: Default element (cell) size in mm: 7 x 5 x 5 cells, 653 nodes and 2480 tets.
DEFAULT_ELEMENT_SIZE_MM: float = 13.0
#: Nodes closer to the ellipsoid than this fraction of the smallest cell size are snapped onto it.
SNAP_FRACTION: float = 0.35
#: A snap is accepted only if every incident element keeps at least this minimum dihedral angle.
MIN_SNAP_DIHEDRAL_DEG: float = 12.0
#: Region labels and names.
SURROUNDING, PROSTATE = 0, 1
REGION_NAMES: dict[int, str] = {SURROUNDING: "surrounding", PROSTATE: "prostate"}

_MAX_NODES = 20_000_000  # refuse meshes whose arrays would not fit a workstation's memory


def _cells_per_axis(size: NDArray[np.float64], h: float | NDArray[np.float64]) -> NDArray[np.int64]:
    """Cells per axis (3,) or (k, 3): max(1, round(L / h))."""
    ratio = size / np.asarray(h, dtype=np.float64)[..., None]
    return np.maximum(1, np.rint(ratio)).astype(np.int64)


def _bcc_node_count(n: NDArray[np.int64]) -> NDArray[np.int64]:
    """Node count of BCC grids with cells n (..., 3): corners + centres + boundary-face centres."""
    nx, ny, nz = n[..., 0], n[..., 1], n[..., 2]
    return (nx + 1) * (ny + 1) * (nz + 1) + nx * ny * nz + 2 * (nx * ny + ny * nz + nx * nz)


def _check_size(size_mm: Sequence[float]) -> NDArray[np.float64]:
    size = np.asarray(size_mm, dtype=np.float64).reshape(-1)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise ValueError(f"size_mm must be three positive lengths in mm, got {size_mm!r}")
    return size


def element_size_for_nodes(target_nodes: int, size_mm: Sequence[float] = DEFAULT_SIZE_MM) -> float:
    """Return an element size (mm) giving :func:`box_with_ellipsoid` about ``target_nodes`` nodes.

    Parameters
    ----------
    target_nodes : int
        Wanted number of nodes (>= 15, the smallest BCC mesh of one cell).
    size_mm : sequence of 3 float
        Block size (x, y, z) in mm.

    Returns
    -------
    float
        An element size in mm whose node count is the closest to the target among a fine scan of
        sizes around the estimate ``(2 V / target)^(1/3)``. The count is exact before snapping,
        and snapping never adds or removes nodes. Because cells per axis are integers, the count
        moves in steps; for targets above a few hundred it is typically within 5 % of the target.
    """
    if target_nodes < 15:
        raise ValueError(f"target_nodes must be at least 15, got {target_nodes}")
    size = _check_size(size_mm)
    h0 = (2.0 * float(np.prod(size)) / target_nodes) ** (1.0 / 3.0)
    hs = h0 * np.geomspace(0.6, 1.6, 2001)
    counts = _bcc_node_count(_cells_per_axis(size, hs))
    err = np.abs(np.log(counts / float(target_nodes)))
    return float(hs[int(np.argmin(err))])


def graded_axis(
    length: float,
    h_coarse: float,
    band: tuple[float, float, float] | None = None,
    growth: float = 1.4,
) -> NDArray[np.float64]:
    """Cell boundaries (k + 1,) mm of [0, length]: uniform, or fine in a band and graded outside.

    Parameters
    ----------
    length : float
        Axis length, mm.
    h_coarse : float
        Cell size away from the band (``max(1, round(L / h))`` cells when there is no band), mm.
    band : (lo, hi, h_fine), optional
        Cells of size about ``h_fine`` in [lo, hi] (clipped to the axis); outside, sizes grow
        geometrically by ``growth`` per cell up to ``h_coarse``, rescaled to fill each side.
    """
    if band is None:
        return np.linspace(0.0, length, int(max(1, np.rint(length / h_coarse))) + 1)
    lo, hi, h_fine = (float(b) for b in band)
    lo, hi = max(0.0, lo), min(length, hi)
    if hi - lo < h_fine:
        return np.linspace(0.0, length, int(max(1, np.rint(length / min(h_fine, h_coarse)))) + 1)
    # an even number of band cells: the band's centre (the needle line) is a lattice plane at
    # every refinement, so refining does not move the needle between nodes and cell centres
    k_in = 2 * int(max(1, np.rint(0.5 * (hi - lo) / h_fine)))
    inner = np.linspace(lo, hi, k_in + 1)
    h_in = (hi - lo) / (inner.size - 1)

    def side(extent: float) -> NDArray[np.float64]:
        if extent <= 1e-9 * length:
            return np.zeros(0)
        sizes: list[float] = []
        h = h_in
        while sum(sizes) < extent:
            h = min(h * growth, max(h_coarse, h_in))
            sizes.append(h)
        if len(sizes) > 1 and sum(sizes) - extent > 0.5 * sizes[-1]:
            sizes.pop()
        widths = np.asarray(sizes) * extent / sum(sizes)
        return np.cumsum(widths)

    left = lo - side(lo)[::-1]
    right = hi + side(length - hi)
    axis = np.concatenate([left, inner, right])
    axis[0], axis[-1] = 0.0, length
    return np.unique(np.round(axis, 12))


def _bcc_box(
    size: NDArray[np.float64],
    n: NDArray[np.int64],
    axes: list[NDArray[np.float64]] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.int64], int]:
    """BCC tetrahedralization of the box [0, size] with n (3,) cells (or given cell boundaries).

    Returns nodes (N, 3) mm, positively oriented tets (M, 4) and the number of lattice nodes
    (corners and cell centres, which come first; boundary-face centres follow). With ``axes``
    (three increasing arrays of cell boundaries) the cells are boxes of varying size.
    """
    if axes is None:
        axes = [np.linspace(0.0, float(size[a]), int(n[a]) + 1) for a in range(3)]
    n = np.array([ax.size - 1 for ax in axes], dtype=np.int64)
    nx, ny, nz = (int(v) for v in n)
    centres_1d = [0.5 * (ax[1:] + ax[:-1]) for ax in axes]
    corners = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    centres = np.stack(np.meshgrid(*centres_1d, indexing="ij"), axis=-1).reshape(-1, 3)
    n_corner = corners.shape[0]
    n_lattice = n_corner + centres.shape[0]

    def corner_id(
        i: NDArray[np.int64], j: NDArray[np.int64], k: NDArray[np.int64]
    ) -> NDArray[np.int64]:
        return (i * (ny + 1) + j) * (nz + 1) + k

    def cell_id(
        i: NDArray[np.int64], j: NDArray[np.int64], k: NDArray[np.int64]
    ) -> NDArray[np.int64]:
        return n_corner + (i * ny + j) * nz + k

    eye = np.eye(3, dtype=np.int64)
    tet_blocks: list[NDArray[np.int64]] = []
    face_nodes: list[NDArray[np.float64]] = []
    next_id = n_lattice
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3
        # Lower corners of all faces normal to axis a: index along a in 0..n_a, others in 0..n-1.
        ranges = [np.arange(n[d]) for d in range(3)]
        ranges[a] = np.arange(n[a] + 1)
        lo = np.stack(np.meshgrid(*ranges, indexing="ij"), axis=0).reshape(3, -1)
        quad = np.stack(
            [
                corner_id(*(lo + off[:, None]))
                for off in (0 * eye[a], eye[b], eye[b] + eye[c], eye[c])
            ],
            axis=1,
        )  # (F, 4) corners of each face, in cyclic order
        edges = np.stack([quad, np.roll(quad, -1, axis=1)], axis=2)  # (F, 4 edges, 2)
        ia = lo[a]
        minus_ok = ia >= 1
        plus_ok = ia <= n[a] - 1
        minus = lo - eye[a][:, None]
        interior = minus_ok & plus_ok
        cm = cell_id(*minus[:, interior])
        cp = cell_id(*lo[:, interior])
        e = edges[interior]
        tet_blocks.append(
            np.concatenate(
                [
                    np.broadcast_to(cm[:, None, None], e.shape[:2] + (1,)),
                    np.broadcast_to(cp[:, None, None], e.shape[:2] + (1,)),
                    e,
                ],
                axis=2,
            ).reshape(-1, 4)
        )
        boundary = ~interior
        owner = np.where(plus_ok, cell_id(*np.clip(lo, 0, None)), 0)
        owner = np.where(minus_ok & ~plus_ok, cell_id(*np.clip(minus, 0, None)), owner)
        cb = owner[boundary]
        nb = int(boundary.sum())
        fid = np.arange(next_id, next_id + nb, dtype=np.int64)
        next_id += nb
        face_nodes.append(corners[quad[boundary]].mean(axis=1))
        e = edges[boundary]
        tet_blocks.append(
            np.concatenate(
                [
                    np.broadcast_to(cb[:, None, None], e.shape[:2] + (1,)),
                    np.broadcast_to(fid[:, None, None], e.shape[:2] + (1,)),
                    e,
                ],
                axis=2,
            ).reshape(-1, 4)
        )
    nodes = np.concatenate([corners, centres, *face_nodes], axis=0)
    tets = np.concatenate(tet_blocks, axis=0)
    neg = signed_volumes(nodes, tets) < 0.0
    tets[neg] = tets[neg][:, [0, 1, 3, 2]]
    return nodes, tets, n_lattice


def _estimate_cells(length: float, h: float, band: tuple[float, float, float] | None) -> int:
    """Cells along an axis without building it (an upper bound for graded axes)."""
    if band is None:
        return int(max(1, np.rint(length / h)))
    lo, hi, hf = band
    inner = max(0.0, min(length, hi) - max(0.0, lo))
    graded = np.ceil(np.log(max(h / hf, 1.0)) / np.log(1.4)) + np.ceil(length / h)
    return int(max(1.0, np.ceil(inner / hf)) + 2 * graded + 2)


def _ellipsoid_level(
    x: NDArray[np.float64], centre: NDArray[np.float64], semi: NDArray[np.float64]
) -> NDArray[np.float64]:
    """sum(((x - c) / a)^2) (p,): < 1 inside the ellipsoid."""
    return (((x - centre) / semi) ** 2).sum(axis=-1)


def _snap_to_ellipsoid(
    nodes: NDArray[np.float64],
    tets: NDArray[np.int64],
    movable: NDArray[np.bool_],
    centre: NDArray[np.float64],
    semi: NDArray[np.float64],
    max_move: float,
) -> NDArray[np.float64]:
    """Move movable nodes within ``max_move`` mm (radially) of the ellipsoid onto it, safely.

    Candidates are processed in three bands of increasing distance (closest first). In each band
    all candidates move at once; every element that falls below the quality bound reverts all of
    its nodes moved in this band, repeated until no element fails. The rule treats mirror-image
    nodes alike, so the mesh keeps the symmetries of the box and ellipsoid.
    """
    x = nodes.copy()
    rel = x - centre
    level = _ellipsoid_level(x, centre, semi)
    scale = 1.0 / np.sqrt(np.where(level > 0.0, level, 1.0))
    target = centre + rel * scale[:, None]
    dist = np.linalg.norm(target - x, axis=1)
    cand = movable & (level > 0.0) & (dist <= max_move)
    # Node -> element incidence (CSR) to find the elements touching moved nodes.
    flat = tets.ravel()
    order = np.argsort(flat, kind="stable")
    offsets = np.zeros(x.shape[0] + 1, dtype=np.int64)
    np.cumsum(np.bincount(flat, minlength=x.shape[0]), out=offsets[1:])
    elem_of = order // 4

    def incident(idx: NDArray[np.int64]) -> NDArray[np.int64]:
        starts, stops = offsets[idx], offsets[idx + 1]
        lens = stops - starts
        if lens.sum() == 0:
            return np.zeros(0, dtype=np.int64)
        pos = np.repeat(starts - np.cumsum(lens) + lens, lens) + np.arange(lens.sum())
        return np.unique(elem_of[pos])

    bands = np.array([max_move / 3.0, 2.0 * max_move / 3.0, max_move])
    done = np.zeros(x.shape[0], dtype=bool)
    for limit in bands:
        trial = np.flatnonzero(cand & ~done & (dist <= limit))
        if trial.size == 0:
            continue
        moving = np.zeros(x.shape[0], dtype=bool)
        moving[trial] = True
        for _ in range(50):
            idx = np.flatnonzero(moving)
            if idx.size == 0:
                break
            y = x.copy()
            y[idx] = target[idx]
            el = incident(idx)
            t = tets[el]
            ok = (signed_volumes(y, t) > 0.0) & (min_dihedral_angle(y, t) >= MIN_SNAP_DIHEDRAL_DEG)
            if ok.all():
                x = y
                done[idx] = True
                break
            moving[t[~ok].ravel()] = False
    return x


def box_with_ellipsoid(
    size_mm: Sequence[float] = DEFAULT_SIZE_MM,
    centre_mm: Sequence[float] = DEFAULT_CENTRE_MM,
    semi_axes_mm: Sequence[float] = DEFAULT_SEMI_AXES_MM,
    element_size_mm: float = DEFAULT_ELEMENT_SIZE_MM,
    snap_interface: bool = True,
    *,
    refinement: float = 1.0,
    band_centre_xz_mm: Sequence[float] | None = None,
    band_half_width_mm: float = 10.0,
    band_element_size_mm: float | None = None,
    axial_element_size_mm: float | None = None,
) -> TetMesh:
    """Mesh a tissue block [0, size] with an ellipsoidal prostate region, deterministically.

    Parameters
    ----------
    size_mm : sequence of 3 float
        Block size (x, y, z) in mm; default (90, 70, 60).
    centre_mm : sequence of 3 float
        Ellipsoid (prostate) centre in mm; default (45, 25, 30).
    semi_axes_mm : sequence of 3 float
        Ellipsoid semi-axes in mm; default (25, 22, 20), about 46 cm^3.
    element_size_mm : float
        Target cell size h in mm: ``n = max(1, round(L / h))`` cells per axis, of size L / n.
        The default 13 mm gives 7 x 5 x 5 cells (12.86 x 14 x 12 mm), **653 nodes and 2480
        tets** (the paper's mesh had 570 / 2801); with snapping its minimum dihedral angle is
        25.0 degrees and its minimum radius ratio 0.485 (40.6 degrees and 0.640 unsnapped), and
        the prostate (region 1) volume is within 1.3 % of the ellipsoid's 46 077 mm^3.
        2.03 mm gives 101 377 nodes and 553 904 tets in about 1 s (minimum dihedral 24.7
        degrees); see :func:`element_size_for_nodes`. BCC tets in cubic cells have dihedral
        angles of 60 and 90 degrees only.
    refinement : float
        Divides every element size (the coarse one, the band's and the axial one): 2 halves them.
    band_centre_xz_mm : (x, z), optional
        Centre of a band of fine elements along y (the needle direction): cells of
        ``band_element_size_mm`` for ``|x - x_c| <= band_half_width_mm`` and likewise in z,
        graded (growth 1.4 per cell) to ``element_size_mm`` outside. None: uniform mesh.
    band_half_width_mm : float
        Half width of the band in x and z, mm (not refined).
    band_element_size_mm : float, optional
        Cell size in the band, mm (default and at most: ``element_size_mm``).
    axial_element_size_mm : float, optional
        Cell size along y, mm (default and at most: ``element_size_mm``; uniform).
    snap_interface : bool
        Snap lattice nodes within :data:`SNAP_FRACTION` of the smallest cell size of the
        ellipsoid radially onto it, where every incident element keeps a positive volume and a
        minimum dihedral angle >= :data:`MIN_SNAP_DIHEDRAL_DEG` degrees. Boundary nodes of the
        block never move.

    Returns
    -------
    TetMesh
        Region 1 ("prostate") holds the elements whose centroid is inside the ellipsoid, region 0
        ("surrounding") the rest. Node sets (each the nodes on a face of the block):
        ``"front"`` (y = y_max, the insertion face), ``"back"`` (y = 0), ``"bottom"`` (z = 0),
        ``"top"`` (z = z_max), ``"left"`` (x = 0), ``"right"`` (x = x_max).

    Raises
    ------
    ValueError
        On non-positive sizes, semi-axes or element size, or a mesh of more than 20 million nodes.
    """
    size = _check_size(size_mm)
    centre = np.asarray(centre_mm, dtype=np.float64).reshape(-1)
    semi = np.asarray(semi_axes_mm, dtype=np.float64).reshape(-1)
    if centre.shape != (3,) or not np.all(np.isfinite(centre)):
        raise ValueError(f"centre_mm must be three coordinates in mm, got {centre_mm!r}")
    if semi.shape != (3,) or not np.all(np.isfinite(semi)) or np.any(semi <= 0):
        raise ValueError(f"semi_axes_mm must be three positive lengths in mm, got {semi_axes_mm!r}")
    h = float(element_size_mm)
    if not np.isfinite(h) or h <= 0:
        raise ValueError(
            f"element_size_mm must be a positive length in mm, got {element_size_mm!r}"
        )
    r = float(refinement)
    if not (np.isfinite(r) and r > 0):
        raise ValueError(f"refinement must be > 0, got {refinement!r}")
    for name, value in (
        ("band_element_size_mm", band_element_size_mm),
        ("axial_element_size_mm", axial_element_size_mm),
        ("band_half_width_mm", band_half_width_mm),
    ):
        if value is not None and not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive length in mm, got {value!r}")
    # the band and the axial size only ever refine: never coarser than element_size_mm
    h_band = min(band_element_size_mm or h, h) / r
    h_axial = min(axial_element_size_mm or h, h) / r
    h = h / r
    if band_centre_xz_mm is None:
        band_x = band_z = None
    else:
        xc, zc = (float(c) for c in band_centre_xz_mm)
        w = float(band_half_width_mm)
        band_x, band_z = (xc - w, xc + w, h_band), (zc - w, zc + w, h_band)
    est = _bcc_node_count(
        np.array(
            [
                _estimate_cells(size[0], h, band_x),
                max(1, round(size[1] / h_axial)),
                _estimate_cells(size[2], h, band_z),
            ]
        )
    )
    if int(est) > _MAX_NODES:
        raise ValueError(
            f"element_size_mm={h * r} with refinement={r} would give about {int(est)} nodes "
            f"(more than {_MAX_NODES}); use a larger element size"
        )
    axes = [
        graded_axis(float(size[0]), h, band_x),
        graded_axis(float(size[1]), h_axial),
        graded_axis(float(size[2]), h, band_z),
    ]
    n = np.array([ax.size - 1 for ax in axes], dtype=np.int64)
    nodes, tets, n_lattice = _bcc_box(size, n, axes)

    tol = 1e-9 * float(size.max())
    on_boundary = np.any((nodes <= tol) | (nodes >= size - tol), axis=1)
    if snap_interface:
        movable = ~on_boundary
        movable[n_lattice:] = False
        max_move = SNAP_FRACTION * float(min(np.diff(ax).min() for ax in axes))
        nodes = _snap_to_ellipsoid(nodes, tets, movable, centre, semi, max_move)

    centroids = nodes[tets].mean(axis=1)
    regions = np.where(_ellipsoid_level(centroids, centre, semi) < 1.0, PROSTATE, SURROUNDING)
    node_sets = {
        "left": np.flatnonzero(np.abs(nodes[:, 0]) <= tol),
        "right": np.flatnonzero(np.abs(nodes[:, 0] - size[0]) <= tol),
        "back": np.flatnonzero(np.abs(nodes[:, 1]) <= tol),
        "front": np.flatnonzero(np.abs(nodes[:, 1] - size[1]) <= tol),
        "bottom": np.flatnonzero(np.abs(nodes[:, 2]) <= tol),
        "top": np.flatnonzero(np.abs(nodes[:, 2] - size[2]) <= tol),
    }
    return TetMesh(nodes, tets, regions, node_sets, REGION_NAMES)
