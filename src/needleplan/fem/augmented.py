"""An assembler plus a quadratic energy term: penalty couplings and linear springs.

``AugmentedAssembler(base, A, b)`` has the energy ``Pi_base(u) + 1/2 u^T A u - b^T u`` with a
symmetric positive semi-definite ``A`` (3n, 3n) N/mm and ``b`` (3n,) N: internal force
``f_base(u) + A u - b`` and tangent ``K_base(u) + A``. It is what couples the tissue to a rigid
body through penalty springs on linear functionals of the displacement (mollified point
positions, for example); the FEM core knows nothing of what the springs stand for.

``terms`` (optional) names ``A`` as a sum of rank-one terms
(:class:`~needleplan.fem.lowrank.LowRankTerms`, ``A = terms.matrix()``), so that a factor kept
from another set of springs can be corrected for the difference instead of refactored
(:attr:`needleplan.fem.newton.NewtonOptions.max_low_rank_terms`). Given the terms, ``A`` may be
left out (``None``): forces then come from the terms (``A u = C (s * C^T u)``) and ``A`` is
assembled only when a tangent is asked for, which a kept factorization rarely needs.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan.fem.condensed import (
    CondensedParts,
    attach_parts,
    condensed_parts,
    force_and_tangent,
    is_summed,
)
from needleplan.fem.lowrank import LowRankTerms

Array = NDArray[np.float64]


class AugmentedAssembler:
    """Wraps an assembler (same interface) and adds ``1/2 u^T A u - b^T u``."""

    def __init__(
        self,
        base,
        matrix: sp.spmatrix | None,
        offset: Array,
        terms: LowRankTerms | None = None,
    ) -> None:
        self.base = base
        if matrix is None and terms is None:
            raise ValueError("give the matrix A, its low-rank terms, or both")
        self._A = None if matrix is None else sp.csr_matrix(matrix)
        self.low_rank_terms = terms
        self.b = np.asarray(offset, dtype=np.float64).reshape(-1)
        n = base.n_dofs
        shape = self._A.shape if self._A is not None else (terms.columns.shape[0],) * 2  # type: ignore[union-attr]
        if shape != (n, n) or self.b.size != n:
            raise ValueError("matrix must be (3n, 3n) and offset (3n,)")

    def __getattr__(self, name: str):
        if name in ("base", "_A", "low_rank_terms"):  # not yet set (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.base, name)

    @property
    def A(self) -> sp.csr_matrix:
        """The matrix A (3n, 3n) N/mm (assembled from the terms on first use if not given)."""
        if self._A is None:
            assert self.low_rank_terms is not None
            self._A = self.low_rank_terms.matrix()
        return self._A

    def _times_A(self, u: Array) -> Array:
        if self._A is None:
            assert self.low_rank_terms is not None
            return self.low_rank_terms.apply(u)
        return self._A @ u

    def internal_force(self, u: Array) -> Array:
        """Internal forces (3n,) N."""
        return self.base.internal_force(u) + self._times_A(u) - self.b

    def force_and_tangent(self, u: Array, summed: bool = True) -> tuple[Array, sp.csr_matrix]:
        """Internal forces (3n,) N and tangent (3n, 3n) N/mm (``summed``: see the base's)."""
        f, K = force_and_tangent(self.base, u, summed)
        K_total = (K + self.A).tocsr()
        parts = condensed_parts(K)
        if parts is not None:
            if parts.local is K:  # unsummed: K_total is already the new one-ring part
                parts = CondensedParts(K_total, parts.C, parts.weights)
            else:
                parts = parts.plus(self.A)
            attach_parts(K_total, parts, summed=is_summed(K))
        return f + self._times_A(u) - self.b, K_total

    def strain_energy(self, u: Array) -> float:
        """Stored energy including the springs (mJ)."""
        return self.base.strain_energy(u) + 0.5 * float(u @ self._times_A(u)) - float(self.b @ u)
