"""Compressed matrices built from arrays directly are scipy's own, and the check guards them."""

import numpy as np
import pytest
import scipy.sparse as sp

from needleplan.fem import compressed
from needleplan.fem.compressed import (
    csc_from_arrays,
    csr_from_arrays,
    index_dtype,
    restricted_rows,
    transposed,
)


def _random(fmt, shape, seed):
    rng = np.random.default_rng(seed)
    dense = rng.normal(size=shape) * (rng.uniform(size=shape) < 0.3)
    return (sp.csr_matrix(dense) if fmt == "csr" else sp.csc_matrix(dense)), dense


@pytest.mark.parametrize("fmt", ["csr", "csc"])
def test_matrices_from_arrays_behave_as_scipys(fmt):
    ref, dense = _random(fmt, (37, 23), 1)
    build = csr_from_arrays if fmt == "csr" else csc_from_arrays
    got = build(ref.data, ref.indices, ref.indptr, ref.shape)
    assert type(got) is type(ref) and got.shape == ref.shape and got.nnz == ref.nnz
    assert got.indices.dtype == ref.indices.dtype == np.int32
    np.testing.assert_array_equal(got.toarray(), dense)
    x = np.random.default_rng(2).normal(size=(23, 4))
    np.testing.assert_array_equal(got @ x, ref @ x)
    np.testing.assert_array_equal((got.T @ got).toarray(), (ref.T @ ref).toarray())
    np.testing.assert_array_equal((got + ref).toarray(), 2 * dense)
    np.testing.assert_array_equal(got[3:9].toarray(), dense[3:9])
    np.testing.assert_array_equal(got.tocoo().toarray(), dense)
    # shared, not copied
    assert np.shares_memory(got.data, ref.data)


@pytest.mark.parametrize("fmt", ["csr", "csc"])
def test_transposed_is_the_transpose_sharing_the_arrays(fmt):
    A, dense = _random(fmt, (11, 29), 3)
    T = transposed(A)
    assert T.format == ("csc" if fmt == "csr" else "csr") and T.shape == (29, 11)
    np.testing.assert_array_equal(T.toarray(), dense.T)
    assert np.shares_memory(T.data, A.data)
    with pytest.raises(ValueError, match="CSR or CSC"):
        transposed(sp.coo_matrix(dense))


def test_canonical_flag_is_set_only_when_vouched_for():
    data, indptr = np.array([1.0, 2.0, 3.0]), np.array([0, 2, 3], dtype=np.int32)
    unsorted = np.array([4, 1, 0], dtype=np.int32)  # row 0's columns descending
    plain = csr_from_arrays(data, unsorted, indptr, (2, 5))
    assert not plain.has_canonical_format  # scipy's own check, when asked
    ref, _ = _random("csr", (6, 6), 4)
    vouched = csr_from_arrays(ref.data, ref.indices, ref.indptr, ref.shape, canonical=True)
    assert vouched.has_canonical_format


def test_index_dtype_is_scipys_choice():
    assert index_dtype(10, 2**31 - 2) is np.int32
    assert index_dtype(2**31 - 1) is np.int64
    assert index_dtype() is np.int32


def test_a_layout_scipy_no_longer_has_falls_back_to_its_constructor(monkeypatch):
    """Where the direct construction would differ from scipy's, the checked one is used."""

    def broken(cls, data, indices, indptr, shape):  # forgets the shape
        out = cls.__new__(cls)
        out.data, out.indices, out.indptr = data, indices, indptr
        return out

    compressed._builder.cache_clear()
    monkeypatch.setattr(compressed, "_direct", broken)
    try:
        assert compressed._builder(sp.csr_matrix) is compressed._checked
        ref, dense = _random("csr", (5, 7), 5)
        got = csr_from_arrays(ref.data, ref.indices, ref.indptr, ref.shape)
        np.testing.assert_array_equal(got.toarray(), dense)
    finally:
        compressed._builder.cache_clear()


def test_restricted_rows_are_scipys_row_selection():
    """Rows kept by their new positions: scipy's A[rows] (arrays and order), empty columns and
    matrices without entries included."""
    rng = np.random.default_rng(6)
    for seed in range(60):
        m, n = int(rng.integers(1, 30)), int(rng.integers(1, 10))
        A = sp.random(m, n, density=rng.uniform(0.0, 0.5), format="csc", random_state=seed)
        rows = np.flatnonzero(rng.uniform(size=m) < 0.6)
        position = np.full(m, -1)
        position[rows] = np.arange(rows.size)
        got, want = restricted_rows(A, position, rows.size), A[rows]
        assert got.shape == want.shape == (rows.size, n)
        for name in ("data", "indices", "indptr"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))


@pytest.mark.parametrize("fmt", ["csr", "csc"])
def test_matrices_from_arrays_pickle_and_copy_as_scipys(fmt):
    import copy
    import pickle

    ref, dense = _random(fmt, (9, 13), 7)
    build = csr_from_arrays if fmt == "csr" else csc_from_arrays
    got = build(ref.data, ref.indices, ref.indptr, ref.shape)
    for twin in (pickle.loads(pickle.dumps(got)), copy.deepcopy(got), got.copy()):
        assert type(twin) is type(ref) and twin.shape == ref.shape
        np.testing.assert_array_equal(twin.toarray(), dense)
