"""Mollified point evaluation: a point's displacement averaged over a ball of fixed radius.

A force applied at one mesh point, or a displacement prescribed there, has no limit as the mesh
is refined: in 3D a point (or a line of points, such as a needle) has zero capacity, so the
response near it grows without bound (logarithmically for a line) as the elements shrink. The
mollifier replaces the point by a smooth weight of fixed physical radius ``r``::

    w_a(c) = int N_a(X) phi(|X - c| / r) dX / int phi(|X - c| / r) dX,    phi(s) = (1 - s^2)^2

(``N_a`` the P1 shape functions, ``s < 1``), so that ``x_bar = sum_a w_a x_a`` is the tissue's
mean position over the ball and a force ``F`` acting on it gives nodal forces ``w_a F``. The
integral is a fixed lattice quadrature of the ball (the same points whatever the mesh), so the
weights, and every answer built on them, converge as the mesh is refined at fixed ``r``; on
elements much larger than ``r`` they become the barycentric coordinates of the centre.
The parts of the ball outside the tissue are left out (the weights are renormalised).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan._lazy import numba_kernel
from needleplan.fem.compressed import csr_from_arrays, index_dtype
from needleplan.mesh.locate import PointLocator

Array = NDArray[np.float64]

#: Lattice points per radius of the quadrature of the ball.
LATTICE_PER_RADIUS: int = 3


def ball_quadrature(radius: float, per_radius: int = LATTICE_PER_RADIUS) -> tuple[Array, Array]:
    """Offsets (q, 3) mm and weights (q,) summing to 1 of the bump phi over a ball of ``radius``.

    A cubic lattice of spacing ``radius / per_radius`` centred on the origin (symmetric under
    the 48 symmetries of the cube), each point weighted by ``phi(|o| / radius)``. The arrays
    are read-only (shared by every call with the same arguments).
    """
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be > 0 mm, got {radius!r}")
    return _ball_quadrature(float(radius), int(per_radius))


@lru_cache(maxsize=32)
def _ball_quadrature(radius: float, per_radius: int) -> tuple[Array, Array]:
    k = np.arange(-per_radius, per_radius + 1)
    grid = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3) / per_radius
    s2 = (grid**2).sum(axis=1)
    keep = s2 < 1.0
    w = (1.0 - s2[keep]) ** 2
    offsets, weights = grid[keep] * radius, w / w.sum()
    offsets.setflags(write=False)
    weights.setflags(write=False)
    return offsets, weights


def mollified_weights(
    locator: PointLocator,
    centres: Array,
    radius: float,
    n_nodes: int,
    centre_elements: NDArray[np.int64] | None = None,
) -> sp.csr_matrix:
    """Weights W (k, n) of the mollified evaluation at ``centres`` (k, 3) mm in ``locator``'s mesh.

    Row j holds ``w_a(c_j)``; each row sums to 1. A centre whose whole ball lies outside the
    mesh raises ``ValueError``. Deterministic; vectorized over centres and lattice points.
    ``centre_elements`` (k,), optional: an element at or near each centre (where the look-ups
    of its ball start; default: located).
    """
    return mollified_weights_for_radii(locator, centres, (radius,), n_nodes, centre_elements)[0]


def mollified_weights_for_radii(
    locator: PointLocator,
    centres: Array,
    radii: tuple[float, ...],
    n_nodes: int,
    centre_elements: NDArray[np.int64] | None = None,
) -> list[sp.csr_matrix]:
    """:func:`mollified_weights` at the same ``centres`` (k, 3) mm for each of ``radii`` (mm).

    The quadrature points of every ball are located in one query of ``locator``: walked to
    from the element of their centre (:meth:`~needleplan.mesh.locate.PointLocator.locate_from`).
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    rules = [ball_quadrature(r) for r in radii]
    pts = np.concatenate(
        [(c[:, None, :] + off[None, :, :]).reshape(-1, 3) for off, _ in rules], axis=0
    )
    if centre_elements is None:
        centre_elements, _, _ = locator.locate_nearest(c, tol=1e-9)
    centre_elements = np.asarray(centre_elements, dtype=np.int64).reshape(-1)
    if centre_elements.shape[0] != c.shape[0]:
        raise ValueError(f"centre_elements must have shape ({c.shape[0]},)")
    seeds = np.concatenate([np.repeat(centre_elements, off.shape[0]) for off, _ in rules])
    elem_all, bary_all, inside_all = locator.locate_from(pts, seeds, tol=1e-9)
    out = []
    start = 0
    for offsets, qw in rules:
        q = offsets.shape[0]
        stop = start + c.shape[0] * q
        elem, bary, inside = elem_all[start:stop], bary_all[start:stop], inside_all[start:stop]
        start = stop
        weight = np.tile(qw, c.shape[0]) * inside
        row_sum = weight.reshape(-1, q).sum(axis=1)
        if np.any(row_sum <= 0):
            bad = int(np.flatnonzero(row_sum <= 0)[0])
            raise ValueError(f"point {c[bad].tolist()} mm: its whole ball lies outside the tissue")
        kernel = numba_kernel("needleplan.fem._numba_mollifier", "weight_rows")
        if kernel is not None:  # the same matrix to the bit, in one compiled pass
            indptr, indices, data = kernel(elem, bary, inside, qw, row_sum, locator.tets)
            out.append(_canonical_csr(data, indices, indptr, (c.shape[0], n_nodes)))
            continue
        weight = weight / np.repeat(row_sum, q)
        rows = np.repeat(np.arange(c.shape[0]), 4 * q)
        cols = locator.tets[elem].reshape(-1)
        vals = (bary * weight[:, None]).reshape(-1)
        keep = vals != 0.0
        out.append(summed_csr(rows[keep], cols[keep], vals[keep], (c.shape[0], n_nodes)))
    return out


def _canonical_csr(
    data: Array, indices: NDArray[np.int64], indptr: NDArray[np.int64], shape: tuple[int, int]
) -> sp.csr_matrix:
    """The CSR matrix of canonical arrays (sorted, no duplicates), indices as summed_csr's."""
    dtype = index_dtype(*shape, data.size)
    return csr_from_arrays(data, indices.astype(dtype), indptr.astype(dtype), shape, True)


def summed_csr(
    rows: NDArray[np.int64], cols: NDArray[np.int64], vals: Array, shape: tuple[int, int]
) -> sp.csr_matrix:
    """The CSR matrix (canonical: sorted indices, duplicates summed) of COO triplets.

    What ``scipy.sparse.csr_matrix((vals, (rows, cols)), shape)`` gives, built from one stable
    sort and a segmented sum (a new station's weights are a few hundred triplets, where scipy's
    conversion costs about 0.2 ms); duplicates are summed in the order given, so a weight may
    differ from scipy's in its last bit.
    """
    n_rows, n_cols = shape
    key = np.asarray(rows, dtype=np.int64) * n_cols + np.asarray(cols, dtype=np.int64)
    order = np.argsort(key, kind="stable")
    key = key[order]
    if key.size:
        start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        data = np.add.reduceat(np.asarray(vals, dtype=np.float64)[order], start)
        key = key[start]
    else:
        data = np.zeros(0)
    indptr = np.zeros(n_rows + 1, dtype=np.int64)
    np.cumsum(np.bincount(key // n_cols, minlength=n_rows), out=indptr[1:])
    dtype = index_dtype(*shape, key.size)
    # sorted, no duplicates
    return csr_from_arrays(data, (key % n_cols).astype(dtype), indptr.astype(dtype), shape, True)


def stacked_rows(top: sp.csr_matrix, bottom: sp.csr_matrix) -> sp.csr_matrix:
    """The CSR matrix of ``top``'s rows (m, n) followed by ``bottom``'s (k, n).

    What ``scipy.sparse.vstack([top, bottom]).tocsr()`` gives (the same entries in the same
    order), by concatenating the arrays: a growing weight matrix gets a station's row at every
    needle step, where ``vstack`` costs about 0.26 ms against 0.08 ms.
    """
    if top.shape[1] != bottom.shape[1]:
        raise ValueError(f"column counts differ: {top.shape} and {bottom.shape}")
    nnz = top.indptr[-1]
    shape = (top.shape[0] + bottom.shape[0], top.shape[1])
    dtype = index_dtype(*shape, nnz + bottom.indptr[-1])
    out = csr_from_arrays(
        np.concatenate([top.data[:nnz], bottom.data[: bottom.indptr[-1]]]),
        np.concatenate([top.indices[:nnz], bottom.indices[: bottom.indptr[-1]]]).astype(
            dtype, copy=False
        ),
        np.concatenate([top.indptr, bottom.indptr[1:] + nnz]).astype(dtype, copy=False),
        shape,
    )
    if top.has_canonical_format and bottom.has_canonical_format:
        out.has_canonical_format = True
    return out


def unique_rows(index: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``np.unique(index, axis=0, return_inverse=True)`` for integer rows (m, 3), faster.

    Each row is packed into one int64 key in lexicographic order (the range of each column
    bounds its digit), so a 1-D unique gives the same sorted rows and inverse; rows whose
    packed key would overflow fall back to the row-wise unique.
    """
    index = np.asarray(index, dtype=np.int64)
    if index.shape[0] == 0:
        return index.reshape(0, index.shape[1]), np.zeros(0, dtype=np.int64)
    low = index.min(axis=0)
    span = index.max(axis=0) - low + 1
    if float(np.prod(span.astype(np.float64))) >= 2.0**62:
        lattice, which = np.unique(index, axis=0, return_inverse=True)
        return lattice, which.reshape(-1)
    shifted = index - low
    key = shifted[:, 0]
    for j in range(1, index.shape[1]):
        key = key * span[j] + shifted[:, j]
    _, first, which = np.unique(key, return_index=True, return_inverse=True)
    return index[first], which.reshape(-1)


def ball_support_pattern(
    locator: PointLocator,
    centres: Array,
    radius: float,
    n_nodes: int,
    per_radius: int = LATTICE_PER_RADIUS,
) -> sp.csr_matrix:
    """Pattern (k, n) (ones) of the nodes the balls of ``radius`` at ``centres`` (k, 3) mm reach.

    A cheap stand-in for the pattern of :func:`mollified_weights` over many overlapping balls:
    each ball's quadrature points are rounded to one global cubic lattice of the quadrature's
    spacing (``radius / per_radius``), so that overlapping balls share their lattice points and
    each point is located once (for balls every 0.25 mm of radius 5 mm, about 20 times fewer
    points). Row j holds the nodes of the elements that hold ball j's lattice points; it is
    close to, not equal to, the pattern of ball j's own weights (its lattice is offset), which
    is all a pattern hint (:meth:`~needleplan.fem.linsolve.PatternMemory.seed`) needs. A row
    is empty when its ball's lattice points all lie outside the mesh. Deterministic.
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    offsets, _ = ball_quadrature(radius, per_radius)
    h = radius / per_radius
    index = np.rint((c[:, None, :] + offsets[None, :, :]) / h).astype(np.int64).reshape(-1, 3)
    lattice, which = unique_rows(index)
    elem, _, inside = locator.locate_nearest(lattice * h, tol=1e-9)
    which = which.reshape(-1)
    hit = inside[which]
    rows = np.repeat(np.repeat(np.arange(c.shape[0]), offsets.shape[0])[hit], 4)
    cols = locator.tets[elem[which[hit]]].reshape(-1)
    B = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(c.shape[0], n_nodes))
    B.data[:] = 1.0
    return B
