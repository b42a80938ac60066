"""Named rank-one terms of a symmetric matrix, and a kept factor corrected for changed terms.

A penalty coupling such as ``A = sum_j s_j c_j c_j^T`` changes between load steps by a few
terms (a spring is added, removed, or its stiffness changes). A factor of ``K0`` (which held
the terms ``T0``) then still solves ``K1 = K0 + U S U^T`` exactly through the
Sherman-Morrison-Woodbury identity::

    K1^-1 b = y - Z (S^-1 + U^T Z)^-1 U^T y,    y = K0^-1 b,   Z = K0^-1 U,

where the columns of ``U`` are the terms in one set and not the other and ``S`` holds their
weights (negative for terms gone). Each term carries a key: equal keys mean the same column and
weight, so only the difference of two sets costs solves (one per new column, kept for as long
as the factor lives). Units are those of the matrix (N/mm for a stiffness).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan._lazy import numba_kernel
from needleplan.fem.compressed import csc_from_arrays, index_dtype, transposed

Array = NDArray[np.float64]

__all__ = ["CorrectedSolve", "LowRankTerms", "select_columns"]


def select_columns(*parts: tuple[sp.csc_matrix, NDArray[np.int64]]) -> sp.csc_matrix:
    """The columns ``idx`` of each CSC matrix ``A`` in ``parts = (A, idx), ...``, side by side.

    The same matrix as ``scipy.sparse.hstack([A[:, idx] for A, idx in parts], format="csc")``
    (the same data, indices and order within each column), gathered with a few array
    operations instead of a sparse fancy index per part: a needle step selects its springs'
    columns several times, and scipy's per-call cost (about 0.1-0.3 ms) was most of it. All
    matrices need the same number of rows.
    """
    if not parts:
        raise ValueError("select_columns needs at least one (matrix, columns) pair")
    n_rows = parts[0][0].shape[0]
    data, indices, counts = [], [], []
    kernel = numba_kernel("needleplan.fem._numba_compressed", "gather_columns")
    for A, idx in parts:
        if A.shape[0] != n_rows:
            raise ValueError("select_columns: all matrices need the same number of rows")
        if A.format != "csc":
            A = sp.csc_matrix(A)
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if kernel is not None:  # the same arrays in one compiled pass
            length, ind, dat = kernel(A.indptr, A.indices, A.data, idx)
            data.append(dat)
            indices.append(ind)
            counts.append(length)
            continue
        start = A.indptr[idx].astype(np.int64)
        length = A.indptr[idx + 1].astype(np.int64) - start
        first = np.cumsum(length) - length  # where each column starts in the output
        pos = np.arange(int(length.sum()), dtype=np.int64) + np.repeat(start - first, length)
        data.append(A.data[pos])
        indices.append(A.indices[pos])
        counts.append(length)
    length = np.concatenate(counts)
    indptr = np.zeros(length.size + 1, dtype=np.int64)
    np.cumsum(length, out=indptr[1:])
    dtype = index_dtype(n_rows, length.size, int(indptr[-1]))
    return csc_from_arrays(
        np.concatenate(data),
        np.concatenate(indices).astype(dtype, copy=False),
        indptr.astype(dtype, copy=False),
        (n_rows, length.size),
    )


@dataclass(frozen=True, eq=False)
class LowRankTerms:
    """``A = columns @ diag(weights) @ columns.T``, one named rank-one term per column.

    Attributes
    ----------
    keys : (r,) int64
        Unique names of the terms: two sets that share a key share its column and weight.
    columns : csc (N, r)
        The vectors c_j.
    weights : (r,)
        The weights s_j (nonzero).
    """

    keys: NDArray[np.int64]
    columns: sp.csc_matrix
    weights: Array

    def __post_init__(self) -> None:
        r = self.keys.shape[0]
        if self.columns.shape[1] != r or self.weights.shape != (r,):
            raise ValueError("keys (r,), columns (N, r) and weights (r,) must agree")
        if np.unique(self.keys).size != r:
            raise ValueError("the keys of low-rank terms must be unique")

    @property
    def rank(self) -> int:
        """Number of terms r."""
        return int(self.keys.shape[0])

    def matrix(self) -> sp.csr_matrix:
        """The matrix ``A`` (N, N), assembled."""
        C = sp.csc_matrix(self.columns)
        return (C @ sp.diags(self.weights) @ C.T).tocsr()

    @cached_property
    def _transposed(self) -> sp.csr_matrix:
        C = self.columns
        return transposed(C if C.format == "csc" else sp.csc_matrix(C))

    def apply(self, x: Array) -> Array:
        """``A @ x`` (N,) from the terms, without assembling ``A``."""
        return np.asarray(self.columns @ (self.weights * (self._transposed @ x)))

    def minus(self, other: LowRankTerms) -> LowRankTerms:
        """The terms of ``self - other`` (terms with the same key cancel).

        Those only in ``self``, and those only in ``other`` with their weights negated.
        """
        new = ~np.isin(self.keys, other.keys, assume_unique=True)
        gone = ~np.isin(other.keys, self.keys, assume_unique=True)
        cols = select_columns(
            (self.columns, np.flatnonzero(new)), (other.columns, np.flatnonzero(gone))
        )
        return LowRankTerms(
            np.r_[self.keys[new], other.keys[gone]],
            cols,
            np.r_[self.weights[new], -other.weights[gone]],
        )


@dataclass(eq=False)
class CorrectedSolve:
    """Solves with ``K0 + U S U^T`` through a solve with ``K0`` (Woodbury).

    ``base`` solves ``K0`` on the free unknowns; ``columns`` (f, r) are the changed terms
    restricted to them (kept as a CSC matrix, whatever is given: a spring's column is nonzero
    on a few dozen dofs, so the capacitance matrix costs O(nnz r) instead of O(f r^2)),
    ``weights`` (r,) their weights and ``keys`` their names, under which ``cache`` keeps
    ``K0^-1 c`` (shared by the corrections of one factor). Built only when the capacitance
    matrix ``S^-1 + U^T K0^-1 U`` is well conditioned (``ok``).
    """

    base: Callable[[Array], Array]
    columns: sp.csc_matrix
    weights: Array
    keys: NDArray[np.int64]
    cache: dict[int, Array] = field(default_factory=dict)
    ok: bool = True

    def __post_init__(self) -> None:
        keys = self.keys.tolist()
        missing = [j for j, k in enumerate(keys) if k not in self.cache]
        if not (sp.issparse(self.columns) and self.columns.format == "csc"):
            self.columns = sp.csc_matrix(self.columns)
        if missing:
            rhs = select_columns((self.columns, np.asarray(missing))).toarray()
            Z_new = np.asarray(self.base(rhs)).reshape(-1, len(missing))
            for i, j in enumerate(missing):
                self.cache[int(keys[j])] = Z_new[:, i]
        self.Z = np.empty((self.columns.shape[0], len(keys)))
        for j, k in enumerate(keys):
            self.Z[:, j] = self.cache[k]
        self._Ut = transposed(self.columns)
        C = np.diag(1.0 / self.weights) + np.asarray(self._Ut @ self.Z)
        C = 0.5 * (C + C.T)
        self.ok = bool(np.all(np.isfinite(C)))
        self.C_inv = np.zeros_like(C)
        if self.ok:  # C is symmetric: one eigen-decomposition gives its condition and inverse
            lam, V = np.linalg.eigh(C)
            size = np.abs(lam)
            self.ok = bool(size.min() > 1e-10 * size.max())
            if self.ok:
                self.C_inv = (V / lam) @ V.T
        self.single = bool(getattr(self.base, "single", False))

    def __call__(self, b: Array) -> Array:
        """``(K0 + U S U^T)^-1 b`` for b (f,) or (f, k)."""
        y = np.asarray(self.base(b))
        return y - self.Z @ (self.C_inv @ np.asarray(self._Ut @ y))
