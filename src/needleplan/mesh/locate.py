"""Point location in a tet mesh: which element holds a point, and its barycentric coordinates.

Units: coordinates in mm; barycentric coordinates are dimensionless and sum to 1.
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from needleplan._lazy import numba_kernel
from needleplan.errors import InputError, PointOutsideMeshError
from needleplan.mesh.tetmesh import _format_indices, face_keys
from needleplan.mesh.walk import barycentric_from_inverse as _barycentric_from_inverse
from needleplan.mesh.walk import walk_to_points

__all__ = [
    "PointLocator",
    "PointOutsideMeshError",
    "barycentric_coordinates",
    "interpolate",
    "shared_locator",
]


def _as_points(points: ArrayLike) -> NDArray[np.float64]:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1 and p.shape[0] == 3:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must have shape (p, 3), got {p.shape}")
    return p


def _edge_matrices(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Edge matrices (m, 3, 3), columns x1 - x0, x2 - x0, x3 - x0, of element corners (m, 4, 3)."""
    return np.transpose(x[:, 1:, :] - x[:, :1, :], (0, 2, 1))


def _inverse_edge_matrices(
    nodes: NDArray[np.float64], tets: NDArray[np.int64]
) -> NDArray[np.float64]:
    """Inverses (m, 3, 3) of the edge matrices [x1 - x0, x2 - x0, x3 - x0] (as columns)."""
    d = _edge_matrices(nodes[tets])
    try:
        return np.linalg.inv(d)
    except np.linalg.LinAlgError as exc:
        raise InputError("a tet is degenerate (singular edge matrix)") from exc


def face_neighbours(tets: NDArray[np.int64]) -> NDArray[np.int64]:
    """Neighbours (m, 4) of each tet across the face opposite each of its vertices (-1: none).

    Entry ``[e, i]`` is the other element holding the face of ``e`` without its vertex ``i``
    (the face on which barycentric coordinate ``i`` vanishes), or -1 on the boundary.
    """
    t = np.asarray(tets, dtype=np.int64)
    m = t.shape[0]
    opposite = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])
    faces = np.sort(t[:, opposite], axis=2).reshape(-1, 3)  # (4m, 3), face 4 e + i
    keys = face_keys(faces, int(t.max()) + 1 if t.size else 1)
    order = np.argsort(keys, kind="stable")
    pair = np.flatnonzero(keys[order][1:] == keys[order][:-1])  # order[k] ~ order[k + 1]
    out = np.full(4 * m, -1, dtype=np.int64)
    a, b = order[pair], order[pair + 1]
    out[a], out[b] = b // 4, a // 4
    return out.reshape(m, 4)


_SHARED: weakref.WeakKeyDictionary[Any, PointLocator] = weakref.WeakKeyDictionary()


def shared_locator(mesh: Any) -> PointLocator:
    """The (eager) :class:`PointLocator` of a :class:`~needleplan.mesh.TetMesh`, built once.

    Every simulation on a mesh locates its targets, its needle's path and its stations in the
    reference mesh; a mesh's nodes and tets are read-only copies, so one locator serves them
    all (its lazily built parts, such as the face neighbours, are computed once too). It is
    kept beside the mesh object (the locator refers to the mesh's arrays, not to the mesh, so
    both go together). Its nodes cannot move (:meth:`PointLocator.move_nodes` raises).
    """
    loc = _SHARED.get(mesh)
    if loc is None:
        loc = PointLocator(mesh.nodes, mesh.tets)
        loc._shared = True
        _SHARED[mesh] = loc
    return loc


def barycentric_coordinates(
    nodes: ArrayLike, tets: ArrayLike, elements: ArrayLike, points: ArrayLike
) -> NDArray[np.float64]:
    """Compute barycentric coordinates of points with respect to given elements.

    Parameters
    ----------
    nodes : array_like, shape (n, 3)
        Node coordinates, mm.
    tets : array_like of int, shape (m, 4)
        Element connectivity.
    elements : array_like of int, shape (p,)
        Element of each point (all in 0..m-1).
    points : array_like, shape (p, 3)
        Point coordinates, mm.

    Returns
    -------
    numpy.ndarray, shape (p, 4)
        ``bary`` with ``points[i] = sum_j bary[i, j] * nodes[tets[elements[i], j]]`` and rows
        summing to 1; all entries are >= 0 exactly when the point is in the element.

    Raises
    ------
    ValueError
        If an element index is out of range (for example -1 from an unlocated point), or an
        element is degenerate.
    """
    nodes_a = np.asarray(nodes, dtype=np.float64)
    tets_a = np.asarray(tets, dtype=np.int64)
    el = np.asarray(elements, dtype=np.int64).reshape(-1)
    p = _as_points(points)
    if el.shape[0] != p.shape[0]:
        raise InputError(f"got {el.shape[0]} elements for {p.shape[0]} points")
    bad = np.flatnonzero((el < 0) | (el >= tets_a.shape[0]))
    if bad.size:
        raise InputError(
            f"element indices outside 0..{tets_a.shape[0] - 1} for points {_format_indices(bad)}"
        )
    t = tets_a[el]
    inv = _inverse_edge_matrices(nodes_a, t)
    return _barycentric_from_inverse(inv, nodes_a[t[:, 0]], p)


def interpolate(
    values: ArrayLike, tets: ArrayLike, elements: ArrayLike, bary: ArrayLike
) -> NDArray[np.float64]:
    """Interpolate nodal values linearly at located points.

    Parameters
    ----------
    values : array_like, shape (n,) or (n, k)
        Values at the nodes (for example displacements, mm).
    tets : array_like of int, shape (m, 4)
        Element connectivity.
    elements : array_like of int, shape (p,)
        Element of each point; -1 (point outside the mesh) gives NaN.
    bary : array_like, shape (p, 4)
        Barycentric coordinates of each point in its element.

    Returns
    -------
    numpy.ndarray, shape (p,) or (p, k)
        ``sum_j bary[i, j] * values[tets[elements[i], j]]``, matching the trailing shape of
        ``values``; NaN rows for elements -1.
    """
    v = np.asarray(values, dtype=np.float64)
    tets_a = np.asarray(tets, dtype=np.int64)
    el = np.asarray(elements, dtype=np.int64).reshape(-1)
    b = np.asarray(bary, dtype=np.float64).reshape(-1, 4)
    if b.shape[0] != el.shape[0]:
        raise InputError(f"got {b.shape[0]} barycentric rows for {el.shape[0]} elements")
    inside = el >= 0
    if np.any(el >= tets_a.shape[0]):
        raise InputError(f"element indices must be below {tets_a.shape[0]} (or -1)")
    flat = v.reshape(v.shape[0], -1)
    out = np.full((el.shape[0], flat.shape[1]), np.nan)
    t = tets_a[el[inside]]
    out[inside] = np.einsum("pj,pjk->pk", b[inside], flat[t])
    return out.reshape((el.shape[0],) + v.shape[1:])


class PointLocator:
    """Locate points in a tet mesh with a k-d tree of element centroids.

    Parameters
    ----------
    mesh : TetMesh-like or array_like
        An object with ``nodes`` (n, 3) mm and ``tets`` (m, 4) attributes, or the nodes array
        itself when ``tets`` is given.
    tets : array_like of int, shape (m, 4), optional
        Connectivity, when ``mesh`` is a nodes array.
    k : int
        Number of nearest centroids tried first (doubled for unresolved points, as far as a
        point can still be inside an element not yet tried).
    lazy : bool
        Invert an element's edge matrix only when a query first tries it, instead of all at
        construction (which also refuses degenerate tets up front), and build the k-d tree
        only for a query of more than :attr:`brute_force_points` points (fewer are compared
        with every centroid). For locators built anew on every deformed configuration and
        asked about a few points: the same answers, without the cost of inverting every
        element and building the tree.

    Notes
    -----
    A point can only lie in an element whose centroid is within the element's largest
    centroid-to-vertex distance; the search widens only while the k-th nearest centroid is
    closer than the largest such distance in the mesh, so a point outside is settled quickly.
    Memory: one 3 x 3 inverse per element (72 bytes) plus the tree.
    """

    #: a lazy locator compares queries of at most this many points with every centroid
    brute_force_points = 16

    def __init__(
        self, mesh: Any, tets: ArrayLike | None = None, *, k: int = 8, lazy: bool = False
    ) -> None:
        if tets is None:
            nodes_a = np.asarray(mesh.nodes, dtype=np.float64)
            tets_a = np.asarray(mesh.tets, dtype=np.int64)
        else:
            nodes_a = np.asarray(mesh, dtype=np.float64)
            tets_a = np.asarray(tets, dtype=np.int64)
        if nodes_a.ndim != 2 or nodes_a.shape[1] != 3:
            raise InputError(f"nodes must have shape (n, 3), got {nodes_a.shape}")
        if tets_a.ndim != 2 or tets_a.shape[1] != 4 or tets_a.shape[0] == 0:
            raise InputError(f"tets must have shape (m, 4) with m > 0, got {tets_a.shape}")
        self.nodes = nodes_a
        self._owns_nodes = False  # nodes_a may be the caller's array: copied before a move
        self.tets = tets_a
        self.k = max(1, int(k))
        x = nodes_a[tets_a]
        self._centroids = x.mean(axis=1)
        self._reach_value: float | None = None
        m = tets_a.shape[0]
        if lazy:
            self._inv = np.zeros((m, 3, 3))
            self._have = np.zeros(m, dtype=bool)
        else:
            self._inv = _inverse_edge_matrices(nodes_a, tets_a)
            self._have = np.ones(m, dtype=bool)
        self._origin = x[:, 0, :]
        self._neighbours_value: NDArray[np.int64] | None = None
        self._all_inverses = not lazy  # every element's inverse computed
        self._tree_value: cKDTree | None = None if lazy else cKDTree(self._centroids)
        self._shared = False  # one of shared_locator's: its nodes never move

    def move_nodes(self, nodes: ArrayLike, positions: ArrayLike) -> None:
        """Move ``nodes`` (k,) to ``positions`` (k, 3) mm, updating only what they touch.

        The elements around the nodes get their centroids and inverses again, the reach and
        the centroid tree are rebuilt: the locator is then the one built afresh for the moved
        mesh, value for value, for the cost of the few elements (the paper's mesh adaptation
        moves one node per relocation; a fresh locator inverts every element). The nodes
        array is the locator's own copy (the caller's is not written).
        """
        if self._shared:
            raise RuntimeError(
                "a shared locator (shared_locator) serves every simulation on its mesh: its "
                "nodes cannot move; build a PointLocator of a copy of the nodes instead"
            )
        idx = np.asarray(nodes, dtype=np.int64).reshape(-1)
        pos = np.asarray(positions, dtype=np.float64).reshape(idx.size, 3)
        if not self._owns_nodes:
            self.nodes = self.nodes.copy()
            self._owns_nodes = True
        self.nodes[idx] = pos
        touched = np.flatnonzero(np.isin(self.tets, idx).any(axis=1))
        x = self.nodes[self.tets[touched]]
        self._centroids[touched] = x.mean(axis=1)
        self._origin[touched] = x[:, 0, :]
        if self._all_inverses:
            self._inv[touched] = _inverse_edge_matrices(self.nodes, self.tets[touched])
        else:
            self._have[touched] = False
        self._reach_value = None
        if self._tree_value is not None:
            self._tree_value = cKDTree(self._centroids)

    @property
    def _reach(self) -> float:
        """The largest centroid-to-vertex distance of any element, mm (computed once)."""
        if self._reach_value is None:
            x = self.nodes[self.tets]
            r2 = ((x - self._centroids[:, None, :]) ** 2).sum(axis=2)
            self._reach_value = float(np.sqrt(r2.max()))
        return self._reach_value

    @property
    def _neighbours(self) -> NDArray[np.int64]:
        """Face neighbours (m, 4) (:func:`face_neighbours`, computed once)."""
        if self._neighbours_value is None:
            self._neighbours_value = face_neighbours(self.tets)
        return self._neighbours_value

    @property
    def _tree(self) -> cKDTree:
        if self._tree_value is None:
            self._tree_value = cKDTree(self._centroids)
        return self._tree_value

    def _nearest(
        self, points: NDArray[np.float64], k: int
    ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """Distances (t, k) mm and indices (t, k) of the k nearest centroids, nearest first."""
        if self._tree_value is None and points.shape[0] <= self.brute_force_points:
            d2 = ((self._centroids[None, :, :] - points[:, None, :]) ** 2).sum(axis=2)
            m = d2.shape[1]
            if k < m:
                idx = np.argpartition(d2, k - 1, axis=1)[:, :k]
            else:
                idx = np.tile(np.arange(m), (points.shape[0], 1))
            near = np.take_along_axis(d2, idx, axis=1)
            order = np.lexsort((idx, near), axis=1)  # by distance, ties by element index
            idx = np.take_along_axis(idx, order, axis=1)
            return np.sqrt(np.take_along_axis(near, order, axis=1)), idx
        dist, cand = self._tree.query(points, k=k)
        return dist.reshape(points.shape[0], k), cand.reshape(points.shape[0], k)

    def _inverses(self, elements: NDArray[np.int64]) -> NDArray[np.float64]:
        """Inverse edge matrices (..., 3, 3) of ``elements`` (...), computed on first use."""
        missing = np.unique(elements[~self._have[elements]])
        if missing.size:
            self._inv[missing] = _inverse_edge_matrices(self.nodes, self.tets[missing])
            self._have[missing] = True
        return self._inv[elements]

    @property
    def n_elements(self) -> int:
        """Number of elements m."""
        return int(self.tets.shape[0])

    def locate_nearest(
        self, points: ArrayLike, tol: float = 1e-9
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
        """Locate points, returning the best candidate element even for points outside.

        Parameters
        ----------
        points : array_like, shape (p, 3)
            Query points, mm.
        tol : float
            A point is inside an element when all its barycentric coordinates are >= -tol.

        Returns
        -------
        elements : numpy.ndarray of int, shape (p,)
            The containing element (the first found, by centroid distance), or for a point
            outside the mesh the candidate whose smallest barycentric coordinate is largest.
        bary : numpy.ndarray, shape (p, 4)
            Barycentric coordinates of each point in that element.
        inside : numpy.ndarray of bool, shape (p,)
            Whether the point is in the mesh (within ``tol``).
        """
        p = _as_points(points)
        n_p = p.shape[0]
        m = self.n_elements
        elements = np.zeros(n_p, dtype=np.int64)
        bary = np.zeros((n_p, 4))
        inside = np.zeros(n_p, dtype=bool)
        best = np.full(n_p, -np.inf)
        # points absurdly far away (or NaN) are outside; their distances would overflow
        todo = np.flatnonzero(np.all(np.abs(p) < 1e150, axis=1))
        k = min(self.k, m)
        while todo.size:
            dist, cand = self._nearest(p[todo], k)
            lam = _barycentric_from_inverse(
                self._inverses(cand), self._origin[cand], p[todo][:, None, :]
            )  # (t, k, 4)
            worst = lam.min(axis=2)  # (t, k)
            ok = worst >= -tol
            found = ok.any(axis=1)
            j = np.where(found, np.argmax(ok, axis=1), np.argmax(worst, axis=1))
            rows = np.arange(todo.size)
            score = worst[rows, j]
            better = found | (score > best[todo])
            upd = todo[better]
            elements[upd] = cand[rows, j][better]
            bary[upd] = lam[rows, j][better]
            best[upd] = score[better]
            inside[todo[found]] = True
            if found.all() or k >= m:
                break
            # Widen only where an untried element could still contain the point.
            more = ~found & (dist[:, -1] <= self._reach)
            todo = todo[more]
            k = min(2 * k, m)
        return elements, bary, inside

    def _walk_seeds(self, seeds: ArrayLike, n_points: int) -> NDArray[np.int64]:
        """Seeds (p,) checked for walks, with every element's inverse ready for them."""
        el = np.asarray(seeds, dtype=np.int64).reshape(-1)
        if el.shape[0] != n_points:
            raise InputError(f"seeds must have shape ({n_points},), got {el.shape}")
        if el.size and int(el.max()) >= self.n_elements:
            raise InputError(f"seeds must be element indices below {self.n_elements}")
        if not self._all_inverses:  # a lazy locator: a walk may try any element
            self._inverses(np.arange(self.n_elements))
            self._all_inverses = True
        return el

    def locate_from(
        self, points: ArrayLike, seeds: ArrayLike, tol: float = 1e-9, max_steps: int = 48
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
        """:meth:`locate_nearest` for points near known elements, by walking from them.

        Parameters
        ----------
        points : array_like, shape (p, 3)
            Query points, mm.
        seeds : array_like of int, shape (p,)
            An element near each point (where the walk starts).
        tol : float
            As in :meth:`locate_nearest`.
        max_steps : int
            Steps a walk may take before its point is searched for instead.

        Returns
        -------
        elements, bary, inside
            As :meth:`locate_nearest`: for a point inside, an element holding it (on a face
            shared by two elements, either: the barycentric interpolation is the same).

        Notes
        -----
        Each step moves to the neighbour across the face of the most negative barycentric
        coordinate (a visibility walk), so a point a few elements from its seed costs a few
        3 x 3 products, with no search. Walks that leave the mesh (the point is outside, or
        the mesh is not convex between seed and point) or take more than ``max_steps`` (a
        cycle) hand their points to :meth:`locate_nearest`, so the answers are its answers.
        """
        p = _as_points(points)
        el = self._walk_seeds(seeds, p.shape[0]).copy()
        elements, bary, inside = walk_to_points(
            self._inv, self._origin, self._neighbours, p, el, tol, max_steps
        )
        rest = np.flatnonzero(~inside)
        if rest.size:
            elements[rest], bary[rest], inside[rest] = self.locate_nearest(p[rest], tol)
        return elements, bary, inside

    def locate_displaced(
        self,
        displacement: ArrayLike,
        points: ArrayLike,
        tol: float = 1e-9,
        iterations: int = 8,
        seeds: ArrayLike | None = None,
    ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
        """:meth:`locate_nearest` in the displaced configuration ``nodes + displacement``.

        Parameters
        ----------
        displacement : array_like, shape (n, 3)
            Nodal displacements u, mm.
        points : array_like, shape (p, 3)
            Query points in the displaced configuration, mm.
        tol : float
            As in :meth:`locate_nearest`.
        iterations : int
            Fixed-point iterations tried before the whole displaced mesh is searched.
        seeds : array_like of int, shape (p,), optional
            Reference elements near the points' reference positions: the first guesses are
            walked to from them (:meth:`locate_from`) instead of searched for.

        Returns
        -------
        elements, bary, inside
            As :meth:`locate_nearest` returns them for a locator of the displaced mesh:
            barycentric coordinates in the displaced element.

        Notes
        -----
        The reference point X of a displaced point p solves ``X + u(X) = p``; the fixed point
        ``X <- p - u(X)`` (u interpolated in this, the reference, mesh) converges where the
        displacement gradient is below 1, and each guess is verified in the displaced mesh: a
        point is taken from the element of its guess only when it lies in that element as
        displaced. So a few points in a large mesh cost a few reference look-ups instead of
        a search of the whole displaced mesh; points not settled so (outside the displaced
        mesh, or where the mapping folds) get that whole search.
        """
        u = np.asarray(displacement, dtype=np.float64).reshape(self.nodes.shape)
        p = _as_points(points)
        n_p = p.shape[0]
        elements = np.zeros(n_p, dtype=np.int64)
        bary = np.zeros((n_p, 4))
        inside = np.zeros(n_p, dtype=bool)
        todo = np.flatnonzero(np.all(np.abs(p) < 1e150, axis=1))
        # where the walks start: the given seeds, then each guess's element (None: searches)
        seeds = None if seeds is None else np.asarray(seeds, dtype=np.int64).reshape(-1)
        kernel = numba_kernel("needleplan.mesh._numba_walk", "locate_displaced")
        if kernel is not None and seeds is not None and todo.size:
            # the same iterations compiled, for the points whose walks stay in the mesh; the
            # others below, as without it (barycentrics equal to round-off)
            seeds = self._walk_seeds(seeds, n_p)
            kernel(
                self._inv, self._origin, self._neighbours, self.tets, self.nodes,
                np.ascontiguousarray(u), np.ascontiguousarray(p), seeds, float(tol), 48,
                max(0, int(iterations)), elements, bary, inside,
            )
            todo = todo[~inside[todo]]
        guess = p[todo].copy()
        seeds = None if seeds is None else seeds[todo]
        for _ in range(max(0, int(iterations))):
            if not todo.size:
                break
            if seeds is None:
                el, lam, _ = self.locate_nearest(guess, tol)
            else:
                el, lam, _ = self.locate_from(guess, seeds, tol)
            t = self.tets[el]  # (t, 4)
            x = self.nodes[t] + u[t]  # the guessed elements, displaced (t, 4, 3)
            edges = _edge_matrices(x)
            det = np.linalg.det(edges)
            ok = np.abs(det) > 0
            lam_d = np.zeros((todo.size, 4))
            if ok.any():
                lam_d[ok] = _barycentric_from_inverse(
                    np.linalg.inv(edges[ok]), x[ok, 0, :], p[todo[ok]]
                )
            ok &= lam_d.min(axis=1) >= -tol
            done = todo[ok]
            elements[done], bary[done], inside[done] = el[ok], lam_d[ok], True
            # the next guess: p minus the displacement at the guess
            u_guess = np.einsum("pa,pai->pi", lam[~ok], u[t[~ok]])
            todo, guess, seeds = todo[~ok], p[todo[~ok]] - u_guess, el[~ok]
        if todo.size:
            rest = PointLocator(self.nodes + u, self.tets, k=self.k, lazy=True)
            el, lam, ins = rest.locate_nearest(p[todo], tol)
            elements[todo], bary[todo], inside[todo] = el, lam, ins
        return elements, bary, inside

    def locate(
        self, points: ArrayLike, *, tol: float = 1e-9, strict: bool = False
    ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Find the element containing each point and the point's barycentric coordinates.

        Parameters
        ----------
        points : array_like, shape (p, 3)
            Query points, mm.
        tol : float
            Tolerance on barycentric coordinates (points within it of a face count as inside).
        strict : bool
            Raise :class:`PointOutsideMeshError` if any point is outside the mesh.

        Returns
        -------
        elements : numpy.ndarray of int, shape (p,)
            Containing element of each point, -1 for points outside the mesh.
        bary : numpy.ndarray, shape (p, 4)
            Barycentric coordinates in the containing element; for points outside, those in the
            closest candidate element (some negative).
        """
        p = _as_points(points)
        elements, bary, inside = self.locate_nearest(p, tol)
        if not inside.all():
            out = np.flatnonzero(~inside)
            if strict:
                raise PointOutsideMeshError(
                    f"{out.size} points are outside the mesh: indices {_format_indices(out)}; "
                    f"first at {p[out[0]].tolist()} mm",
                    out,
                )
            elements = np.where(inside, elements, -1)
        return elements, bary
