"""CSR and CSC matrices from arrays already in canonical form, without scipy's checks.

``scipy.sparse.csr_matrix((data, indices, indptr), shape)`` checks the index dtype against the
contents and the format (about 35 us each, scipy 1.17). A needle step builds several hundred
small matrices from arrays it has just made consistent (a station's weights, the springs'
columns), where those checks cost a few per cent of an insertion at the paper's resolution.
:func:`csr_from_arrays` and :func:`csc_from_arrays` set the arrays on a new matrix directly
(0.3 us). They rely on how scipy lays out a compressed matrix (the arrays, ``_shape`` and
``maxprint``), so the first call checks the result against scipy's own constructor on a
small example (products, transposes, conversions, sums); where anything differs the checks'
constructor is used from then on. The caller vouches for the arrays: ``indptr`` (rows + 1,)
non-decreasing from 0 to ``data.size``, ``indices`` within the other dimension, both of one
integer dtype (int32 while it holds the sizes, as scipy picks).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

Array = NDArray[np.float64]
Index = NDArray[np.integer]

__all__ = ["csc_from_arrays", "csr_from_arrays", "index_dtype", "restricted_rows", "transposed"]


def index_dtype(*sizes: int) -> type[np.integer]:
    """int32 when every size (a dimension or an entry count) fits it, else int64 (scipy's)."""
    return np.int32 if max(sizes, default=0) < 2**31 - 1 else np.int64


def _direct(cls: type, data: Array, indices: Index, indptr: Index, shape: tuple[int, int]):
    out = cls.__new__(cls)
    out.data, out.indices, out.indptr = data, indices, indptr
    out._shape = (int(shape[0]), int(shape[1]))
    out.maxprint = sp._base.MAXPRINT
    return out


def _checked(cls: type, data: Array, indices: Index, indptr: Index, shape: tuple[int, int]):
    return cls((data, indices, indptr), shape=shape)


@functools.cache
def _builder(cls: type):
    """The direct construction if it agrees with scipy's on a small example, else scipy's."""
    rng = np.random.default_rng(0)
    dense = rng.normal(size=(5, 4)) * (rng.uniform(size=(5, 4)) < 0.5)
    dense[2] = 0.0  # an empty row (or column)
    ref = cls(dense)
    x, y = rng.normal(size=(4, 2)), rng.normal(size=5)
    try:
        got = _direct(cls, ref.data.copy(), ref.indices.copy(), ref.indptr.copy(), ref.shape)
        same = (
            type(got) is type(ref)
            and (got.shape, got.nnz, got.dtype, got.format)
            == (ref.shape, ref.nnz, ref.dtype, ref.format)
            and np.array_equal(got.toarray(), dense)
            and np.array_equal(got @ x, ref @ x)
            and np.array_equal(got.T @ y, ref.T @ y)
            and (got - ref).nnz == 0
            and np.array_equal((got @ ref.T).toarray(), (ref @ ref.T).toarray())
            and np.array_equal(got.tocsc().toarray(), dense)
            and np.array_equal(got.tocsr().toarray(), dense)
            and np.array_equal(got.tocoo().toarray(), dense)
            and np.array_equal(got[[0, 3]].toarray(), dense[[0, 3]])
            and got.has_canonical_format == ref.has_canonical_format
            and repr(got) == repr(ref)
        )
    except Exception:  # noqa: BLE001 (any failure: scipy's layout is not the one assumed)
        same = False
    return _direct if same else _checked


def _from_arrays(
    cls: type, data: Array, indices: Index, indptr: Index, shape: tuple[int, int], canonical: bool
) -> Any:
    out = _builder(cls)(cls, data, indices, indptr, shape)
    if canonical:
        out.has_canonical_format = True
    return out


def csr_from_arrays(
    data: Array, indices: Index, indptr: Index, shape: tuple[int, int], canonical: bool = False
) -> sp.csr_matrix:
    """The CSR matrix (rows, cols) = ``shape`` of canonical-ready arrays (not copied).

    ``canonical``: the caller vouches that each row's indices are sorted and unique.
    """
    return _from_arrays(sp.csr_matrix, data, indices, indptr, shape, canonical)


def csc_from_arrays(
    data: Array, indices: Index, indptr: Index, shape: tuple[int, int], canonical: bool = False
) -> sp.csc_matrix:
    """The CSC matrix (rows, cols) = ``shape`` of canonical-ready arrays (not copied).

    ``canonical``: the caller vouches that each column's indices are sorted and unique.
    """
    return _from_arrays(sp.csc_matrix, data, indices, indptr, shape, canonical)


def transposed(A: sp.csr_matrix | sp.csc_matrix) -> sp.csc_matrix | sp.csr_matrix:
    """``A.T`` sharing A's arrays: the CSC matrix of a CSR one, and the other way round."""
    shape = (A.shape[1], A.shape[0])
    if A.format == "csr":
        return csc_from_arrays(A.data, A.indices, A.indptr, shape)
    if A.format == "csc":
        return csr_from_arrays(A.data, A.indices, A.indptr, shape)
    raise ValueError(f"transposed needs a CSR or CSC matrix, got {A.format}")


def restricted_rows(A: sp.csc_matrix, position: NDArray[np.int64], n_rows: int) -> sp.csc_matrix:
    """The rows of the CSC matrix ``A`` kept by ``position`` (A's rows,): their new index, or -1.

    ``A[rows]`` for the rows ``r`` with ``position[r] >= 0`` placed at ``position[r]``
    (``n_rows`` of them), gathered from A's arrays in O(nnz): scipy's row indexing of a CSC
    matrix converts it and costs about 0.1 ms at a needle step's sizes. The entries keep their
    order, so increasing positions keep sorted columns sorted.
    """
    A = A if A.format == "csc" else sp.csc_matrix(A)
    rows = position[A.indices]
    keep = rows >= 0
    column = np.repeat(np.arange(A.shape[1]), np.diff(A.indptr))
    indptr = np.zeros(A.shape[1] + 1, dtype=np.int64)
    np.cumsum(np.bincount(column[keep], minlength=A.shape[1]), out=indptr[1:])
    dtype = index_dtype(n_rows, A.shape[1], int(indptr[-1]))
    return csc_from_arrays(
        A.data[keep], rows[keep].astype(dtype), indptr.astype(dtype), (n_rows, A.shape[1])
    )
