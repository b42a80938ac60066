"""A tangent known as a one-ring part plus a condensed coupling: ``K = L + C^T diag(w) C``.

The averaged-nodal-volume tet (:mod:`needleplan.fem.nodal_volume`) has the tangent
``K = L + sum_g w_g c_g c_g^T``: ``L`` couples the nodes of an element (one ring of the mesh
graph), each ``c_g`` (a row of ``C``, groups by dofs) the nodes around node ``g``, so ``K``
couples two rings and its factors fill in three to four times as much as ``L``'s. ``K`` is the
Schur complement of the mixed (displacement-pressure) matrix::

    M = [ L    C^T      ]        K x = b   <=>   M [x; y] = [b; 0]    (y = diag(w) C x)
        [ C   -diag(1/w)]

whose pattern is one ring with one more unknown per group. ``M`` factors several times faster
than ``K`` and its solves are cheaper, for the same ``x`` to round-off. ``M`` is symmetric and
indefinite with exactly ``len(w)`` negative eigenvalues more than ``K`` (Haynsworth's inertia
additivity), so ``K``'s inertia is still known.

:func:`attach_parts` hangs the parts on the assembled ``K`` (a scipy CSR matrix) so that they
travel with it through wrappers that add penalty terms or change the frame; solvers that prefer
the mixed form (:func:`needleplan.fem.linsolve.factorize_free`) use them, everything else sees
an ordinary matrix.

An assembler that says ``condensed_tangent = True`` also gives, when asked with
``force_and_tangent(u, summed=False)``, a tangent whose coupling is *not* summed: the matrix is
then only ``L`` (plus whatever wrappers add), marked as such, with the parts attached. The
equilibrium solver asks for it when its linear solver factors the mixed form anyway, and uses
:func:`tangent_operator` and :meth:`CondensedParts.block` instead of the matrix, which saves
forming ``C^T W C`` (a sparse product as costly as the element blocks) at every Newton
iteration. Every other consumer gets summed tangents.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

Array = NDArray[np.float64]

_ATTRIBUTE = "condensed_parts"
_UNSUMMED = "condensed_unsummed"


@dataclass(frozen=True, eq=False)
class CondensedParts:
    """``K = local + C^T diag(weights) C``.

    Attributes
    ----------
    local : csr (n, n)
        The one-ring part, N/mm.
    C : csr (g, n)
        Coupling rows (mm^2 for the nodal-volume tet: volume derivatives).
    weights : (g,)
        Positive weights (N/mm^5 for the nodal-volume tet: lambda_g / V_g).
    """

    local: sp.csr_matrix
    C: sp.csr_matrix
    weights: Array

    def __post_init__(self) -> None:
        n = self.local.shape[0]
        if self.local.shape != (n, n) or self.C.shape[1] != n:
            raise ValueError("local must be (n, n) and C (g, n)")
        if self.weights.shape != (self.C.shape[0],) or not np.all(self.weights > 0):
            raise ValueError("weights must be (g,) and positive")

    def matrix(self) -> sp.csr_matrix:
        """The condensed matrix ``K`` (n, n), assembled."""
        return (self.local + self.C.T @ (sp.diags(self.weights) @ self.C)).tocsr()

    def plus(self, A: sp.spmatrix) -> CondensedParts:
        """The parts of ``K + A`` (``A`` joins the local part)."""
        return CondensedParts((self.local + A).tocsr(), self.C, self.weights)

    def transformed(self, T: sp.spmatrix) -> CondensedParts:
        """The parts of ``T^T K T``."""
        return CondensedParts((T.T @ self.local @ T).tocsr(), (self.C @ T).tocsr(), self.weights)

    def block(self, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> sp.csr_matrix:
        """``K[rows][:, cols]`` (assembled) for a few ``cols`` or ``rows``.

        ``K`` is symmetric (``local`` is: a tangent, its springs and frames), so the block is
        made from the rows of the shorter index set (the transpose of ``K[cols][:, rows]`` for
        few ``cols``): a few rows of ``local`` and of the coupling of the groups that reach
        them (on the band mesh, the free rows' block of the supports' 726 columns: 2.9 ms
        against 3.2 ms through the columns; captured matrix, 20 runs each).
        """
        rows = np.asarray(rows, dtype=np.int64)
        cols = np.asarray(cols, dtype=np.int64)
        if cols.size < rows.size:
            return self._rows(cols, rows).T.tocsr()
        return self._rows(rows, cols)

    def _rows(self, rows: NDArray[np.int64], cols: NDArray[np.int64]) -> sp.csr_matrix:
        """``K[rows][:, cols]`` through the rows of ``K``: ``local``'s and the coupling's.

        Only the groups that reach ``rows`` enter the coupling's product (the others add
        nothing to these rows).
        """
        Cr = sp.csr_matrix(self.C[:, rows])
        touched = np.flatnonzero(np.diff(Cr.indptr))
        Ct = sp.csr_matrix(self.C[touched])
        coupling = Cr[touched].T @ (sp.diags(self.weights[touched]) @ Ct)  # (rows, n)
        return sp.csr_matrix((self.local[rows] + coupling)[:, cols])

    def matvec(self, x: Array) -> Array:
        """``K x`` for x (n,) without assembling ``K``."""
        return self.local @ x + self.C.T @ (self.weights * (self.C @ x))

    def mixed_matrix(self) -> sp.csr_matrix:
        """The mixed matrix ``M`` (n + g, n + g): the n dofs first, then one unknown per group."""
        return sp.bmat(
            [[self.local, self.C.T], [self.C, sp.diags(-1.0 / self.weights)]], format="csr"
        )


def attach_parts(K: sp.csr_matrix, parts: CondensedParts, summed: bool = True) -> sp.csr_matrix:
    """Hang ``parts`` on ``K`` (returned, not copied).

    ``summed=False`` marks ``K`` as holding ``parts.local`` only (the coupling not summed).
    When ``parts.local`` is ``K`` itself it is replaced by a twin sharing K's arrays, so that
    ``K`` does not refer to itself: a reference cycle would keep every tangent alive until the
    cyclic garbage collector runs (hundreds of MB each on a 50k-node mesh).
    """
    if parts.local is K:
        twin = sp.csr_matrix((K.data, K.indices, K.indptr), shape=K.shape, copy=False)
        parts = CondensedParts(twin, parts.C, parts.weights)
    setattr(K, _ATTRIBUTE, parts)
    setattr(K, _UNSUMMED, not summed)
    return K


def is_summed(K: object) -> bool:
    """Whether ``K`` is the whole tangent (False only for a tangent asked for unsummed)."""
    return not getattr(K, _UNSUMMED, False)


def summed_matrix(K: sp.csr_matrix) -> sp.csr_matrix:
    """``K`` itself when summed, else the whole tangent assembled from its parts."""
    if is_summed(K):
        return K
    parts = condensed_parts(K)
    assert parts is not None
    return attach_parts(parts.matrix(), parts)


def force_and_tangent(asm: object, u: Array, summed: bool = True) -> tuple[Array, sp.csr_matrix]:
    """``asm.force_and_tangent(u)``, asking for the coupling unsummed when ``summed`` is False.

    The keyword is passed only then, so assemblers without condensed parts need not know it.
    """
    if summed:
        return asm.force_and_tangent(u)  # type: ignore[attr-defined]
    return asm.force_and_tangent(u, summed=False)  # type: ignore[attr-defined]


def tangent_operator(K: sp.csr_matrix) -> Callable[[Array], Array]:
    """``x -> K x`` for the whole tangent, summed or not."""
    if is_summed(K):
        return K.__matmul__
    parts = condensed_parts(K)
    assert parts is not None
    return parts.matvec


def condensed_parts(K: object) -> CondensedParts | None:
    """The parts hung on ``K`` by :func:`attach_parts`, or None."""
    return getattr(K, _ATTRIBUTE, None)
