"""A kept factor bordered to a changed constrained set, against direct solves of the new system."""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from needleplan.fem.bordered import BorderedSolve, changed_directions
from needleplan.fem.constraints import NodalConstraints


def _frame(v):
    """A needle-like frame: row 0 the unit axis v, rows 1 and 2 normal to it."""
    v = np.asarray(v, float) / np.linalg.norm(v)
    n1 = np.cross(v, [0.0, 0.0, 1.0] if abs(v[2]) < 0.9 else [1.0, 0.0, 0.0])
    n1 /= np.linalg.norm(n1)
    return np.stack([v, n1, np.cross(v, n1)])


def _tangent(n_nodes=30, seed=0):
    """A sparse SPD matrix (3n, 3n) with node-blocky coupling between neighbouring nodes."""
    rng = np.random.default_rng(seed)
    n = 3 * n_nodes
    R = sp.random(n, n, density=0.08, random_state=seed) + sp.eye(n)
    K = (R @ R.T + 0.5 * sp.eye(n)).tocsr()
    return K + sp.diags(rng.uniform(0.1, 1.0, n))


def _reduced(K, c):
    """The reduced system (T^T K T)[free][:, free] and the free and prescribed dofs."""
    n = K.shape[0]
    T = c.transformation(n // 3)
    K_loc = (T.T @ K @ T).tocsr() if T is not None else K.tocsr()
    pd = c.prescribed_dofs()
    free = np.setdiff1d(np.arange(n), pd)
    return K_loc[free][:, free].tocsc(), K_loc[free][:, pd], free


V = _frame([0.3, 1.0, 0.2])
SUPPORTS = NodalConstraints.fixed([0, 1, 2])


def _needle(stuck, slipping):
    """Supports plus needle nodes: ``stuck`` all three local components, ``slipping`` the two
    normal ones (axial free), in the needle frame."""
    nodes = np.r_[stuck, slipping].astype(np.int64)
    mask = np.ones((nodes.size, 3), dtype=bool)
    mask[len(stuck):, 0] = False
    frames = np.broadcast_to(V, (nodes.size, 3, 3))
    return SUPPORTS.joined(nodes, frames, mask, np.zeros((nodes.size, 3)))


CHANGES = {
    # old needle (stuck, slipping) -> new: picked up, stuck -> slipping, slipping -> stuck,
    # released, and everything at once
    "picked up": (([5], [6]), ([5, 9], [6])),
    "starts slipping": (([5, 9], [6]), ([9], [6, 5])),
    "sticks": (([5], [6, 7]), ([5, 7], [6])),
    "released": (([5], [6, 7]), ([5], [7])),
    "all at once": (([5, 9], [6, 7]), ([9, 11], [5, 7, 12])),
}


@pytest.mark.parametrize("change", sorted(CHANGES))
def test_a_bordered_factor_solves_the_new_reduced_system_exactly(change):
    """Nodes picked up, sticking, slipping or released (turned frames, added and removed
    directions): the kept factor of the old reduced tangent, bordered, gives the direct
    solution of the new one to round-off, and the new prescribed columns."""
    K = _tangent()
    (s0, p0), (s1, p1) = CHANGES[change]
    old, new = _needle(s0, p0), _needle(s1, p1)
    A0, _, _ = _reduced(K, old)
    A1, K_fp1, free1 = _reduced(K, new)
    lu = spla.splu(A0)
    bordered = BorderedSolve(lu.solve, K, old, new, max_rank=48)
    assert bordered.ok and bordered.rank > 0
    rng = np.random.default_rng(3)
    b = rng.normal(size=free1.size)
    np.testing.assert_allclose(bordered(b), spla.spsolve(A1, b), rtol=1e-9, atol=1e-11)
    gap = rng.normal(size=new.prescribed_dofs().size)
    np.testing.assert_allclose(bordered.prescribed_columns(gap), K_fp1 @ gap, atol=1e-12)


def test_the_changed_directions_are_the_differences_of_the_free_spaces():
    """A free node that starts slipping loses its two normal directions; a stuck node that
    slips gains the axis; a slipping node released gains the normals; sticking loses the axis."""
    free_to_slip = changed_directions(_needle([], []), _needle([], [4]))
    assert free_to_slip is not None
    nodes, removed, added = free_to_slip
    assert nodes.tolist() == [4] and not added and len(removed) == 2
    for _, d in removed:  # orthogonal to the axis, unit length
        assert abs(d @ V[0]) < 1e-12 and np.linalg.norm(d) == pytest.approx(1.0)
    nodes, removed, added = changed_directions(_needle([4], []), _needle([], [4]))
    assert not removed and len(added) == 1 and abs(abs(added[0][1] @ V[0]) - 1) < 1e-12
    nodes, removed, added = changed_directions(_needle([], [4]), _needle([], []))
    assert not removed and len(added) == 2
    nodes, removed, added = changed_directions(_needle([], [4]), _needle([4], []))
    assert len(removed) == 1 and not added and abs(abs(removed[0][1] @ V[0]) - 1) < 1e-12
    same = changed_directions(_needle([4], [5]), _needle([4], [5]))
    assert same is not None and same[0].size == 0


def test_partial_overlaps_and_too_many_changes_are_refused():
    """A slipping node whose needle axis turned by 30 degrees shares no whole direction with
    its old free space (refused), and a change of more directions than allowed is not
    bordered."""
    K = _tangent()
    turned = _frame([0.3 + 0.6, 1.0, 0.2])
    old = _needle([], [6])
    new = SUPPORTS.joined([6], turned[None], [[False, True, True]], np.zeros((1, 3)))
    assert changed_directions(old, new) is None
    A0, _, _ = _reduced(K, old)
    lu = spla.splu(A0)
    assert not BorderedSolve(lu.solve, K, old, new, max_rank=48).ok
    old, new = _needle([5], [6]), _needle([5, 9, 11], [6, 7])  # 3 + 3 + 2 directions
    A0, _, _ = _reduced(K, old)
    lu = spla.splu(A0)
    assert BorderedSolve(lu.solve, K, old, new, max_rank=8).ok
    assert not BorderedSolve(lu.solve, K, old, new, max_rank=7).ok


def test_borderings_of_one_factor_share_their_solves():
    """Each direction costs one solve with the kept factor once: a later bordering that adds
    one more node solves for its three directions only."""
    K = _tangent()
    old = _needle([5], [6])
    A0, _, _ = _reduced(K, old)
    lu = spla.splu(A0)
    calls = []

    def base(b):
        calls.append(1 if b.ndim == 1 else b.shape[1])
        return lu.solve(b)

    cache: dict = {}
    first = BorderedSolve(base, K, old, _needle([5, 9], [6]), 48, cache)
    assert first.ok and calls == [3]
    calls.clear()
    second = BorderedSolve(base, K, old, _needle([5, 9, 11], [6]), 48, cache)
    assert second.ok and calls == [3]
    A2, _, free2 = _reduced(K, _needle([5, 9, 11], [6]))
    b = np.random.default_rng(1).normal(size=free2.size)
    np.testing.assert_allclose(second(b), spla.spsolve(A2, b), rtol=1e-9, atol=1e-11)
