"""The one-pass pinned upper triangle (needleplan.fem.pinned) against the scipy path."""

import gc

import numpy as np
import pytest
import scipy.sparse as sp

from needleplan.fem import pinned
from needleplan.fem.linsolve import (
    PatternMemory,
    ScipySolver,
    factorize_free,
    pattern_key,
    pinned_matrix,
)
from needleplan.fem.pardiso import PardisoSolver, pardiso_available
from needleplan.fem.pinned import upper_triangle as _upper_triangle

needs_numba = pytest.mark.skipif(not pinned.available(), reason="numba not installed")
needs_pardiso = pytest.mark.skipif(not pardiso_available(), reason="pypardiso not installed")


def _mixed_parts(rng, n=60, g=12):
    """A symmetric L (n, n) with some explicit zeros, C (g, n) and positive weights (g,)."""
    T = sp.triu(sp.random(n, n, density=0.12, random_state=rng), k=1).tocoo()
    T.data[rng.random(T.nnz) < 0.1] = 0.0  # entries that vanish in this state (kept, symmetric)
    d = np.arange(n)
    L = sp.coo_matrix(
        (np.r_[T.data, T.data, np.full(n, 4.0)], (np.r_[T.row, T.col, d], np.r_[T.col, T.row, d])),
        shape=(n, n),
    ).tocsr()
    C = sp.random(g, n, density=0.15, random_state=rng, format="csr")
    return L, C, rng.uniform(0.5, 2.0, g)


def _scipy_path(L, C, w, keep, inner_free, memory):
    """What factorize_free hands Pardiso without the compiled pass: the upper triangle of the
    pinned block on the reference pattern."""
    M = L if C is None else sp.bmat([[L, C.T], [C, sp.diags(-1.0 / w)]], format="csr")
    sub = M[keep][:, keep]
    return _upper_triangle(pinned_matrix(sub, inner_free, memory))


@needs_numba
@pytest.mark.parametrize("mixed", [True, False], ids=["mixed", "plain"])
def test_one_pass_gives_the_scipy_paths_matrix_to_the_bit(rng, mixed):
    """Kept rows and columns, pinned ones, explicit zeros of the reference, the mixed form's
    trailing block: every value equals the five-pass scipy path's, and the pattern too."""
    L, C, w = _mixed_parts(rng)
    if not mixed:
        C = None
    n_all = L.shape[0] + (0 if C is None else C.shape[0])
    keep = np.sort(rng.choice(n_all, size=n_all - 5, replace=False))  # 5 never free (supports)
    if C is not None:
        keep = np.union1d(keep, np.arange(L.shape[0], n_all))  # trailing unknowns always kept
    inner_free = np.sort(rng.choice(keep.size, size=keep.size - 7, replace=False))
    for idx in range(keep.size - 1, -1, -1):  # the trailing unknowns are always free
        if keep[idx] < L.shape[0]:
            break
        inner_free = np.union1d(inner_free, [idx])
    memory = PatternMemory()
    # a reference that holds more than this matrix (an earlier state's entries)
    extra = sp.random(keep.size, keep.size, density=0.03, random_state=rng, format="csr")
    memory.on_reference_pattern(sp.csr_matrix(_scipy_path(L, C, w, keep, inner_free, None)))
    memory.on_reference_pattern(sp.csr_matrix((extra + extra.T).tocsr()))
    expected = _scipy_path(L, C, w, keep, inner_free, memory)
    upper, key = memory.upper_reference((keep.size, keep.size))
    got = pinned.pinned_upper_values(
        L,
        None if C is None else C.T.tocsr(),
        None if C is None else -1.0 / w,
        keep,
        inner_free,
        upper,
    )
    assert got is not None
    np.testing.assert_array_equal(upper.indptr, expected.indptr)
    np.testing.assert_array_equal(upper.indices, expected.indices)
    np.testing.assert_array_equal(got, expected.data)
    assert key == pattern_key(sp.csr_matrix(expected, dtype=np.float64))
    # an entry outside the reference between two free dofs: no answer (the pattern must grow,
    # which the scipy path does)
    stored = set(zip(*sp.triu(upper + sp.identity(keep.size)).nonzero(), strict=True))
    free_lead = [a for a in inner_free if keep[a] < L.shape[0]]
    a, b = next((a, b) for a in free_lead for b in free_lead if a < b and (a, b) not in stored)
    L2 = L.tolil()
    L2[keep[a], keep[b]] = L2[keep[b], keep[a]] = 1.5
    outside = pinned.pinned_upper_values(
        L2.tocsr(), None if C is None else C.T.tocsr(), None if C is None else -1.0 / w,
        keep, inner_free, upper,
    )  # fmt: skip
    assert outside is None


def test_the_symmetric_upper_matrix_gives_back_the_whole(rng):
    L, _, _ = _mixed_parts(rng)
    U = _upper_triangle(L)
    S = pinned.SymmetricUpper(U, pattern_key(U))
    np.testing.assert_array_equal(S.full().toarray(), L.toarray())
    assert S.shape == L.shape


def test_the_symmetry_probe_tells_a_symmetric_matrix_from_another(rng):
    L, _, _ = _mixed_parts(rng)
    assert pinned.symmetric_by_probe(L)
    skew = L.tolil()
    skew[0, 5] = skew[0, 5] + 1e-3
    assert not pinned.symmetric_by_probe(skew.tocsr())
    assert pinned.symmetric_by_probe(L) == pinned.symmetric_by_probe(L)  # a fixed probe


class _Recording(PardisoSolver):
    def __init__(self):
        super().__init__()
        self.kinds = []

    def factorize(self, matrix, single=False):
        self.kinds.append(type(matrix).__name__)
        return super().factorize(matrix, single)


@needs_numba
@needs_pardiso
def test_factorize_free_takes_the_one_pass_route_after_the_first_and_solves_the_same(rng):
    """With a pattern memory the first factorization of a block takes the scipy path (it makes
    the reference pattern), the later ones the compiled pass; every solve is the extracted
    block's, in the mixed form and without it, and an unsymmetric matrix still goes the
    general way (LU)."""
    from needleplan.fem.condensed import CondensedParts

    L, C, w = _mixed_parts(rng, n=90, g=15)
    parts = CondensedParts(L, C, w)
    K = parts.matrix()
    solver = _Recording()
    memory = PatternMemory()
    may_be_free = np.ones(L.shape[0], dtype=bool)
    may_be_free[:3] = False  # the supports
    memory.expect_free(may_be_free)
    for _ in range(3):
        free = np.setdiff1d(np.arange(3, L.shape[0]), rng.choice(L.shape[0], 6, replace=False))
        b = rng.standard_normal(free.size)
        x = factorize_free(solver, K, free, parts=parts, memory=memory)(b)
        exact = np.linalg.solve(K.toarray()[np.ix_(free, free)], b)
        np.testing.assert_allclose(x, exact, rtol=1e-9, atol=1e-12)
    assert solver.kinds == ["csr_matrix", "SymmetricUpper", "SymmetricUpper"]
    solver.kinds.clear()
    plain = PatternMemory()
    plain.expect_free(may_be_free)
    for _ in range(2):
        free = np.arange(3, L.shape[0])
        b = rng.standard_normal(free.size)
        x = factorize_free(solver, L, free, memory=plain)(b)
        np.testing.assert_allclose(x, np.linalg.solve(L.toarray()[3:, 3:], b), rtol=1e-9)
    assert solver.kinds == ["csr_matrix", "SymmetricUpper"]
    solver.kinds.clear()
    unsymmetric = (L + sp.random(*L.shape, density=0.02, random_state=rng) * 0.1).tocsr()
    free = np.arange(3, L.shape[0])
    b = rng.standard_normal(free.size)
    x = factorize_free(solver, unsymmetric, free, memory=plain)(b)
    np.testing.assert_allclose(x, np.linalg.solve(unsymmetric.toarray()[3:, 3:], b), rtol=1e-9)
    assert solver.kinds == ["csr_matrix"]  # the probe sent it the general way
    # solvers without the upper-triangle input never see one
    spy = []

    class Spy(ScipySolver):
        def factorize(self, matrix, single=False):
            spy.append(type(matrix).__name__)
            return super().factorize(matrix, single)

    other = PatternMemory()
    for _ in range(2):
        factorize_free(Spy("rcm"), L, free, memory=other)(b)
    assert spy == ["csr_matrix", "csr_matrix"]


@needs_pardiso
@pytest.mark.parametrize("single", [False, True], ids=["double", "single"])
def test_pardiso_takes_a_symmetric_upper_matrix_as_the_whole_one(rng, single):
    """Pardiso factors a ``SymmetricUpper`` as it factors the whole matrix: the same
    solution and inertia (also for swap blocks, whose pivots need the 2x2 fallback), the same
    analysis handle for the same pattern, and the same refusal of a singular matrix; a
    solver that does not take the upper triangle gets the whole matrix back from it."""
    from needleplan.errors import SolverError

    m = 40
    swap = sp.block_diag([sp.csr_matrix([[0.0, 1.0], [1.0, 0.0]])] * m, format="csr")
    swap = (swap + 0.0 * sp.eye(2 * m)).tocsr()  # every diagonal stored
    L, _, _ = _mixed_parts(rng, n=2 * m, g=1)
    tol = 1e-5 if single else 1e-10
    for A in (L, swap, (swap + sp.diags(np.full(2 * m, 3.0))).tocsr()):
        U = _upper_triangle(A)
        U = sp.csr_matrix(
            (U.data, U.indices.astype(np.int32), U.indptr.astype(np.int32)), shape=U.shape
        )
        solver = PardisoSolver(threads=1)
        b = rng.standard_normal(A.shape[0])
        whole = solver.factorize(A, single=single)
        x_whole, neg = whole(b), whole.negative_eigenvalues
        del whole  # its handle (and analysis) goes back to the solver
        gc.collect()
        upper = solver.factorize(pinned.SymmetricUpper(U, pattern_key(U)), single=single)
        assert solver.analyses == 1  # one pattern, one key: the same analysis
        assert upper.negative_eigenvalues == neg
        assert neg == int(np.sum(np.linalg.eigvalsh(A.toarray()) < 0))
        for x in (x_whole, upper(b)):
            assert np.linalg.norm(A @ x - b) <= tol * np.linalg.norm(b)
        general = ScipySolver("rcm").factorize(pinned.SymmetricUpper(U, pattern_key(U)).full())
        np.testing.assert_allclose(general(b), np.linalg.solve(A.toarray(), b), atol=1e-9)
    singular = swap.tolil()
    singular[0, 1] = singular[1, 0] = 0.0
    U = _upper_triangle(singular.tocsr())
    with pytest.raises(SolverError, match="singular"):
        PardisoSolver(threads=1).factorize(pinned.SymmetricUpper(U, pattern_key(U)))
