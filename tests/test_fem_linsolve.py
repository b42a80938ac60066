"""Linear solvers as values: every solver against dense numpy, inertia, reuse, fallbacks."""

import gc
import pickle

import numpy as np
import pytest
import scipy.sparse as sp

import needleplan as npl
from needleplan.errors import SolverError
from needleplan.fem import linsolve
from needleplan.fem import pardiso as pardiso_mod
from needleplan.fem.linsolve import (
    AutoSolver,
    Factor,
    LinearSolver,
    ScipySolver,
    available_linear_solvers,
    factorize,
    get_linear_solver,
)
from needleplan.fem.ordering import fill_reducing_permutation, have_metis
from needleplan.fem.pardiso import PardisoSolver, pardiso_available
from needleplan.mesh.phantom import box_with_ellipsoid

needs_pardiso = pytest.mark.skipif(not pardiso_available(), reason="pypardiso not installed")
needs_metis = pytest.mark.skipif(not have_metis(), reason="pymetis not installed")


def laplacian_3d(k: int, shift: float = 0.0) -> sp.csr_matrix:
    """7-point Laplacian of a k^3 grid (SPD), minus shift * I."""
    d = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(k, k))
    eye = sp.eye(k)
    L = sp.kron(sp.kron(d, eye), eye) + sp.kron(sp.kron(eye, d), eye)
    L = L + sp.kron(eye, sp.kron(eye, d))
    return (L - shift * sp.eye(k**3)).tocsr()


def solvers():
    out = [ScipySolver(o) for o in ("rcm", "mmd", "colamd")]
    out.append(pytest.param(ScipySolver("metis"), marks=needs_metis))
    out.append(pytest.param(PardisoSolver(), marks=needs_pardiso))
    return out


@pytest.mark.parametrize("solver", solvers(), ids=repr)
def test_solvers_agree_with_dense_numpy(solver, rng):
    for shift in (0.0, 3.1):  # positive definite, then indefinite (no eigenvalue is 3.1)
        A = laplacian_3d(5, shift)
        dense = A.toarray()
        b = rng.standard_normal((A.shape[0], 2))
        f = solver.factorize(A)
        np.testing.assert_allclose(f(b), np.linalg.solve(dense, b), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(f(b[:, 0]), np.linalg.solve(dense, b[:, 0]), atol=1e-9)
        neg = f.negative_eigenvalues if isinstance(f, Factor) else None
        if neg is not None:  # the inertia, where the factorization reports it, is exact
            assert neg == int(np.sum(np.linalg.eigvalsh(dense) < 0))
        if shift > 0 and isinstance(solver, PardisoSolver):
            assert neg is not None and neg > 0


def single_solvers():
    out = [ScipySolver(o) for o in ("rcm", "mmd")]
    out.append(pytest.param(ScipySolver("metis"), marks=needs_metis))
    out.append(pytest.param(PardisoSolver(), marks=needs_pardiso))
    return out


@pytest.mark.parametrize("solver", single_solvers(), ids=repr)
def test_single_precision_factors_solve_to_float32_accuracy(solver, rng):
    """A float32 factor solves to about 1e-5 relative (far from double round-off, far better
    than a preconditioner needs), takes and returns float64, and has the same inertia."""
    for shift in (0.0, 3.1):
        A = laplacian_3d(6, shift)
        dense = A.toarray()
        b = rng.standard_normal((A.shape[0], 2))
        exact = np.linalg.solve(dense, b)
        f = solver.factorize(A, single=True)
        assert isinstance(f, Factor) and f.single
        x = f(b)
        assert x.dtype == np.float64 and f(b[:, 0]).dtype == np.float64
        err = np.abs(x - exact).max() / np.abs(exact).max()
        assert 1e-12 < err < 1e-4  # float32 accuracy: not round-off of double, nor worse
        assert f.negative_eigenvalues == solver.factorize(A).negative_eigenvalues
        assert not solver.factorize(A).single


def test_single_precision_through_the_free_block_and_the_mixed_form(rng):
    """``factorize_free(single=True)``: float32 through the pinned block and the Schur factor
    of the mixed form; a solver without single precision gives its double factor."""
    from needleplan.fem.condensed import CondensedParts
    from needleplan.fem.linsolve import PatternMemory, factorize_free, supports_single_precision

    Lm = laplacian_3d(5, 0.0)
    n = Lm.shape[0]
    C = sp.random(10, n, density=0.05, random_state=3, format="csr")
    w = rng.uniform(0.5, 2.0, 10)
    parts = CondensedParts(Lm, C, w)
    K = parts.matrix()
    free = np.sort(rng.choice(n, 100, replace=False))
    block = K.toarray()[np.ix_(free, free)]
    b = rng.standard_normal(free.size)
    exact = np.linalg.solve(block, b)
    dense = linsolve.FunctionSolver(lambda m: np.linalg.inv(m.toarray()).__matmul__)
    assert not supports_single_precision(dense) and supports_single_precision("scipy")
    for solver, single in ((ScipySolver("mmd"), True), ("scipy", True), (dense, False)):
        f = factorize_free(solver, K, free, parts, single=True, memory=PatternMemory())
        assert bool(getattr(f, "single", False)) == single
        err = np.abs(f(b) - exact).max() / np.abs(exact).max()
        assert err < (1e-4 if single else 1e-10)


def test_symmetric_superlu_reports_the_inertia():
    A = laplacian_3d(5, 2.7)
    f = ScipySolver("mmd").factorize(A)
    assert f.negative_eigenvalues == int(np.sum(np.linalg.eigvalsh(A.toarray()) < 0)) > 0


@pytest.mark.parametrize("solver", solvers(), ids=repr)
def test_singular_matrix_raises_solver_error(solver):
    A = laplacian_3d(3).tolil()
    A[4, :] = 0.0
    A[:, 4] = 0.0
    A[4, 4] = 0.0
    with pytest.raises(SolverError, match="singular"):
        solver.factorize(A.tocsr())


@pytest.mark.parametrize("method", ["rcm", pytest.param("metis", marks=needs_metis)])
def test_orderings_are_permutations_that_reduce_fill(method):
    import scipy.sparse.linalg as spla

    mesh = box_with_ellipsoid(element_size_mm=20.0)
    asm = npl.fem.Assembler(mesh.nodes, mesh.tets, npl.NeoHookean(lam=1.0, mu=0.1))
    K = asm.force_and_tangent(np.zeros(mesh.nodes.size))[1] + sp.eye(mesh.nodes.size)
    p = fill_reducing_permutation(K, method)
    np.testing.assert_array_equal(np.sort(p), np.arange(K.shape[0]))
    # against a random symmetric order (the mesh's own numbering is already banded)
    q = np.random.default_rng(1).permutation(K.shape[0])
    Kq = K[q][:, q].tocsc()
    opts = {"permc_spec": "NATURAL", "diag_pivot_thresh": 0.0, "options": {"SymmetricMode": True}}
    fill_random = spla.splu(Kq, **opts).L.nnz
    pq = fill_reducing_permutation(Kq, method)
    assert spla.splu(Kq[pq][:, pq].tocsc(), **opts).L.nnz < 0.7 * fill_random


def test_scipy_ordering_is_computed_once_per_pattern(rng):
    s = ScipySolver("rcm")
    A = laplacian_3d(4)
    b = rng.standard_normal(A.shape[0])
    x1 = s.factorize(A)(b)
    x2 = s.factorize(2.0 * A)(b)  # same pattern, other values: ordering reused, answer new
    assert len(s._cache) == 1
    np.testing.assert_allclose(x2, 0.5 * x1, rtol=1e-12)
    s.factorize(laplacian_3d(3))
    assert len(s._cache) == 2


@needs_pardiso
def test_pardiso_reuses_the_analysis_and_keeps_live_factors_apart(rng):
    s = PardisoSolver(keep_idle=1)
    A = laplacian_3d(5)
    b = rng.standard_normal(A.shape[0])
    f1 = s.factorize(A)
    f2 = s.factorize(3.0 * A)  # f1 is alive: its own handle, its own analysis
    assert s.analyses == 2
    np.testing.assert_allclose(f1(b), 3.0 * f2(b), rtol=1e-10)
    del f1
    gc.collect()
    f3 = s.factorize(2.0 * A)  # f1's handle is idle with the same pattern: no new analysis
    assert s.analyses == 2
    np.testing.assert_allclose(2.0 * f3(b), 3.0 * f2(b), rtol=1e-10)
    del f2, f3
    gc.collect()
    # dropped factorizations free their numeric factors; at most keep_idle handles stay
    assert len(s._idle) == 1 and not s._idle[0].factored
    s.release()
    assert not s._idle


@needs_pardiso
@pytest.mark.parametrize("single", [False, True], ids=["double", "single"])
def test_pardiso_gives_the_same_bits_on_one_thread_or_two(rng, single):
    """Reproducibility mode (from ``threaded_from_dofs`` unknowns): the factor and the
    solutions do not depend on the number of MKL threads (without it, two threads give other
    bits than one, and vary from run to run)."""
    A = laplacian_3d(22, shift=0.5)  # 10 648 unknowns, indefinite: 2x2 pivots
    b = rng.standard_normal(A.shape[0])
    x = {}
    for threads in (1, 2, 2):
        solver = PardisoSolver(threads=threads, threaded_from_dofs=5000)
        x.setdefault(threads, []).append(solver.factorize(A, single=single)(b))
    np.testing.assert_array_equal(x[1][0], x[2][0])
    np.testing.assert_array_equal(x[2][0], x[2][1])
    scale = abs(A).max() * np.abs(x[1][0]).max()
    assert np.abs(A @ x[1][0] - b).max() <= (1e-4 if single else 1e-10) * scale


@needs_pardiso
def test_pardiso_factors_unsymmetric_matrices_as_general(rng):
    A = laplacian_3d(4) + sp.triu(laplacian_3d(4), 1) * 0.3
    b = rng.standard_normal(A.shape[0])
    f = PardisoSolver().factorize(A.tocsr())
    assert f.negative_eigenvalues is None
    np.testing.assert_allclose(A @ f(b), b, atol=1e-10)


def test_solver_objects_pass_through_newton_and_pickle(rng):
    mesh = box_with_ellipsoid(element_size_mm=20.0)
    bottom = np.asarray(mesh.node_sets["bottom"])
    top = np.flatnonzero(mesh.nodes[:, 2] >= mesh.nodes[:, 2].max() - 1e-9)
    nodes = np.r_[bottom, top]
    vals = np.zeros((nodes.size, 3))
    vals[bottom.size :, 2] = -3.0
    mat = npl.NeoHookean(lam=0.5, mu=0.05)
    calls = []

    class Counting:
        def __init__(self):
            self.inner = ScipySolver("rcm")

        def factorize(self, matrix):
            calls.append(matrix.shape[0])
            return self.inner.factorize(matrix)

    assert isinstance(Counting(), LinearSolver)
    counting = npl.NewtonOptions(linear_solver=Counting())
    a = npl.solve_static(mesh, mat, nodes, vals, options=counting)
    b = npl.solve_static(mesh, mat, nodes, vals, options=npl.NewtonOptions(linear_solver="scipy"))
    assert calls and a.iterations == len(calls)
    np.testing.assert_allclose(a.displacement, b.displacement, atol=1e-9)
    opt = pickle.loads(pickle.dumps(npl.NewtonOptions(linear_solver=ScipySolver("rcm"))))
    assert isinstance(opt.linear_solver, ScipySolver) and opt.linear_solver.ordering == "rcm"
    p = pickle.loads(pickle.dumps(PardisoSolver(keep_idle=3)))
    assert p.keep_idle == 3 and not p._idle


def test_registry_is_a_thin_layer_over_objects():
    assert isinstance(get_linear_solver("scipy"), ScipySolver)
    assert {"scipy", "auto"} <= set(available_linear_solvers())
    assert ("pardiso" in available_linear_solvers()) == pardiso_available()
    s = ScipySolver("colamd")
    assert get_linear_solver(s) is s
    with pytest.raises(ValueError, match="unknown linear solver"):
        factorize("nope", sp.eye(3, format="csr"))
    with pytest.raises(TypeError):
        get_linear_solver(42)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown ordering"):
        ScipySolver("amd")


def test_auto_is_pardiso_when_installed_else_scipy(monkeypatch):
    expected = PardisoSolver if pardiso_available() else ScipySolver
    assert isinstance(AutoSolver().chosen(), expected)
    monkeypatch.setattr(pardiso_mod, "pardiso_available", lambda: False)
    assert isinstance(AutoSolver().chosen(), ScipySolver)
    x = AutoSolver().factorize(laplacian_3d(3))(np.ones(27))
    np.testing.assert_allclose(laplacian_3d(3) @ x, np.ones(27), atol=1e-12)


def test_missing_pypardiso_gives_a_clear_message(monkeypatch):
    monkeypatch.setattr(pardiso_mod, "_LIB", None)
    monkeypatch.setattr(pardiso_mod, "_LIB_ERROR", "ImportError: No module named 'pypardiso'")
    assert not pardiso_available()
    assert "pardiso" not in available_linear_solvers()
    with pytest.raises(ImportError, match=r"needleplan\[fast\]"):
        PardisoSolver().factorize(laplacian_3d(3))
    assert linsolve.linear_solver_names() == sorted(linsolve._REGISTRY)


@needs_pardiso
def test_mkl_runtime_is_the_one_pypardiso_finds_without_its_search():
    """The library loaded is the file pypardiso's own search picks, and a process that loads
    it has not imported pypardiso (whose import alone searched site-packages recursively)."""
    import os
    import subprocess
    import sys

    import pypardiso

    ours = os.path.realpath(pardiso_mod._mkl_runtime()._name)
    theirs = os.path.realpath(pypardiso.PyPardisoSolver().libmkl._name)
    assert ours == theirs
    script = (
        "import sys; from needleplan.fem.pardiso import pardiso_available; "
        "assert pardiso_available(); print('pypardiso' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize(
    "solver",
    [ScipySolver("rcm"), "scipy", pytest.param("pardiso", marks=needs_pardiso), "dense"],
    ids=str,
)
def test_free_block_through_the_pinned_whole_matrix(solver, rng):
    from needleplan.fem.linsolve import PatternMemory, factorize_free, pattern_key, pinned_matrix

    if solver == "dense":
        solver = linsolve.FunctionSolver(lambda m: np.linalg.inv(m.toarray()).__matmul__)
    A = laplacian_3d(5, 2.2)
    free = np.sort(rng.choice(A.shape[0], 90, replace=False))
    block = A.toarray()[np.ix_(free, free)]
    b = rng.standard_normal((free.size, 2))
    f = factorize_free(solver, A, free, memory=PatternMemory())
    np.testing.assert_allclose(f(b), np.linalg.solve(block, b), atol=1e-9)
    neg = getattr(f, "negative_eigenvalues", None)
    if neg is not None:
        assert neg == int(np.sum(np.linalg.eigvalsh(block) < 0))
    # the pinned matrix keeps the whole pattern whatever the free set, also when an entry
    # cancels to zero and is dropped
    other = np.sort(rng.choice(A.shape[0], 60, replace=False))
    B = A.tolil()
    B[0, 1] = B[1, 0] = 0.0
    B = B.tocsr()
    B.eliminate_zeros()
    mem = PatternMemory()
    pairs = ((A, free), (A, other), (B, free))
    keys = {pattern_key(pinned_matrix(M, fr, mem)) for M, fr in pairs}
    assert len(keys) == 1 and mem.growths == 1
    # without a memory, the pattern is the matrix's own
    assert pattern_key(pinned_matrix(B, free)) != pattern_key(pinned_matrix(A, free))


def test_a_pattern_memory_keeps_the_union_of_the_patterns_and_each_matrix_values(rng):
    from needleplan.fem.linsolve import PatternMemory

    def entries(M):
        M = M.tocoo()
        return set(zip(M.row.tolist(), M.col.tolist(), strict=True))

    A = laplacian_3d(4, 1.0)
    B = A.tolil()
    B[0, 1] = B[1, 0] = 0.0  # dropped below
    B[0, 40] = B[40, 0] = -0.5  # new entries
    B = B.tocsr()
    B.eliminate_zeros()
    c = B.tocoo()  # and two explicit zeros
    B = sp.csr_matrix(
        (np.r_[c.data, 0.0, 0.0], (np.r_[c.row, 2, 50], np.r_[c.col, 50, 2])), shape=A.shape
    )
    assert (2, 50) in entries(B)
    mem = PatternMemory()
    first = mem.on_reference_pattern(A.copy())
    assert entries(first) == entries(A) and mem.growths == 1
    second = mem.on_reference_pattern(B.copy())
    union = entries(A) | entries(B) | {(2, 50), (50, 2)}
    assert entries(second) == union and mem.growths == 2
    np.testing.assert_array_equal(second.toarray(), B.toarray())
    third = mem.on_reference_pattern(A.copy())  # within the union: no growth
    assert entries(third) == union and mem.growths == 2
    np.testing.assert_array_equal(third.toarray(), A.toarray())
    assert second.has_canonical_format and third.has_canonical_format


def test_a_seeded_memory_has_the_seed_from_the_first_matrix_on(rng):
    """A seed (entries expected later, such as a needle's future couplings) joins every
    matrix factored through the memory, its leading block in a larger (mixed) one, with the
    values unchanged: a later matrix whose new entries lie within the seed does not grow the
    reference pattern (and is not analysed again)."""
    from needleplan.fem.linsolve import PatternMemory, factorize_free, pattern_key

    def entries(M):
        M = M.tocoo()
        return set(zip(M.row.tolist(), M.col.tolist(), strict=True))

    A = laplacian_3d(4, 1.0)  # 64 dofs
    n = A.shape[0]
    coupled = sp.csr_matrix(([-0.3, -0.3], ([5, 60], [60, 5])), shape=A.shape)
    later = (A + coupled).tocsr()  # a coupling that appears later
    seed = sp.csr_matrix(([1.0, 1.0, 1.0, 1.0], ([5, 60, 7, 9], [60, 5, 9, 7])), shape=A.shape)
    mem = PatternMemory()
    mem.seed(seed)
    seeded = mem.seeded(A.copy())
    assert entries(seeded) == entries(A) | entries(seed)
    np.testing.assert_array_equal(seeded.toarray(), A.toarray())
    mixed = sp.bmat([[A, None], [None, sp.identity(3)]], format="csr")  # 3 more unknowns
    seeded_mixed = mem.seeded(mixed)
    assert entries(seeded_mixed) == entries(mixed) | entries(seed)
    np.testing.assert_array_equal(seeded_mixed.toarray(), mixed.toarray())
    assert entries(mem.seeded(A[:10, :10].tocsr())) == entries(A[:10, :10])  # smaller: alone

    seen = []

    class Spy(ScipySolver):
        def factorize(self, matrix, single=False):
            seen.append(pattern_key(sp.csr_matrix(matrix)))
            return super().factorize(matrix, single)

    free = np.arange(3, n)
    for M in (A, later):
        for memory in (mem, PatternMemory()):
            b = rng.standard_normal(free.size)
            x = factorize_free(Spy("rcm"), M, free, memory=memory)(b)
            np.testing.assert_allclose(x, np.linalg.solve(M.toarray()[np.ix_(free, free)], b))
    # the seeded memory factored both on one pattern, an unseeded one had to grow
    assert seen[0] == seen[2] and seen[1] != seen[3]
    assert mem.growths == 1
    with pytest.raises(ValueError, match="square"):
        mem.seed(sp.csr_matrix((3, 4)))


def test_seeds_add_up_and_expected_free_dofs_keep_the_block(rng):
    """Two seeds store the union of their entries; dofs named by ``expect_free`` sit in the
    factored block (pinned) from the first factorization, so one freed later neither grows the
    block nor changes its pattern; every solve is the extracted block's."""
    from needleplan.fem.linsolve import PatternMemory, factorize_free, pattern_key

    A = laplacian_3d(4, 1.0)  # 64 dofs
    n = A.shape[0]
    one = sp.csr_matrix(([1.0, 1.0], ([5, 60], [60, 5])), shape=A.shape)
    two = sp.csr_matrix(([1.0, 1.0], ([7, 9], [9, 7])), shape=A.shape)
    mem = PatternMemory()
    mem.seed(one)
    mem.seed(two)
    assert set(zip(*mem.expected.nonzero(), strict=True)) == {(5, 60), (60, 5), (7, 9), (9, 7)}
    with pytest.raises(ValueError, match="cannot join"):
        mem.seed(sp.identity(3, format="csr"))

    seen = []

    class Spy(ScipySolver):
        def factorize(self, matrix, single=False):
            seen.append((matrix.shape, pattern_key(sp.csr_matrix(matrix))))
            return super().factorize(matrix, single)

    supports = np.arange(3)  # never free
    may_be_free = np.ones(n, dtype=bool)
    may_be_free[supports] = False
    for expect in (True, False):
        memory = PatternMemory()
        if expect:
            memory.expect_free(may_be_free)
        for later_freed in (False, True):  # dof 10 prescribed first, freed afterwards
            free = np.setdiff1d(np.arange(3, n), [] if later_freed else [10])
            b = rng.standard_normal(free.size)
            x = factorize_free(Spy("rcm"), A, free, memory=memory)(b)
            np.testing.assert_allclose(x, np.linalg.solve(A.toarray()[np.ix_(free, free)], b))
    # expected: both factorizations on the 61-dof block; without: 60 dofs, then 61
    assert [shape for shape, _ in seen] == [(61, 61), (61, 61), (60, 60), (61, 61)]
    assert seen[0][1] == seen[1][1]


def test_auto_hands_its_solver_every_free_block_on_one_pattern(rng):
    """``"auto"`` (the default) reuses analyses as the solver it resolves to: every free set
    reaches that solver as the pinned whole matrix, one pattern (before, AutoSolver hid the
    chosen solver's ``pattern_reuse`` and every needle step's free set was analysed anew)."""
    from needleplan.fem.linsolve import PatternMemory, factorize_free, pattern_key, reuses_patterns

    seen = []

    class Spy(ScipySolver):
        def factorize(self, matrix, single=False):
            seen.append(pattern_key(sp.csr_matrix(matrix)))
            return super().factorize(matrix, single)

    auto = AutoSolver()
    auto._chosen = Spy("rcm")
    assert reuses_patterns(auto) and reuses_patterns("auto")
    A = laplacian_3d(5, 2.2)
    free_sets = [np.arange(3, A.shape[0])]  # dofs 0-2 held (a support), then the needle's
    free_sets += [np.sort(rng.choice(free_sets[0], k, replace=False)) for k in (90, 70)]
    mem = PatternMemory()
    for free in free_sets:
        b = rng.standard_normal(free.size)
        x = factorize_free(auto, A, free, memory=mem)(b)
        np.testing.assert_allclose(x, np.linalg.solve(A.toarray()[np.ix_(free, free)], b))
    assert len(seen) == 3 and len(set(seen)) == 1


@needs_pardiso
def test_dropped_free_block_factor_is_released_at_once(rng):
    from needleplan.fem.linsolve import PatternMemory, factorize_free

    mem = PatternMemory()
    s = PardisoSolver(keep_idle=1)
    A = laplacian_3d(4)
    f = factorize_free(s, A, np.arange(3, 64), memory=mem)  # dofs 0-2 held, like a support
    assert not s._idle
    del f  # no gc.collect(): no reference cycle keeps the MKL factor alive
    assert len(s._idle) == 1 and not s._idle[0].factored
    # another free set within the first (the needle holds more dofs): same pattern
    free = np.arange(20, 64)
    f = factorize_free(s, 2.0 * A, free, memory=mem)
    assert s.analyses == 1 and s.factorizations == 2
    b = rng.standard_normal(free.size)
    np.testing.assert_allclose(f(b), np.linalg.solve(2.0 * A.toarray()[20:, 20:], b), atol=1e-10)


@pytest.mark.parametrize("first", ["needleplan.fem.pardiso", "needleplan.fem.linsolve"])
def test_every_builtin_solver_is_registered_whichever_module_is_imported_first(first):
    import subprocess
    import sys

    code = (
        f"import {first}\n"
        "from needleplan.fem.linsolve import get_linear_solver, linear_solver_names\n"
        "print(linear_solver_names(), type(get_linear_solver('pardiso')).__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['auto', 'pardiso', 'scipy'] PardisoSolver"


def test_a_free_block_factor_computes_the_inertia_only_when_asked():
    """SuperLU's inertia copies U (20 ms a factorization on the band mesh): the free-block
    factor must not ask for it before its caller does."""
    calls = []
    inner = linsolve.Factor(lambda b: 2.0 * b, 5, lambda: calls.append(1) or 0)
    f = linsolve._FreeBlockFactor(inner, 5, np.arange(3))
    np.testing.assert_array_equal(f(np.ones(3)), 2.0 * np.ones(3))
    assert not calls
    assert f.negative_eigenvalues == 0 and calls == [1]
    assert linsolve._FreeBlockFactor(lambda b: b, 5, np.arange(3)).negative_eigenvalues is None


def test_superlu_flop_counts_match_closed_forms():
    """``lu_costs`` on factors whose fill is known: a tridiagonal matrix (no fill: one entry
    below and one right of each pivot, 3 flops per pivot) and an arrow pointing up-left
    (its dense first row and column fill the whole matrix: pivot k of n has m = n-1-k
    entries each way, m + 2 m^2 flops)."""
    import scipy.sparse.linalg as spla

    n = 12
    tri = sp.diags([-np.ones(n - 1), 4.0 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1], format="csc")
    lu = spla.splu(tri, permc_spec="NATURAL", diag_pivot_thresh=0.0)
    flops, solve = linsolve.lu_costs(lu)
    assert flops == 3.0 * (n - 1)
    assert solve == 2.0 * (3 * n - 2)  # L and U: 2n - 1 entries each, the unit diagonal once
    arrow = sp.lil_matrix((n, n))
    arrow.setdiag(float(n))
    arrow[0, :] = 1.0
    arrow[:, 0] = 1.0
    arrow[0, 0] = float(n)
    lu = spla.splu(sp.csc_matrix(arrow), permc_spec="NATURAL", diag_pivot_thresh=0.0)
    flops, solve = linsolve.lu_costs(lu)
    m = np.arange(n, dtype=float)
    assert flops == float((m + 2 * m**2).sum())
    assert solve == 2.0 * n * n  # dense L and U: n (n + 1) / 2 entries each, minus n
    # the factor the scipy solver returns reports the same counts, lazily
    f = ScipySolver(ordering="rcm").factorize(tri)
    assert f.costs == (3.0 * (n - 1), 2.0 * (3 * n - 2))


@needs_pardiso
def test_pardiso_reports_the_costs_of_a_dense_factor(rng):
    """A dense SPD matrix cannot fill in: the factorization takes about n^3 / 3 flops
    (Cholesky's count; Pardiso reports whole Mflops), and a solve reads L forward and
    backward, 4 flops per stored entry: at least L's n (n + 1) / 2 entries, at most n^2
    (Pardiso stores its supernodes with some padding)."""
    n = 400
    B = rng.standard_normal((n, n))
    A = sp.csr_matrix(B @ B.T + n * np.eye(n))
    for single in (False, True):
        flops, solve = PardisoSolver(threads=1).factorize(A, single=single).costs
        assert 0.8 <= flops / (n**3 / 3.0) <= 1.5
        assert 4.0 * n * (n + 1) / 2 <= solve <= 4.0 * n * n
    # below a Mflop the count is 0: no costs, and the Newton solver keeps its old rule
    small = sp.csr_matrix(np.eye(20) * 2.0)
    assert PardisoSolver(threads=1).factorize(small).costs is None


@needs_pardiso
def test_pardiso_single_precision_takes_1x1_pivots_and_falls_back_to_2x2(rng):
    """Symmetric single-precision factors use diagonal (1x1) pivots: an SPD Laplacian solves
    to float32 accuracy with them. Swap blocks ``[[0, 1], [1, 0]]`` have no usable diagonal
    pivot: the factorization is redone with Bunch-Kaufman's 2x2 pivots and solves them, with
    the right inertia (one negative eigenvalue per block). The fallback is per factorization:
    an SPD matrix of the same pattern on the same (reused) handle takes 1x1 pivots again."""
    s = PardisoSolver(threads=1, keep_idle=2)
    A = laplacian_3d(6)
    b = rng.standard_normal(A.shape[0])
    f = s.factorize(A, single=True)
    assert f._solve.h.iparm[20] == 0 and f.negative_eigenvalues == 0
    assert np.linalg.norm(A @ f(b) - b) <= 1e-5 * np.linalg.norm(b)
    m = 150
    swap = sp.block_diag([sp.csr_matrix([[0.0, 1.0], [1.0, 0.0]])] * m, format="csr")
    swap = (swap + 0.0 * sp.eye(2 * m)).tocsr()  # diagonal stored (as zeros)
    b = rng.standard_normal(2 * m)
    f = s.factorize(swap, single=True)
    assert f._solve.h.iparm[20] == 1
    assert f.negative_eigenvalues == m
    assert np.linalg.norm(swap @ f(b) - b) <= 1e-5 * np.linalg.norm(b)
    handle = f._solve.h
    del f
    gc.collect()
    spd = swap + sp.diags(np.full(2 * m, 2.0))  # [[2, 1], [1, 2]] blocks: the same pattern
    f = s.factorize(spd.tocsr(), single=True)
    assert f._solve.h is handle and f._solve.h.iparm[20] == 0 and f.negative_eigenvalues == 0
    assert np.linalg.norm(spd @ f(b) - b) <= 1e-5 * np.linalg.norm(b)
