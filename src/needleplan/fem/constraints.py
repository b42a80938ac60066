"""Prescribed displacement components in per-node frames, imposed by elimination.

A constrained node i carries an orthonormal frame R_i (rows are the local axes in global
coordinates) and a mask saying which local components are prescribed. Local displacement
components are ``u_loc = R_i u``. The needle uses frames (v, n1, n2) with the two components
normal to the needle axis prescribed and the axial one free (slipping) or all three (stuck).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from needleplan._lazy import numba_kernel

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class NodalConstraints:
    """Prescribed displacement components of some nodes.

    Attributes
    ----------
    nodes : (k,) int
        Constrained node indices, unique.
    frames : (k, 3, 3) float
        Orthonormal frame of each node; row j is local axis j in global coordinates.
    prescribed : (k, 3) bool
        Which local components are prescribed.
    values : (k, 3) float
        Prescribed local displacement components, mm (entries where ``prescribed`` is False are
        ignored).
    """

    nodes: NDArray[np.int64]
    frames: Array
    prescribed: NDArray[np.bool_]
    values: Array

    def __post_init__(self) -> None:
        nodes = np.asarray(self.nodes, dtype=np.int64).reshape(-1)
        k = nodes.size
        frames = np.broadcast_to(np.asarray(self.frames, dtype=np.float64), (k, 3, 3)).copy()
        prescribed = np.broadcast_to(np.asarray(self.prescribed, dtype=bool), (k, 3)).copy()
        values = np.broadcast_to(np.asarray(self.values, dtype=np.float64), (k, 3)).copy()
        if np.unique(nodes).size != k:
            raise ValueError("a node appears more than once in the constraints")
        if not np.all(np.isfinite(values)):
            raise ValueError("prescribed displacement values must be finite")
        ortho = np.einsum("kij,klj->kil", frames, frames) - np.eye(3)
        if k and np.abs(ortho).max() > 1e-8:
            raise ValueError("constraint frames must be orthonormal")
        for name, arr in (
            ("nodes", nodes),
            ("frames", frames),
            ("prescribed", prescribed),
            ("values", values),
        ):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        # the nodes whose frame is not the global axes (the others need no rotation)
        turned = ~np.all(np.abs(frames - np.eye(3)) <= 1e-12, axis=(1, 2))
        object.__setattr__(self, "_turned", (nodes[turned], frames[turned]))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def fixed(cls, nodes: ArrayLike, values: ArrayLike | None = None) -> NodalConstraints:
        """All three global components prescribed; values (k, 3) mm (default zero)."""
        idx = np.asarray(nodes, dtype=np.int64).reshape(-1)
        vals = np.zeros((idx.size, 3)) if values is None else np.asarray(values, dtype=np.float64)
        return cls(idx, np.eye(3), np.ones((idx.size, 3), dtype=bool), vals.reshape(idx.size, 3))

    @classmethod
    def components(
        cls, nodes: ArrayLike, mask: ArrayLike, values: ArrayLike | None = None
    ) -> NodalConstraints:
        """Some global components prescribed (mask (k, 3) or (3,)), values (k, 3) mm."""
        idx = np.asarray(nodes, dtype=np.int64).reshape(-1)
        vals = np.zeros((idx.size, 3)) if values is None else values
        return cls(idx, np.eye(3), mask, vals)

    @classmethod
    def empty(cls) -> NodalConstraints:
        """No constraint at all."""
        return cls(
            np.zeros(0, dtype=np.int64),
            np.zeros((0, 3, 3)),
            np.zeros((0, 3), bool),
            np.zeros((0, 3)),
        )

    @classmethod
    def concatenate(cls, parts: Sequence[NodalConstraints]) -> NodalConstraints:
        """Union of constraint sets on disjoint nodes."""
        parts = [p for p in parts if p.nodes.size]
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([p.nodes for p in parts]),
            np.concatenate([p.frames for p in parts]),
            np.concatenate([p.prescribed for p in parts]),
            np.concatenate([p.values for p in parts]),
        )

    def joined(
        self, nodes: ArrayLike, frames: ArrayLike, prescribed: ArrayLike, values: ArrayLike
    ) -> NodalConstraints:
        """The union of this set and constraints on other ``nodes`` (as the constructor's).

        The same set as the constructor gives for the concatenated arrays (the same errors for
        the new part, and for a node in both), with only the new part validated: a needle step
        joins its few nodes to the supports' many at every pass.
        """
        new = NodalConstraints(nodes, frames, prescribed, values)
        if np.intersect1d(self.nodes, new.nodes, assume_unique=True).size:
            raise ValueError("a node appears more than once in the constraints")
        out = object.__new__(NodalConstraints)
        for name in ("nodes", "frames", "prescribed", "values"):
            arr = np.concatenate([getattr(self, name), getattr(new, name)])
            arr.setflags(write=False)
            object.__setattr__(out, name, arr)
        pairs = zip(self._turned, new._turned, strict=True)
        object.__setattr__(out, "_turned", tuple(np.concatenate([a, b]) for a, b in pairs))
        return out

    @property
    def rotated(self) -> bool:
        """True if any frame differs from the global axes (by more than 1e-12)."""
        return bool(self._turned[0].size)

    # ------------------------------------------------------------------ algebra
    def transformation(self, n_nodes: int) -> sp.csr_matrix | None:
        """Sparse T (3n, 3n) with u_global = T u_local; None when no frame is rotated."""
        if not self.rotated:
            return None
        blocks = np.tile(np.eye(3), (n_nodes, 1, 1))
        blocks[self.nodes] = self.frames.swapaxes(1, 2)  # columns are local axes
        return _block_diag(blocks)

    def prescribed_dofs(self) -> NDArray[np.int64]:
        """Indices (p,) of prescribed local dofs, in the node-major numbering."""
        dofs = 3 * self.nodes[:, None] + np.arange(3)
        return dofs[self.prescribed]

    def free_dofs(self, n_dofs: int) -> NDArray[np.int64]:
        """Indices (f,) of the local dofs not prescribed, ascending, of ``n_dofs`` in all."""
        mask = np.ones(n_dofs, dtype=bool)
        mask[self.prescribed_dofs()] = False
        return np.flatnonzero(mask)

    def prescribed_values(self) -> Array:
        """Prescribed local values (p,) mm, aligned with ``prescribed_dofs()``."""
        return self.values[self.prescribed]

    def to_local(self, vec: Array) -> Array:
        """Node-major vector (3n,) in global components -> the same in local components."""
        return self._turn(vec, False)

    def to_global(self, vec: Array) -> Array:
        """Node-major vector (3n,) in local components -> global components."""
        return self._turn(vec, True)

    def _turn(self, vec: Array, transpose: bool) -> Array:
        """A copy of ``vec`` (3n,), the turned nodes' components into (transpose: out of) frames.

        Compiled when numba is installed (the same products, in the same order).
        """
        nodes, frames = self._turned
        kernel = None
        if nodes.size:
            kernel = numba_kernel("needleplan.fem._numba_frames", "rotate_nodes")
        if kernel is not None and vec.ndim == 1 and vec.dtype == np.float64:
            out = np.empty_like(vec)
            kernel(np.ascontiguousarray(vec), nodes, frames, transpose, out)
            return out
        out = vec.reshape(-1, 3).copy()
        if nodes.size:
            R = frames.swapaxes(1, 2) if transpose else frames
            out[nodes] = (R @ out[nodes][:, :, None])[:, :, 0]
        return out.reshape(-1)

    def local_matrix(self, K: sp.spmatrix) -> sp.csr_matrix:
        """``T^T K T`` (3n, 3n): a matrix on global components in the local ones.

        Only the rows and columns of the turned nodes change: block (a, b) becomes
        ``R_a K_ab R_b^T``. When K's pattern is node-blocky there (every stored entry's 3 x 3
        node block stored whole, indices sorted: an assembled tangent), the rows and columns
        are recombined on K's data, with K's pattern; otherwise through ``T`` (two sparse
        products). K is not modified.
        """
        nodes, frames = self._turned
        A = sp.csr_matrix(K, dtype=np.float64, copy=True)
        if not nodes.size:
            return A
        n = A.shape[0] // 3
        places = _blocky_places(A, nodes) if 8 * nodes.size <= n else None
        if places is None:
            T = self.transformation(n)
            assert T is not None
            return sp.csr_matrix(T.T @ A @ T)
        rows, first, which = places
        data = A.data
        for p, R in zip(rows, frames, strict=True):  # (3, len) positions of a turned node's rows
            data[p] = R @ data[p]
        if first.size:  # the entries of a turned node's 3 columns, consecutive in each row
            pos = first[:, None] + np.arange(3)
            data[pos] = (frames[which] @ data[pos][:, :, None])[:, :, 0]
        return A


def _blocky_places(
    A: sp.csr_matrix, nodes: NDArray[np.int64]
) -> tuple[list[NDArray[np.int64]], NDArray[np.int64], NDArray[np.int64]] | None:
    """Where the rows and columns of ``nodes`` are stored in ``A``, if node-blocky there.

    Returns, per node, the (3, len) data positions of its 3 rows (which share one sorted
    pattern), the positions of the first of the 3 consecutive column entries of each stored
    block in a node's columns, and the index into ``nodes`` of each such block's node; None when
    the pattern is not blocky there.
    """
    if not A.has_sorted_indices:
        return None
    indices, indptr = A.indices, A.indptr
    rows = []
    for a in nodes:
        s0, s1, s2, s3 = indptr[3 * a : 3 * a + 4]
        ln = s1 - s0
        if s2 - s1 != ln or s3 - s2 != ln:
            return None
        p = np.arange(s0, s1)
        if not (np.array_equal(indices[p], indices[p + ln])
                and np.array_equal(indices[p], indices[p + 2 * ln])):
            return None
        rows.append(np.stack([p, p + ln, p + 2 * ln]))
    in_turned = np.zeros(A.shape[1], dtype=bool)
    in_turned[(3 * nodes[:, None] + np.arange(3)).ravel()] = True
    hit = np.flatnonzero(in_turned[indices])  # entries in the turned nodes' columns
    first = hit[indices[hit] % 3 == 0]
    if first.size * 3 != hit.size or (first.size and first.max() + 2 >= indices.size):
        return None
    if not (
        np.array_equal(indices[first + 1], indices[first] + 1)
        and np.array_equal(indices[first + 2], indices[first] + 2)
        and np.array_equal(  # and in one row
            np.searchsorted(indptr, first, "right"), np.searchsorted(indptr, first + 2, "right")
        )
    ):
        return None
    lookup = np.full(A.shape[1] // 3, -1, dtype=np.int64)
    lookup[nodes] = np.arange(nodes.size)
    return rows, first, lookup[indices[first] // 3]


def _block_diag(blocks: Array) -> sp.csr_matrix:
    """Block-diagonal CSR matrix from (n, 3, 3) blocks."""
    n = blocks.shape[0]
    indptr = np.arange(0, 9 * n + 1, 3, dtype=np.int32)
    cols = (3 * np.arange(n)[:, None, None] + np.arange(3)[None, None, :]).repeat(3, axis=1)
    return sp.csr_matrix((blocks.reshape(-1), cols.reshape(-1), indptr), shape=(3 * n, 3 * n))
