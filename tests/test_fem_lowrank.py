"""Named low-rank terms and the Woodbury-corrected kept factor, against direct solves."""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from needleplan.fem.lowrank import CorrectedSolve, LowRankTerms, select_columns


def _terms(keys, rng, n=40, nnz_per=6, weight=3.0):
    cols = []
    for _ in keys:
        c = np.zeros(n)
        c[rng.choice(n, nnz_per, replace=False)] = rng.normal(size=nnz_per)
        cols.append(c)
    return LowRankTerms(
        np.asarray(keys, dtype=np.int64),
        sp.csc_matrix(np.stack(cols, axis=1)),
        np.full(len(keys), weight),
    )


def test_terms_assemble_their_sum_and_differences_cancel_shared_keys():
    rng = np.random.default_rng(0)
    a = _terms([1, 2, 3, 4], rng)
    dense = a.columns.toarray()
    np.testing.assert_allclose(a.matrix().toarray(), 3.0 * dense @ dense.T, atol=1e-13)
    # b shares keys 2 and 4 (same columns), drops 1 and 3, adds 7
    extra = _terms([7], rng)
    b = LowRankTerms(
        np.r_[a.keys[[1, 3]], extra.keys],
        sp.hstack([a.columns[:, [1, 3]], extra.columns], format="csc"),
        np.r_[a.weights[[1, 3]], extra.weights],
    )
    d = b.minus(a)
    assert sorted(d.keys.tolist()) == [1, 3, 7]
    assert sorted(d.weights.tolist()) == [-3.0, -3.0, 3.0]
    np.testing.assert_allclose(
        d.matrix().toarray(), b.matrix().toarray() - a.matrix().toarray(), atol=1e-12
    )
    with pytest.raises(ValueError, match="unique"):
        LowRankTerms(np.array([1, 1]), sp.csc_matrix(np.ones((3, 2))), np.ones(2))
    x = rng.normal(size=a.columns.shape[0])
    np.testing.assert_allclose(a.apply(x), 3.0 * dense @ (dense.T @ x), atol=1e-13)


def test_springs_given_as_terms_alone_act_as_their_assembled_matrix():
    """AugmentedAssembler with the springs' terms and no matrix: the same forces, energy and
    tangent as with the matrix the terms assemble (forces from the terms, A formed only for
    the tangent)."""
    from needleplan.fem.assembly import Assembler
    from needleplan.fem.augmented import AugmentedAssembler
    from needleplan.fem.materials import NeoHookean
    from needleplan.mesh.phantom import box_with_ellipsoid

    mesh = box_with_ellipsoid(
        size_mm=(20.0, 20.0, 20.0),
        centre_mm=(10.0, 10.0, 10.0),
        semi_axes_mm=(5.0, 5.0, 5.0),
        element_size_mm=8.0,
    )
    base = Assembler(mesh.nodes, mesh.tets, NeoHookean(lam=0.3, mu=0.01))
    rng = np.random.default_rng(5)
    terms = _terms([0, 3, 4], rng, n=base.n_dofs, nnz_per=9, weight=2.0)
    b = rng.normal(size=base.n_dofs)
    u = 0.01 * rng.normal(size=base.n_dofs)
    lazy = AugmentedAssembler(base, None, b, terms)
    full = AugmentedAssembler(base, terms.matrix(), b)
    np.testing.assert_allclose(lazy.internal_force(u), full.internal_force(u), atol=1e-13)
    assert lazy.strain_energy(u) == pytest.approx(full.strain_energy(u), rel=1e-13)
    f_l, K_l = lazy.force_and_tangent(u)
    f_f, K_f = full.force_and_tangent(u)
    np.testing.assert_allclose(f_l, f_f, atol=1e-13)
    assert abs(K_l - K_f).max() <= 1e-13 * abs(K_f).max()
    with pytest.raises(ValueError, match="matrix"):
        AugmentedAssembler(base, None, b)


def test_a_corrected_factor_solves_the_changed_matrix_exactly():
    """K0 + U S U^T solved through a factor of K0 alone, with terms added and removed (negative
    weights): the direct solution to round-off; K0^-1 c of a term is solved once per factor."""
    rng = np.random.default_rng(1)
    n = 40
    R = rng.normal(size=(n, n))
    then = _terms([10, 11, 12], rng)
    # the factored matrix held the terms 10, 11, 12
    K0 = sp.csc_matrix(R @ R.T + n * np.eye(n)) + then.matrix()
    lu = spla.splu(sp.csc_matrix(K0))
    calls = []

    def base(b):
        calls.append(1 if b.ndim == 1 else b.shape[1])
        return lu.solve(b)

    now_new = _terms([20, 21], rng)
    now = LowRankTerms(
        np.r_[then.keys[[0]], now_new.keys],
        sp.hstack([then.columns[:, [0]], now_new.columns], format="csc"),
        np.r_[then.weights[[0]], now_new.weights],
    )
    diff = now.minus(then)
    assert diff.rank == 4  # 20, 21 added; 11, 12 removed
    cache: dict[int, np.ndarray] = {}
    corrected = CorrectedSolve(base, diff.columns.toarray(), diff.weights, diff.keys, cache)
    assert corrected.ok
    K1 = (K0 - then.matrix() + now.matrix()).toarray()
    b = rng.normal(size=(n, 2))
    np.testing.assert_allclose(corrected(b), np.linalg.solve(K1, b), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(corrected(b[:, 0]), np.linalg.solve(K1, b[:, 0]), rtol=1e-10)
    # a second correction of the same factor solves only for its new term
    calls.clear()
    more = _terms([30], rng)
    keys = np.r_[diff.keys, more.keys]
    cols = np.c_[diff.columns.toarray(), more.columns.toarray()]
    CorrectedSolve(base, cols, np.r_[diff.weights, more.weights], keys, cache)
    assert calls == [1]
    # the terms' columns as a sparse matrix (as Newton passes them): the same solve
    sparse = CorrectedSolve(base, diff.columns, diff.weights, diff.keys, {})
    assert sparse.ok and sp.issparse(sparse.columns)
    np.testing.assert_allclose(sparse(b), np.linalg.solve(K1, b), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(sparse(b), corrected(b), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("compiled", [True, False], ids=["numba", "numpy"])
def test_selected_columns_are_scipys_column_slices_side_by_side(compiled, monkeypatch):
    import needleplan.fem.lowrank as lowrank

    if compiled:
        pytest.importorskip("numba")
    else:
        monkeypatch.setattr(lowrank, "numba_kernel", lambda *a: None)
    rng = np.random.default_rng(4)
    A = sp.random(50, 30, density=0.1, format="csc", random_state=1)
    B = sp.random(50, 12, density=0.3, format="csc", random_state=2)
    ia = rng.integers(0, 30, size=17)  # repeated and unsorted columns, some of them empty
    ib = np.array([11, 0, 5])
    got = select_columns((A, ia), (B, ib))
    want = sp.hstack([A[:, ia], B[:, ib]], format="csc")
    assert got.shape == want.shape == (50, 20)
    np.testing.assert_array_equal(got.indptr, want.indptr)
    np.testing.assert_array_equal(got.indices, want.indices)
    np.testing.assert_array_equal(got.data, want.data)
    empty = select_columns((A, np.zeros(0, dtype=np.int64)))
    assert empty.shape == (50, 0) and empty.nnz == 0
    with pytest.raises(ValueError, match="rows"):
        select_columns((A, ia), (sp.csc_matrix((7, 3)), [0]))
