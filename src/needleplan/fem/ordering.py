"""Fill-reducing orderings of symmetric sparse matrices, for the direct solvers.

``fill_reducing_permutation(matrix, method)`` returns a permutation ``p`` such that
``matrix[p][:, p]`` factors with less fill-in. Methods: ``"metis"`` (nested dissection by METIS,
through the optional package ``pymetis``, MIT licence), ``"rcm"`` (reverse Cuthill-McKee, scipy).
Only the sparsity pattern of ``matrix + matrix.T`` is used.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray


def have_metis() -> bool:
    """Whether the optional ``pymetis`` package is importable."""
    try:
        import pymetis  # noqa: F401
    except ImportError:
        return False
    return True


def _symmetric_pattern(matrix: sp.spmatrix) -> sp.csr_matrix:
    """The pattern of A + A^T without the diagonal, CSR with sorted indices."""
    A = sp.csr_matrix(matrix, copy=True)
    A.data = np.ones_like(A.data)
    S = (A + A.T).tocsr()
    S.setdiag(0)
    S.eliminate_zeros()
    S.sort_indices()
    return S


def fill_reducing_permutation(matrix: sp.spmatrix, method: str) -> NDArray[np.int64]:
    """A fill-reducing symmetric permutation (n,) of the square ``matrix``.

    Parameters
    ----------
    matrix : sparse (n, n)
    method : ``"metis"`` or ``"rcm"``

    Returns
    -------
    perm : int array (n,)
        ``matrix[perm][:, perm]`` is the reordered matrix (new row i is old row ``perm[i]``).
    """
    n = matrix.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if method == "rcm":
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        S = _symmetric_pattern(matrix)
        return np.asarray(reverse_cuthill_mckee(S, symmetric_mode=True), dtype=np.int64)
    if method == "metis":
        try:
            import pymetis
        except ImportError as exc:
            raise ImportError(
                "ordering 'metis' needs the optional package pymetis: pip install pymetis"
            ) from exc
        S = _symmetric_pattern(matrix)
        if S.nnz == 0:  # diagonal matrix: any order
            return np.arange(n, dtype=np.int64)
        csr = getattr(pymetis, "CSRAdjacency", None)  # pymetis >= 2025.2
        if csr is not None:
            perm, _ = pymetis.nested_dissection(csr(S.indptr, S.indices))
        else:  # pragma: no cover - older pymetis
            perm, _ = pymetis.nested_dissection(xadj=S.indptr, adjncy=S.indices)
        return np.asarray(perm, dtype=np.int64)
    raise ValueError(f"unknown ordering {method!r}; known: 'metis', 'rcm'")
