"""The linear tetrahedral mesh type: nodes, tets, region labels and named node sets.

Units: mm. This module is the ground floor of the package and imports nothing else from it
but the error types.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.errors import MeshError, as_index_array

#: Faces of a tet (a, b, c, d), each ordered so that its normal points out of a positive tet.
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)

#: The six edges of a tet as local node pairs.
TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)


def signed_volumes(nodes: NDArray[np.float64], tets: NDArray[np.int64]) -> NDArray[np.float64]:
    """Signed volumes (m,) mm^3 of tets (m, 4) over nodes (n, 3); positive for right-handed tets."""
    x = nodes[tets]
    d = x[:, 1:, :] - x[:, :1, :]
    return np.einsum("ij,ij->i", d[:, 0], np.cross(d[:, 1], d[:, 2])) / 6.0


def _format_indices(idx: NDArray[np.int64], limit: int = 8) -> str:
    shown = ", ".join(str(int(i)) for i in idx[:limit])
    more = f" and {idx.size - limit} more" if idx.size > limit else ""
    return f"{shown}{more}"


def face_keys(sorted_faces: NDArray[np.int64], n_nodes: int) -> NDArray[np.int64]:
    """One int64 (f,) per triangle (f, 3) of ascending node indices: equal keys, equal faces.

    ``(a n + b) n + c`` while ``n^3 < 2^63`` (n <= 2 000 000 nodes: a 1-d sort instead of a
    row sort), else the faces' ranks among the distinct faces.
    """
    s = np.asarray(sorted_faces, dtype=np.int64)
    n = max(int(n_nodes), 1)
    if n <= 2_000_000:
        return (s[:, 0] * n + s[:, 1]) * n + s[:, 2]
    return np.unique(s, axis=0, return_inverse=True)[1].reshape(-1)


@dataclass(frozen=True, eq=False)
class TetMesh:
    """A mesh of linear (4-node) tetrahedra.

    Parameters
    ----------
    nodes : array_like, shape (n, 3)
        Node coordinates in mm.
    tets : array_like of int, shape (m, 4)
        Node indices of each tet, positively oriented (right-handed, positive volume).
    regions : array_like of int, shape (m,), optional
        Region label of each element (default: all 0).
    node_sets : mapping of str to array of int, optional
        Named node sets (for example ``"front"``, ``"bottom"``), each an array of node indices.
    region_names : mapping of int to str, optional
        Human-readable names of region labels (for example ``{1: "prostate"}``).

    Raises
    ------
    MeshError
        On a wrong array shape, NaN or infinite coordinates, out-of-range or repeated indices,
        unreferenced nodes, or inverted or degenerate elements; the message names the elements
        or nodes concerned.
    """

    nodes: NDArray[np.float64]
    tets: NDArray[np.int64]
    regions: NDArray[np.int64] = field(default=None)  # type: ignore[assignment]
    node_sets: Mapping[str, NDArray[np.int64]] = field(default_factory=dict)
    region_names: Mapping[int, str] = field(default_factory=dict)

    def __init__(
        self,
        nodes: ArrayLike,
        tets: ArrayLike,
        regions: ArrayLike | None = None,
        node_sets: Mapping[str, ArrayLike] | None = None,
        region_names: Mapping[int, str] | None = None,
        *,
        degenerate_tol: float = 1e-10,
    ) -> None:
        nodes_a = np.array(nodes, dtype=np.float64, copy=True)
        tets_in = np.asarray(tets)
        if nodes_a.ndim != 2 or nodes_a.shape[1] != 3:
            raise MeshError(f"nodes must have shape (n, 3), got {nodes_a.shape}")
        if tets_in.ndim != 2 or tets_in.shape[1] != 4:
            raise MeshError(
                f"tets must have shape (m, 4) (linear tetrahedra only), got {tets_in.shape}"
            )
        if tets_in.shape[0] == 0:
            raise MeshError("the mesh has no tetrahedra")
        if not np.issubdtype(tets_in.dtype, np.integer):
            if not np.all(np.equal(np.mod(tets_in, 1), 0)):
                raise MeshError("tets must hold integer node indices")
        tets_a = np.array(tets_in, dtype=np.int64, copy=True)
        n = nodes_a.shape[0]
        bad = np.flatnonzero(~np.all(np.isfinite(nodes_a), axis=1))
        if bad.size:
            raise MeshError(f"node coordinates are NaN or infinite at nodes {_format_indices(bad)}")
        bad = np.flatnonzero(np.any((tets_a < 0) | (tets_a >= n), axis=1))
        if bad.size:
            raise MeshError(
                f"tets reference node indices outside 0..{n - 1} in elements {_format_indices(bad)}"
            )
        s = np.sort(tets_a, axis=1)
        bad = np.flatnonzero(np.any(s[:, 1:] == s[:, :-1], axis=1))
        if bad.size:
            raise MeshError(f"tets repeat a node in elements {_format_indices(bad)}")
        used = np.zeros(n, dtype=bool)
        used[tets_a.ravel()] = True
        bad = np.flatnonzero(~used)
        if bad.size:
            raise MeshError(
                f"{bad.size} nodes are not referenced by any tet: {_format_indices(bad)}"
            )
        vol = signed_volumes(nodes_a, tets_a)
        scale = float(np.ptp(nodes_a, axis=0).max()) or 1.0
        # Degenerate: volume tiny compared with the cube of the element's longest edge.
        edges = nodes_a[tets_a[:, TET_EDGES[:, 1]]] - nodes_a[tets_a[:, TET_EDGES[:, 0]]]
        hmax = np.sqrt((edges**2).sum(axis=2)).max(axis=1)
        degenerate = np.abs(vol) <= degenerate_tol * np.maximum(hmax, 1e-300 * scale) ** 3
        bad = np.flatnonzero(degenerate)
        if bad.size:
            raise MeshError(f"{bad.size} degenerate (zero-volume) elements: {_format_indices(bad)}")
        bad = np.flatnonzero(vol < 0)
        if bad.size:
            raise MeshError(
                f"{bad.size} inverted elements (negative volume; node order must be "
                f"right-handed): {_format_indices(bad)}. If the whole mesh uses the opposite "
                f"convention, read it with orient = true (needleplan.mesh.io.orient_tets)."
            )
        if regions is None:
            regions_a = np.zeros(tets_a.shape[0], dtype=np.int64)
        else:
            regions_a = as_index_array(regions, "region labels").reshape(-1).copy()
            if regions_a.shape[0] != tets_a.shape[0]:
                raise MeshError(
                    f"regions must have one label per element ({tets_a.shape[0]}), "
                    f"got {regions_a.shape[0]}"
                )
        sets: dict[str, NDArray[np.int64]] = {}
        for name, idx in (node_sets or {}).items():
            ia = np.unique(as_index_array(idx, f"node set {name!r}").reshape(-1))
            if ia.size and (ia[0] < 0 or ia[-1] >= n):
                raise MeshError(f"node set {name!r} references nodes outside 0..{n - 1}")
            ia.setflags(write=False)
            sets[str(name)] = ia
        for arr in (nodes_a, tets_a, regions_a):
            arr.setflags(write=False)
        object.__setattr__(self, "nodes", nodes_a)
        object.__setattr__(self, "tets", tets_a)
        object.__setattr__(self, "regions", regions_a)
        object.__setattr__(self, "node_sets", sets)
        object.__setattr__(self, "region_names", dict(region_names or {}))

    def __setstate__(self, state: dict) -> None:
        """Unpickle (for example on a worker process) with the arrays read-only again."""
        for key, value in state.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            elif key == "node_sets":
                for arr in value.values():
                    arr.setflags(write=False)
            object.__setattr__(self, key, value)

    # ------------------------------------------------------------------ sizes
    @property
    def n_nodes(self) -> int:
        """Number of nodes n."""
        return int(self.nodes.shape[0])

    @property
    def n_elements(self) -> int:
        """Number of tetrahedra m."""
        return int(self.tets.shape[0])

    def __repr__(self) -> str:
        return (
            f"TetMesh(n_nodes={self.n_nodes}, n_elements={self.n_elements}, "
            f"regions={sorted(set(self.regions.tolist()))}, node_sets={sorted(self.node_sets)})"
        )

    # ------------------------------------------------------------------ geometry
    def volumes(self) -> NDArray[np.float64]:
        """Element volumes (m,) in mm^3."""
        return signed_volumes(self.nodes, self.tets)

    def centroids(self) -> NDArray[np.float64]:
        """Element centroids (m, 3) in mm."""
        return self.nodes[self.tets].mean(axis=1)

    def bounding_box(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Lower and upper corners (3,), (3,) of the axis-aligned bounding box, mm."""
        return self.nodes.min(axis=0), self.nodes.max(axis=0)

    def boundary_faces(self) -> NDArray[np.int64]:
        """Triangles (k, 3) on the boundary, oriented with outward normals."""
        faces = self.tets[:, TET_FACES].reshape(-1, 3)
        key = face_keys(np.sort(faces, axis=1), self.n_nodes)
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        return faces[counts[inverse.reshape(-1)] == 1]

    def boundary_nodes(self) -> NDArray[np.int64]:
        """Sorted indices of nodes on the boundary surface."""
        return np.unique(self.boundary_faces())

    def element_neighbours_of_nodes(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Node-to-element incidence (CSR): ``elements[offsets[i]:offsets[i+1]]`` touch node i."""
        flat = self.tets.ravel()
        order = np.argsort(flat, kind="stable")
        elements = order // 4
        offsets = np.zeros(self.n_nodes + 1, dtype=np.int64)
        np.cumsum(np.bincount(flat, minlength=self.n_nodes), out=offsets[1:])
        return offsets, elements

    def edge_lengths(self) -> NDArray[np.float64]:
        """Lengths (m, 6) mm of the six edges of every element."""
        e = self.nodes[self.tets[:, TET_EDGES[:, 1]]] - self.nodes[self.tets[:, TET_EDGES[:, 0]]]
        return np.sqrt((e**2).sum(axis=2))

    def node_set(self, name: str) -> NDArray[np.int64]:
        """Indices of the named node set; raises KeyError listing the known names."""
        try:
            return self.node_sets[name]
        except KeyError:
            raise KeyError(
                f"no node set named {name!r}; this mesh has {sorted(self.node_sets)}"
            ) from None

    def nodes_on_plane(self, axis: int, value: float, tol: float = 1e-6) -> NDArray[np.int64]:
        """Nodes whose coordinate ``axis`` (0=x, 1=y, 2=z) is within ``tol`` mm of ``value``."""
        return np.flatnonzero(np.abs(self.nodes[:, axis] - value) <= tol)

    # ------------------------------------------------------------------ derived meshes
    def with_nodes(self, nodes: ArrayLike) -> TetMesh:
        """The same connectivity, labels and node sets over new node coordinates (n, 3) mm."""
        return TetMesh(nodes, self.tets, self.regions, self.node_sets, self.region_names)

    def with_node_sets(self, node_sets: Mapping[str, ArrayLike]) -> TetMesh:
        """A copy with extra or replaced node sets."""
        merged = {**self.node_sets, **node_sets}
        return TetMesh(self.nodes, self.tets, self.regions, merged, self.region_names)
