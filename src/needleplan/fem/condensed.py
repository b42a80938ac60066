"""A tangent known as a one-ring part plus a condensed coupling: ``K = L + C^T diag(w) C``.

The averaged-nodal-volume tet (:mod:`needleplan.fem.nodal_volume`) has the tangent
``K = L + sum_g w_g c_g c_g^T``: ``L`` couples the nodes of an element (one ring of the mesh
graph), each ``c_g`` (a row of ``C``, groups by dofs) the nodes around node ``g``, so ``K``
couples two rings and its factors fill in three to four times as much as ``L``'s. ``K`` is the
Schur complement of the mixed (displacement-pressure) matrix::

    M = [ L    C^T      ]        K x = b   <=>   M [x; y] = [b; 0]    (y = diag(w) C x)
        [ C   -diag(1/w)]

whose pattern is one ring with one more unknown per group. With a nested-dissection ordering
(METIS, Pardiso's) ``M`` factors several times faster than ``K`` and its solves are cheaper,
for the same ``x`` to round-off. ``M`` is symmetric and indefinite with exactly
``len(w)`` negative eigenvalues more than ``K`` (Haynsworth's inertia additivity), so
``K``'s inertia is still known.

:func:`attach_parts` hangs the parts on the assembled ``K`` (a scipy CSR matrix) so that they
travel with it through wrappers that add penalty terms or change the frame; solvers that prefer
the mixed form (:func:`needleplan.fem.linsolve.factorize_free`) use them, everything else sees
an ordinary matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

Array = NDArray[np.float64]

_ATTRIBUTE = "condensed_parts"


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

    def mixed_matrix(self) -> sp.csr_matrix:
        """The mixed matrix ``M`` (n + g, n + g): the n dofs first, then one unknown per group."""
        return sp.bmat(
            [[self.local, self.C.T], [self.C, sp.diags(-1.0 / self.weights)]], format="csr"
        )


def attach_parts(K: sp.csr_matrix, parts: CondensedParts) -> sp.csr_matrix:
    """Hang ``parts`` on the assembled matrix ``K`` (returned, not copied)."""
    setattr(K, _ATTRIBUTE, parts)
    return K


def condensed_parts(K: object) -> CondensedParts | None:
    """The parts hung on ``K`` by :func:`attach_parts`, or None."""
    return getattr(K, _ATTRIBUTE, None)
