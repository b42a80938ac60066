"""The pinned free block of a (mixed) symmetric matrix, as its upper triangle, in one pass.

:func:`~needleplan.fem.linsolve.factorize_free` hands a solver that keeps an analysis per
pattern (Pardiso) the block of every dof free so far, with the dofs not free this time pinned,
on the run's reference pattern (:class:`~needleplan.fem.linsolve.PatternMemory`). Built from
scipy operations that takes five passes over the matrix: the mixed matrix
``[[L, C^T], [C, -diag(1/w)]]`` stacked (``bmat``), the kept rows and columns extracted, the
values moved onto the reference pattern (a sparse sum), the pinned rows and columns zeroed, the
upper triangle taken for the solver: about 36 ms of every 140 ms refactorization on the band
mesh, and half of one at the paper's resolution.

:func:`pinned_upper_values` does it in one compiled pass (numba, ``needleplan[fast]``): for
each kept row it walks the row of ``L`` and of ``C^T`` (both sorted) alongside the row of the
reference's upper triangle and adds each value where it belongs, skipping the lower triangle,
the dofs not kept and the pinned ones. The values are those of the scipy path exactly (each is
copied or summed in the same order), so the factor and the answers are the same to the bit.
None when numba is missing or an entry lies outside the reference (its pattern must grow: the
scipy path does that). The compiled pass is :mod:`needleplan.fem._numba_pinned`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan._lazy import numba_kernel

Array = NDArray[np.float64]

__all__ = [
    "SymmetricUpper",
    "pinned_upper_values",
    "symmetric_by_probe",
    "upper_pattern",
    "upper_triangle",
]

@dataclass(frozen=True, eq=False)
class SymmetricUpper:
    """A symmetric matrix given by its upper triangle, ready for a symmetric solver.

    Attributes
    ----------
    matrix : csr (n, n)
        The upper triangle: sorted int32 indices, every diagonal entry stored (maybe 0).
    key : bytes
        Its pattern's digest (:func:`~needleplan.fem.linsolve.pattern_key`).
    """

    matrix: sp.csr_matrix
    key: bytes

    @property
    def shape(self) -> tuple[int, int]:
        """(n, n)."""
        return self.matrix.shape  # type: ignore[no-any-return]

    def full(self) -> sp.csr_matrix:
        """The whole symmetric matrix (n, n)."""
        U = sp.csr_matrix(self.matrix, dtype=np.float64)
        return (U + U.T - sp.diags(U.diagonal())).tocsr()


def upper_triangle(A: sp.csr_matrix) -> sp.csr_matrix:
    """The upper triangle of A (CSR, sorted indices), every diagonal entry stored (maybe 0)."""
    n = A.shape[0]
    rows = np.repeat(np.arange(n), np.diff(A.indptr))
    keep = A.indices >= rows
    counts = np.bincount(rows[keep], minlength=n)
    U = sp.csr_matrix((A.data[keep], A.indices[keep], np.r_[0, np.cumsum(counts)]), shape=A.shape)
    starts = U.indptr[:-1]
    has_diag = (counts > 0) & (U.indices[np.minimum(starts, max(U.nnz - 1, 0))] == np.arange(n))
    if np.all(has_diag):
        return U
    # Symmetric types need every diagonal entry stored, even a zero one.
    missing = np.flatnonzero(~has_diag)
    coo = U.tocoo()
    U = sp.csr_matrix(
        (
            np.r_[coo.data, np.zeros(missing.size)],
            (np.r_[coo.row, missing], np.r_[coo.col, missing]),
        ),
        shape=A.shape,
    )
    U.sort_indices()
    return U


def upper_pattern(R: sp.csr_matrix) -> sp.csr_matrix:
    """:func:`upper_triangle` of ``R``'s pattern, with zeros and int32 indices."""
    P = sp.csr_matrix((np.zeros(R.nnz), R.indices, R.indptr), shape=R.shape)
    P.sort_indices()
    U = upper_triangle(P)
    return sp.csr_matrix(
        (U.data, U.indices.astype(np.int32, copy=False), U.indptr.astype(np.int32, copy=False)),
        shape=R.shape,
    )


def symmetric_by_probe(A: sp.csr_matrix) -> bool:
    """Whether ``A = A^T`` to round-off, by the random probe ``y.(A x)`` against ``x.(A y)``.

    The probe vectors come from a fixed seed: the same matrix gets the same answer every time.
    """
    n = A.shape[0]
    rng = np.random.default_rng(n)
    x, y = rng.standard_normal(n), rng.standard_normal(n)
    Ax, Ay = A @ x, A @ y
    scale = float(np.linalg.norm(Ax) * np.linalg.norm(y) + np.linalg.norm(Ay) * np.linalg.norm(x))
    return abs(float(y @ Ax) - float(x @ Ay)) <= 1e-12 * scale + 1e-300


def _kernel() -> Any:
    """The compiled pass, or None (numba missing, or switched off)."""
    return numba_kernel("needleplan.fem._numba_pinned", "fill")


def available() -> bool:
    """Whether the compiled pass can run (numba installed and not switched off)."""
    return _kernel() is not None


def pinned_upper_values(
    leading: sp.csr_matrix,
    coupling: sp.csr_matrix | None,
    trailing: Array | None,
    keep: NDArray[np.int64],
    free: NDArray[np.int64],
    upper: sp.csr_matrix,
) -> Array | None:
    """Values (nnz,) on ``upper`` of the pinned kept block of ``M = [[L, T], [T^T, diag(d)]]``.

    Parameters
    ----------
    leading : csr (n, n)
        ``L``, symmetric (its lower triangle is not read).
    coupling : csr (n, g) or None
        ``T`` (``C^T`` of the mixed form), None when ``g = 0``.
    trailing : (g,) or None
        The diagonal ``d`` of the trailing block (``-1/w``).
    keep : (k,) int64, sorted
        The rows and columns of ``M`` (of ``n + g``) in the block.
    free : (f,) int64
        Positions in ``keep`` of the free dofs; the others are pinned: their rows and columns
        zero, their diagonal the mean absolute diagonal of the free ones (1 if that is 0).
    upper : csr (k, k)
        The block's reference pattern, upper triangle with every diagonal (:func:`upper_pattern`).

    Returns None without numba, or when an entry of the block lies outside ``upper``.
    """
    kern = _kernel()
    if kern is None:
        return None
    n = leading.shape[0]
    g = 0 if coupling is None else coupling.shape[1]
    if not leading.has_sorted_indices:
        leading = leading.sorted_indices()
    if coupling is None:
        coupling = sp.csr_matrix((n, 0))
        trailing = np.zeros(0)
    elif not coupling.has_sorted_indices:
        coupling = coupling.sorted_indices()
    k = upper.shape[0]
    new = np.full(n + g, -1, dtype=np.int64)
    new[keep] = np.arange(k)
    pinned = np.ones(k, dtype=np.bool_)
    pinned[free] = False
    out = np.zeros(upper.nnz)
    ok = kern(
        leading.indptr, leading.indices, np.asarray(leading.data, dtype=np.float64),
        coupling.indptr, coupling.indices, np.asarray(coupling.data, dtype=np.float64),
        np.asarray(trailing, dtype=np.float64), new, pinned,
        upper.indptr, upper.indices, out,
    )  # fmt: skip
    if not ok:
        return None
    diagonal = upper.indptr[:-1]  # the first entry of each row of an upper triangle
    free_diagonal = np.abs(out[diagonal[~pinned]])
    scale = float(free_diagonal.mean()) if free_diagonal.size else 1.0
    out[diagonal[pinned]] = scale if scale > 0 else 1.0
    return out
