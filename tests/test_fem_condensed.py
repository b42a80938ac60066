"""The mixed (one-ring) form of the nodal-volume tangent: same solves, same inertia, same run."""

import pickle

import numpy as np
import pytest
import scipy.sparse as sp

from needleplan.fem import linsolve
from needleplan.fem.augmented import AugmentedAssembler
from needleplan.fem.condensed import (
    CondensedParts,
    attach_parts,
    condensed_parts,
    is_summed,
    summed_matrix,
    tangent_operator,
)
from needleplan.fem.constraints import NodalConstraints
from needleplan.fem.linsolve import FunctionSolver, PatternMemory, ScipySolver, factorize_free
from needleplan.fem.materials import NeoHookean
from needleplan.fem.memo import LastEvaluation
from needleplan.fem.newton import NewtonOptions, solve_equilibrium
from needleplan.fem.nodal_volume import NodalVolumeAssembler
from needleplan.fem.pardiso import PardisoSolver, pardiso_available
from needleplan.mesh.phantom import box_with_ellipsoid

needs_pardiso = pytest.mark.skipif(not pardiso_available(), reason="pypardiso not installed")


@pytest.fixture(scope="module")
def block():
    mesh = box_with_ellipsoid(
        size_mm=(40.0, 30.0, 30.0),
        centre_mm=(20.0, 15.0, 15.0),
        semi_axes_mm=(10.0, 8.0, 8.0),
        element_size_mm=6.0,
    )
    lam = np.where(mesh.regions == 1, 0.98, 0.33)
    mu = np.where(mesh.regions == 1, 0.0201, 0.0067)
    asm = NodalVolumeAssembler(mesh.nodes, mesh.tets, NeoHookean(lam=lam, mu=mu))
    return mesh, asm


def deformed_tangent(asm, seed=0, scale=0.3):
    u = np.random.default_rng(seed).normal(scale=scale, size=asm.n_dofs)
    return asm.force_and_tangent(u)


def test_the_parts_sum_to_the_assembled_tangent(block):
    _, asm = block
    _, K = deformed_tangent(asm)
    parts = condensed_parts(K)
    assert parts is not None and parts.weights.size == asm.n_groups
    scale = abs(K).max()
    assert abs(parts.matrix() - K).max() <= 1e-13 * scale
    # the local part has the one-ring pattern of plain tets, the sum two rings
    from needleplan.fem.assembly import Assembler

    one_ring = Assembler(asm.reference_nodes, asm.tets, asm.material).force_and_tangent(
        np.zeros(asm.n_dofs)
    )[1]
    assert parts.local.nnz <= one_ring.nnz < 0.5 * K.nnz


def test_an_unsummed_tangent_is_the_one_ring_part_and_stands_for_the_whole(block, rng):
    _, asm = block
    u = np.random.default_rng(0).normal(scale=0.3, size=asm.n_dofs)
    f, K = asm.force_and_tangent(u)
    g, L = asm.force_and_tangent(u, summed=False)
    np.testing.assert_array_equal(f, g)
    assert is_summed(K) and not is_summed(L)
    local = condensed_parts(L).local  # L itself, as a twin on the same arrays (no cycle)
    assert local is not L and np.shares_memory(local.data, L.data)
    np.testing.assert_array_equal(local.indices, L.indices)
    assert L.nnz < 0.5 * K.nnz
    scale = abs(K).max()
    assert abs(summed_matrix(L) - K).max() <= 1e-13 * scale
    x = rng.standard_normal(asm.n_dofs)
    np.testing.assert_allclose(tangent_operator(L)(x), K @ x, rtol=0, atol=1e-12 * scale * 10)
    np.testing.assert_array_equal(tangent_operator(K)(x), K @ x)
    rows, cols = np.arange(5, asm.n_dofs, 2), np.array([0, 1, 2, 40, 41])
    block_ = condensed_parts(L).block(rows, cols)
    assert abs(block_ - K[rows][:, cols]).max() <= 1e-13 * scale
    # the springs wrapper keeps it unsummed and adds to the local part
    A = sp.identity(asm.n_dofs, format="csr") * 0.5
    _, LA = AugmentedAssembler(asm, A, np.zeros(asm.n_dofs)).force_and_tangent(u, summed=False)
    assert not is_summed(LA)
    assert abs(summed_matrix(LA) - (K + A)).max() <= 1e-13 * scale


def test_the_memory_serves_an_unsummed_request_but_not_the_reverse(block):
    _, asm = block
    calls = []

    class Counting:
        condensed_tangent = True

        def force_and_tangent(self, u, summed=True):
            calls.append(summed)
            return asm.force_and_tangent(u, summed=summed)

    memo = LastEvaluation(Counting())
    u = np.zeros(asm.n_dofs)
    _, L = memo.force_and_tangent(u, summed=False)
    _, K = memo.force_and_tangent(u)  # an unsummed memory cannot answer a summed request
    assert is_summed(K) and calls == [False, True]
    _, K2 = memo.force_and_tangent(u, summed=False)  # a summed one answers both
    assert K2 is K and calls == [False, True]


def test_plain_tets_carry_no_parts(block):
    mesh, asm = block
    beta1 = NodalVolumeAssembler(mesh.nodes, mesh.tets, asm.material, stabilization=1.0)
    assert condensed_parts(deformed_tangent(beta1)[1]) is None


def test_parts_follow_added_springs_and_a_change_of_frame(block, rng):
    _, asm = block
    n = asm.n_dofs
    A = sp.random(n, n, density=2e-3, random_state=1)
    A = (A @ A.T).tocsr()  # symmetric positive semi-definite springs
    f, K = AugmentedAssembler(asm, A, np.zeros(n)).force_and_tangent(
        np.random.default_rng(0).normal(scale=0.3, size=n)
    )
    parts = condensed_parts(K)
    assert abs(parts.matrix() - K).max() <= 1e-13 * abs(K).max()
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    T = sp.block_diag([Q] * (n // 3), format="csr")
    moved = parts.transformed(T)
    assert abs(moved.matrix() - T.T @ K @ T).max() <= 1e-12 * abs(K).max()


def solvers():
    return [
        ScipySolver("rcm", mixed_form=True),
        ScipySolver("mmd", mixed_form=True),
        pytest.param(PardisoSolver(), marks=needs_pardiso),
    ]


@pytest.mark.parametrize("solver", solvers(), ids=repr)
@pytest.mark.parametrize("shift", [0.0, 1.0])
def test_the_mixed_factor_solves_the_condensed_block_and_knows_its_inertia(
    block, rng, solver, shift
):
    mesh, asm = block
    _, K = deformed_tangent(asm)
    parts = condensed_parts(K)
    n = asm.n_dofs
    if shift:  # make the block indefinite: the inertia must be K's, not the mixed matrix's
        S = shift * float(np.median(K.diagonal())) * sp.eye(n, format="csr")
        parts = parts.plus(-S)
        K = (K - S).tocsr()
    free = np.flatnonzero(np.repeat(mesh.nodes[:, 2] > 1e-9, 3))  # bottom held
    b = rng.standard_normal((free.size, 2))
    dense = K.toarray()[np.ix_(free, free)]
    f = factorize_free(solver, K, free, parts, memory=PatternMemory())
    assert isinstance(f, linsolve._SchurFactor)
    x = f(b)
    assert np.linalg.norm(dense @ x - b) <= 1e-9 * np.linalg.norm(b)
    neg = f.negative_eigenvalues
    if neg is not None:
        assert neg == int(np.sum(np.linalg.eigvalsh(dense) < 0))
    if shift:
        assert int(np.sum(np.linalg.eigvalsh(dense) < 0)) > 0


def test_solvers_that_do_not_ask_for_it_never_see_the_mixed_matrix(block, rng):
    mesh, asm = block
    _, K = deformed_tangent(asm)
    seen = []

    def chol_like(M):
        seen.append(M.shape[0])
        return np.linalg.inv(M.toarray()).__matmul__

    free = np.arange(30, asm.n_dofs)
    for s in (FunctionSolver(chol_like), ScipySolver("mmd", mixed_form=False)):
        f = factorize_free(s, K, free, condensed_parts(K))
        b = rng.standard_normal(free.size)
        np.testing.assert_allclose(f(b), np.linalg.solve(K.toarray()[30:, 30:], b), rtol=1e-8)
    assert seen == [free.size]
    assert ScipySolver("mmd").prefers_mixed_form and not ScipySolver("rcm").prefers_mixed_form
    assert ScipySolver("rcm", mixed_form=True).prefers_mixed_form


def test_solver_choice_survives_pickling():
    s = pickle.loads(pickle.dumps(ScipySolver("rcm", mixed_form=True)))
    assert s.prefers_mixed_form and s.ordering == "rcm"
    p = pickle.loads(pickle.dumps(PardisoSolver(mixed_form=False)))
    assert not p.prefers_mixed_form


def test_attach_rejects_inconsistent_parts():
    L = sp.eye(6, format="csr")
    C = sp.csr_matrix(np.ones((2, 6)))
    with pytest.raises(ValueError, match="positive"):
        CondensedParts(L, C, np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match=r"\(n, n\)"):
        CondensedParts(L, sp.csr_matrix(np.ones((2, 5))), np.ones(2))
    K = attach_parts(sp.eye(6, format="csr"), CondensedParts(L, C, np.ones(2)))
    assert condensed_parts(K) is not None and condensed_parts(K.copy()) is None


@pytest.mark.parametrize("krylov", [False, True], ids=["modified-newton", "newton-krylov"])
def test_an_equilibrium_is_the_same_through_either_form(block, monkeypatch, krylov):
    """A nonlinear solve (bottom held, top pushed down 3 mm in frames turned about z, so the
    parts go through the change of frame): both forms reach the same state in the same Newton
    iterations, to the solver's tolerance; the mixed run never sums the coupling."""
    mesh, asm = block
    z = mesh.nodes[:, 2]
    bottom = np.flatnonzero(z <= 1e-9)
    top = np.flatnonzero(z >= z.max() - 1e-9)
    nodes = np.r_[bottom, top]
    mask = np.zeros((nodes.size, 3), dtype=bool)
    mask[: bottom.size] = True
    mask[bottom.size :, 2] = True
    values = np.zeros((nodes.size, 3))
    values[bottom.size :, 2] = -3.0
    a = np.radians(30.0)
    turn = np.array([[np.cos(a), np.sin(a), 0.0], [-np.sin(a), np.cos(a), 0.0], [0, 0, 1.0]])
    frames = np.repeat(np.eye(3)[None], nodes.size, axis=0)
    frames[bottom.size :] = turn
    c = NodalConstraints(nodes, frames, mask, values)
    made = []

    class Counting(linsolve._SchurFactor):
        def __init__(self, *args):
            made.append(args[1:])
            super().__init__(*args)

    monkeypatch.setattr(linsolve, "_SchurFactor", Counting)
    out = {}
    for mixed in (False, True):
        opt = NewtonOptions(
            rtol=1e-10,
            linear_solver=ScipySolver("rcm", mixed_form=mixed),
            reuse_factorization=True,
            krylov_iterations=30 if krylov else 0,
        )
        out[mixed] = solve_equilibrium(asm, c, options=opt)
    a, b = out[False], out[True]
    assert len(made) == b.factorizations > 0  # every factorization of the mixed run was mixed
    if krylov:  # the tangents of a Krylov run: summed for the condensed solver only
        assert is_summed(a.tangent) and not is_summed(b.tangent)
        assert b.krylov_iterations > 0 and b.factorizations < b.iterations
    assert a.iterations == b.iterations
    np.testing.assert_allclose(b.displacement, a.displacement, atol=1e-7 if krylov else 1e-9)
    assert abs(a.displacement[top, 2]).max() == pytest.approx(3.0)


def test_tangents_do_not_refer_to_themselves():
    """A tangent that carries its condensed parts (unsummed: the parts' local matrix is the
    tangent itself) is freed as soon as it is dropped, without the cyclic garbage collector: a
    reference cycle kept every Krylov iteration's tangent alive until a collection (+1.2 GiB
    on the 50k-node phantom)."""
    import gc
    import weakref

    import scipy.sparse as sp

    from needleplan.fem.augmented import AugmentedAssembler
    from needleplan.fem.materials import NeoHookean
    from needleplan.fem.nodal_volume import NodalVolumeAssembler
    from needleplan.mesh import box_with_ellipsoid

    mesh = box_with_ellipsoid(element_size_mm=15.0)
    asm = NodalVolumeAssembler(mesh.nodes, mesh.tets, NeoHookean(lam=0.3, mu=0.02))
    springs = AugmentedAssembler(
        asm, 0.1 * sp.identity(asm.n_dofs, format="csr"), np.zeros(asm.n_dofs)
    )
    u = np.zeros(asm.n_dofs)
    enabled = gc.isenabled()
    gc.disable()
    try:
        for assembler in (asm, springs):
            for summed in (False, True):
                _, K = assembler.force_and_tangent(u, summed=summed)
                assert condensed_parts(K) is not None
                ref = weakref.ref(K)
                del K
                assert ref() is None, (type(assembler).__name__, summed)
    finally:
        if enabled:
            gc.enable()


def test_a_block_of_the_condensed_matrix_is_that_of_the_assembled_one(block, rng):
    """``CondensedParts.block`` for few columns (the free rows' block of the prescribed
    columns), few rows, and an empty side, against slicing the assembled tangent."""
    _, asm = block
    _, K = deformed_tangent(asm)
    parts = condensed_parts(K)
    dense = K.toarray()
    n = asm.n_dofs
    few = np.sort(rng.choice(n, 7, replace=False))
    many = np.setdiff1d(np.arange(n), few)
    scale = abs(dense).max()
    for rows, cols in ((many, few), (few, many), (few, few), (many, few[:0])):
        got = parts.block(rows, cols)
        assert sp.isspmatrix_csr(got) and got.shape == (rows.size, cols.size)
        np.testing.assert_allclose(got.toarray(), dense[np.ix_(rows, cols)], atol=1e-13 * scale)
