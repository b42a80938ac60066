"""Anderson mixing: GMRES on the preconditioned system for linear maps, and in Newton."""

import numpy as np
import pytest

from conftest import box_mesh
from needleplan.fem import Assembler, NeoHookean, NewtonOptions, NodalConstraints, solve_equilibrium
from needleplan.fem.acceleration import AndersonMixing


def _linear_problem(n=8, seed=3):
    rng = np.random.default_rng(seed)
    Q = rng.standard_normal((n, n))
    A = Q @ Q.T + n * np.eye(n)
    M = A + 0.3 * n * np.diag(rng.uniform(0.0, 1.0, n))  # a stale "factorization" of A
    b = rng.standard_normal(n)
    return A, M, b


def _gmres_iterate(A, M, b, x0, k):
    """The k-th iterate of left-preconditioned GMRES: min ||M^-1 (b - A x)|| on x0 + K_k."""
    if k == 0:
        return x0
    P = np.linalg.solve(M, A)
    r0 = np.linalg.solve(M, b - A @ x0)
    V = np.column_stack([np.linalg.matrix_power(P, j) @ r0 for j in range(k)])
    y, *_ = np.linalg.lstsq(P @ V, r0, rcond=None)
    return x0 + V @ y


def test_full_memory_anderson_is_gmres_on_the_preconditioned_system():
    # Walker & Ni (2011): with full memory x_{k+1} = x^G_k + g(x^G_k), x^G_k the GMRES iterate
    A, M, b = _linear_problem()

    def g(x):
        return np.linalg.solve(M, b - A @ x)

    mixing = AndersonMixing(depth=20, max_growth=1e6)
    x = np.zeros(b.size)
    for k in range(1, 6):
        x = x + mixing.step(x, g(x))
        xg = _gmres_iterate(A, M, b, np.zeros(b.size), k - 1)
        np.testing.assert_allclose(x, xg + g(xg), rtol=1e-7, atol=1e-10)


def test_anderson_terminates_where_the_plain_iteration_crawls():
    A, M, b = _linear_problem(n=8)
    exact = np.linalg.solve(A, b)

    def g(x):
        return np.linalg.solve(M, b - A @ x)

    def iterations(depth):
        mixing = AndersonMixing(depth) if depth else None
        x = np.zeros(b.size)
        for it in range(1, 500):
            step = g(x) if mixing is None else mixing.step(x, g(x))
            x = x + step
            if np.linalg.norm(x - exact) <= 1e-10 * np.linalg.norm(exact):
                return it
        return 500

    plain = iterations(0)
    # the rate of the plain iteration is the spectral radius of I - M^-1 A
    rho = max(abs(np.linalg.eigvals(np.eye(b.size) - np.linalg.solve(M, A))))
    assert plain >= int(np.log(1e-10) / np.log(rho)) - 2
    assert iterations(b.size) <= b.size + 1  # finite termination, as GMRES
    assert iterations(3) < plain


def test_reset_and_restart_forget_what_they_say():
    mixing = AndersonMixing(2)
    x, g = np.zeros(3), np.ones(3)
    np.testing.assert_array_equal(mixing.step(x, g), g)  # nothing to mix yet
    mixing.step(x + g, 0.5 * g)
    assert mixing.size == 1
    mixing.restart()
    # the difference (dx, dg) = (g, -g/2) survives: gamma = -2, d = g - (dx + dg) gamma = 2 g
    np.testing.assert_allclose(mixing.step(np.full(3, 7.0), g), 2.0 * g)
    assert mixing.size == 1  # no new pair across the restart
    mixing.step(np.full(3, 8.0), 0.1 * g)
    mixing.step(np.full(3, 9.0), 0.2 * g)
    assert mixing.size == 2  # at most depth
    mixing.reset()
    assert mixing.size == 0
    with pytest.raises(ValueError):
        AndersonMixing(0)


@pytest.mark.parametrize("depth", [3, 8])
def test_anderson_accelerates_a_stale_factorization_to_the_same_state(depth):
    # a factorization kept from the state at shear 1 serves the solve to shear 2 (the ratio
    # 0.95 keeps it throughout): its plain iterations converge linearly, the mixed ones faster
    mesh = box_mesh((2, 2, 4), (10.0, 10.0, 20.0))
    bottom, top = mesh.node_sets["zmin"], mesh.node_sets["zmax"]
    nodes = np.concatenate([bottom, top])
    asm = Assembler(mesh.nodes, mesh.tets, NeoHookean(lam=0.98, mu=0.0201))
    end = NodalConstraints.fixed(nodes, _shear(bottom, top, 2.0))
    exact = solve_equilibrium(asm, end, options=NewtonOptions(rtol=1e-12))
    counts = {}
    for d in (0, depth):
        opt = NewtonOptions(
            rtol=1e-10, reuse_factorization=True, reuse_max_ratio=0.95, anderson_depth=d
        )
        start = solve_equilibrium(  # factored near the state at shear 1
            asm,
            NodalConstraints.fixed(nodes, _shear(bottom, top, 1.0)),
            options=NewtonOptions(rtol=1e-10, reuse_factorization=True),
        )
        res = solve_equilibrium(
            asm,
            end,
            options=opt,
            u_start=start.displacement,
            factorization=start.take_factorization(),
        )
        assert res.factorizations == 0  # the stale factor throughout
        np.testing.assert_allclose(res.displacement, exact.displacement, atol=1e-8)
        counts[d] = res.iterations
    assert counts[depth] <= 0.75 * counts[0]


def _shear(bottom, top, s):
    vals = np.zeros((bottom.size + top.size, 3))
    vals[bottom.size :] = [s, 0.0, -0.1 * s]
    return vals


def test_mixing_is_the_least_squares_step_also_for_dependent_differences():
    """The Gram-matrix solve gives lstsq's step: for independent differences, and with a
    repeated difference (rank-deficient dG) the minimum-norm one."""
    rng = np.random.default_rng(3)
    n = 50
    xs = [rng.normal(size=n) for _ in range(4)]
    gs = [rng.normal(size=n) for _ in range(4)]
    # the fourth difference repeats the second: dG has rank 3 of 4
    xs.append(xs[3] + (xs[2] - xs[1]))
    gs.append(gs[3] + (gs[2] - gs[1]))
    mix = AndersonMixing(depth=4)
    for x, g in zip(xs, gs, strict=True):
        d = mix.step(x, g)
    dX = np.column_stack([b - a for a, b in zip(xs, xs[1:], strict=False)])
    dG = np.column_stack([b - a for a, b in zip(gs, gs[1:], strict=False)])
    gamma, *_ = np.linalg.lstsq(dG, gs[-1], rcond=1e-7)
    assert np.linalg.matrix_rank(dG) == 3
    np.testing.assert_allclose(d, gs[-1] - (dX + dG) @ gamma, atol=1e-10)
    # fully independent differences: the same as lstsq at its default cut-off
    mix = AndersonMixing(depth=3)
    for x, g in zip(xs[:4], gs[:4], strict=True):
        d = mix.step(x, g)
    gamma, *_ = np.linalg.lstsq(dG[:, :3], gs[3], rcond=None)
    np.testing.assert_allclose(d, gs[3] - (dX[:, :3] + dG[:, :3]) @ gamma, atol=1e-10)


def test_the_compiled_step_takes_the_numpy_steps():
    """numba's step and numpy's give the same steps to round-off along a whole iteration,
    through a full ring (depth 3 of 12 steps), a restart, a reset and an untrusted step."""
    pytest.importorskip("numba")
    A, M, b = _linear_problem(n=12, seed=5)

    def g(x):
        return np.linalg.solve(M, b - A @ x)

    mixings = [AndersonMixing(3, compiled=c) for c in (False, True)]
    xs = [np.zeros(b.size), np.zeros(b.size)]
    for k in range(12):
        steps = [m.step(x, g(x)) for m, x in zip(mixings, xs, strict=True)]
        np.testing.assert_allclose(steps[1], steps[0], rtol=1e-9, atol=1e-13)
        assert mixings[0].size == mixings[1].size == min(k, 3)
        xs = [x + s for x, s in zip(xs, steps, strict=True)]
    for m in mixings:
        m.restart()
    after = [m.step(x + 1.0, g(x + 1.0)) for m, x in zip(mixings, xs, strict=True)]
    np.testing.assert_allclose(after[1], after[0], rtol=1e-9, atol=1e-13)
    for m in mixings:
        m.reset()
        assert m.size == 0
    # a step far longer than max_growth x the plain step: plain step, history forgotten
    tight = [AndersonMixing(2, max_growth=1e-3, compiled=c) for c in (False, True)]
    x0 = np.zeros(b.size)
    for m in tight:
        m.step(x0, g(x0))
        out = m.step(x0 + g(x0), g(x0 + g(x0)))
        np.testing.assert_array_equal(out, g(x0 + g(x0)))
        assert m.size == 0
