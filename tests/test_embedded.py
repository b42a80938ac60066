"""The embedded needle (interaction="embedded") against independent facts.

Friction with every contact slipping equals the kinetic friction per mm times the embedded
length; the tip force acts at every step after puncture; material points never drift; forces
balance; the answer does not depend on the penalty stiffness or on the mollifier's quadrature.
"""

import dataclasses

import numpy as np
import pytest

from conftest import FAST_EMBEDDED as FAST
from needleplan.embedded import contact_lengths
from needleplan.fem.mollifier import (
    ball_quadrature,
    ball_support_pattern,
    mollified_weights,
    mollified_weights_for_radii,
    stacked_rows,
    summed_csr,
    unique_rows,
)
from needleplan.insertion import InsertionError, InsertionSettings, simulate_insertion
from needleplan.mesh.locate import PointLocator
from needleplan.needle import NeedlePose, StickSlipLaw
from needleplan.scenario import load_scenario


@pytest.fixture(scope="module")
def problem():
    return load_scenario(None, FAST).build()


def embedded(**kw):
    return InsertionSettings(step_mm=2.0, interaction="embedded", **kw)


def test_contact_lengths_tile_the_embedded_length():
    a = np.array([3.0, 0.4, 7.5, 1.0])
    shares = contact_lengths(a, 9.0)
    assert shares.sum() == pytest.approx(9.0 - 0.4, abs=1e-12)
    # the first (entry) owns up to the midpoint with its neighbour, the last up to the tip
    assert shares[1] == pytest.approx(0.3) and shares[2] == pytest.approx(9.0 - 5.25)
    assert np.all(shares > 0)


def test_ball_quadrature_is_symmetric_and_normalised():
    offsets, w = ball_quadrature(2.0)
    assert w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(w @ offsets, 0.0, atol=1e-14)  # centred
    assert np.linalg.norm(offsets, axis=1).max() < 2.0


def test_mollified_weights_reproduce_linear_fields(problem):
    """Rows sum to 1 and an affine field is evaluated exactly at the centre (interior)."""
    mesh = problem.tissue.mesh
    loc = PointLocator(mesh.nodes, mesh.tets)
    centres = np.array([[45.0, 40.0, 30.0], [30.0, 20.0, 25.0]])
    W = mollified_weights(loc, centres, 3.0, mesh.n_nodes)
    np.testing.assert_allclose(np.asarray(W.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    A = np.array([[1.0, 0.2, -0.3], [0.1, 0.9, 0.4], [0.0, -0.5, 1.2]])
    field = mesh.nodes @ A.T + np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(W @ field, centres @ A.T + np.array([1.0, 2.0, 3.0]), atol=1e-9)


def test_weights_for_several_radii_in_one_query_are_those_of_one_radius_each(problem):
    mesh = problem.tissue.mesh
    loc = PointLocator(mesh.nodes, mesh.tets)
    centres = np.array([[45.0, 40.0, 30.0], [30.0, 20.0, 25.0], [40.0, 2.0, 30.0]])
    both = mollified_weights_for_radii(loc, centres, (5.0, 0.635), mesh.n_nodes)
    for W, r in zip(both, (5.0, 0.635), strict=True):
        alone = mollified_weights(loc, centres, r, mesh.n_nodes)
        assert (W != alone).nnz == 0
    # balls walked to from other (far) elements than their centres': the same weights
    far = np.array([0, mesh.n_elements // 2, mesh.n_elements - 1])
    seeded = mollified_weights_for_radii(loc, centres, (5.0, 0.635), mesh.n_nodes, far)
    for W, V in zip(both, seeded, strict=True):
        assert abs(W - V).max() <= 1e-14
    with pytest.raises(ValueError, match="centre_elements"):
        mollified_weights(loc, centres, 5.0, mesh.n_nodes, far[:2])


def test_ball_support_pattern_is_the_weights_pattern_on_the_lattice_and_local_off_it(problem):
    """Balls centred on the shared lattice reach exactly the nodes of their own quadrature; off
    it, every node a row holds lies within the radius plus one element of its centre, and
    overlapping balls are located through a shared, much smaller set of points."""
    mesh = problem.tissue.mesh
    loc = PointLocator(mesh.nodes, mesh.tets)
    r = 3.0
    h = r / 3
    on = h * np.array([[27.0, 24.0, 18.0], [18.0, 12.0, 15.0], [24.0, 21.0, 12.0]])
    B = ball_support_pattern(loc, on, r, mesh.n_nodes)
    W = mollified_weights(loc, on, r, mesh.n_nodes)
    offsets = ball_quadrature(r)[0]
    for j in range(on.shape[0]):
        elem, _, inside = loc.locate_nearest(on[j] + offsets)
        np.testing.assert_array_equal(B[j].indices, np.unique(mesh.tets[elem[inside]]))
        assert set(W[j].indices) <= set(B[j].indices)  # W leaves out zero weights only
    # off the lattice: centres every 0.25 mm along a line
    s = np.arange(0.0, 20.0, 0.25)
    centres = np.array([40.0, 30.0, 10.0]) + s[:, None] * np.array([0.0, 0.6, 0.8])
    located = []
    original = loc.locate_nearest

    def recording(points, tol=1e-9):
        located.append(len(points))
        return original(points, tol)

    loc.locate_nearest = recording
    B = ball_support_pattern(loc, centres, r, mesh.n_nodes)
    q = ball_quadrature(r)[0].shape[0]
    assert located[0] < centres.shape[0] * q / 10
    x = mesh.nodes[mesh.tets]
    diameter = np.linalg.norm(x[:, :, None, :] - x[:, None, :, :], axis=-1).max()
    rows = np.repeat(np.arange(centres.shape[0]), np.diff(B.indptr))
    dist = np.linalg.norm(mesh.nodes[B.indices] - centres[rows], axis=1)
    assert dist.max() <= r + h + diameter
    assert np.all(np.diff(B.indptr) > 0)


def test_summed_csr_is_scipys_coo_conversion():
    import scipy.sparse as sp

    rng = np.random.default_rng(8)
    rows = rng.integers(0, 5, size=600)
    cols = rng.integers(0, 40, size=600)  # many duplicates
    vals = rng.normal(size=600)
    got = summed_csr(rows, cols, vals, (7, 40))  # rows 5 and 6 empty
    want = sp.csr_matrix((vals, (rows, cols)), shape=(7, 40))
    want.sum_duplicates()
    np.testing.assert_array_equal(got.indptr, want.indptr)
    np.testing.assert_array_equal(got.indices, want.indices)
    np.testing.assert_allclose(got.data, want.data, rtol=1e-14, atol=1e-15)
    assert got.has_canonical_format and got.shape == (7, 40)
    empty = summed_csr(np.zeros(0, int), np.zeros(0, int), np.zeros(0), (3, 4))
    assert empty.nnz == 0 and empty.shape == (3, 4)


def test_compiled_weight_rows_are_the_numpy_weights_to_the_bit(problem, monkeypatch):
    """The compiled pass from located points to CSR rows gives the numpy path's arrays exactly
    (values summed in numpy's order), for balls inside, across the surface and on an edge."""
    pytest.importorskip("numba")
    import needleplan.fem.mollifier as mollifier

    mesh = problem.tissue.mesh
    loc = PointLocator(mesh.nodes, mesh.tets)
    rng = np.random.default_rng(3)
    lo, hi = mesh.nodes.min(axis=0), mesh.nodes.max(axis=0)
    centres = np.vstack(
        [lo + (hi - lo) * rng.uniform(0.1, 0.9, size=(6, 3)), [lo[0], 30.0, 25.0], lo + 0.5]
    )
    compiled = mollified_weights_for_radii(loc, centres, (5.0, 0.635, 2.0), mesh.n_nodes)
    monkeypatch.setattr(mollifier, "numba_kernel", lambda *a: None)
    plain = mollified_weights_for_radii(loc, centres, (5.0, 0.635, 2.0), mesh.n_nodes)
    for W, V in zip(compiled, plain, strict=True):
        for name in ("data", "indices", "indptr"):
            a, b = getattr(W, name), getattr(V, name)
            assert a.dtype == b.dtype and np.array_equal(a, b)
        assert W.has_canonical_format and W.shape == V.shape


def test_compiled_spring_columns_are_the_numpy_ones_to_the_bit(problem, monkeypatch):
    """A station's spring columns (its weights times the axial and the normal vectors) built
    in one compiled pass: the numpy path's CSC arrays exactly, stations appended in turn."""
    pytest.importorskip("numba")
    import needleplan.embedded as em

    mesh = problem.tissue.mesh
    pose = problem.pose
    loc = PointLocator(mesh.nodes, mesh.tets)
    centres = pose.insertion_point + np.array([[4.0], [9.0], [15.0]]) * pose.direction
    built = []
    for kernel in (em.numba_kernel, lambda *a: None):
        monkeypatch.setattr(em, "numba_kernel", kernel)
        settings = embedded(normal_contact_radius_mm=0.7)
        run = em.EmbeddedInsertion(problem.tissue, pose, problem.law, problem.targets, settings)
        for c in centres:  # one station at a time, as the needle steps
            W, Wn = mollified_weights_for_radii(loc, c[None], (5.0, 0.7), mesh.n_nodes)
            run._add_spring_columns(W, Wn)
        built.append(run.spring_columns)
    a, b = built
    assert a.shape == b.shape == (3 * mesh.n_nodes, 9) and a.nnz > 0
    for name in ("data", "indices", "indptr"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y)


def test_pairwise_sum_is_numpys_summation_order():
    """numpy sums a run of n terms pairwise (blocks of eight sums up to 128 terms, halves
    above); the compiled copy of that order gives np.sum's and np.add.reduceat's bits."""
    pytest.importorskip("numba")
    from needleplan.fem._numba_mollifier import pairwise_sum

    rng = np.random.default_rng(5)
    for n in [*range(1, 40), 127, 128, 129, 255, 256, 257, 1000, 1031, 4100]:
        v = rng.normal(size=n) * 10.0 ** rng.uniform(-6, 6, size=n)
        assert pairwise_sum(v, 0, n) == np.sum(v)
        assert v[0] + pairwise_sum(v, 1, n - 1) == np.add.reduceat(v, [0])[0]


def test_stacked_rows_is_scipys_vstack():
    import scipy.sparse as sp

    rng = np.random.default_rng(9)
    top = sp.random(6, 30, density=0.2, format="csr", random_state=rng)
    bottom = sp.random(2, 30, density=0.3, format="csr", random_state=rng)
    bottom.indices = bottom.indices.astype(np.int64)  # mixed index types
    for a, b in ((top, bottom), (sp.csr_matrix((0, 30)), bottom), (top, sp.csr_matrix((0, 30)))):
        got = stacked_rows(a, b)
        want = sp.vstack([a, b]).tocsr()
        assert got.shape == want.shape
        np.testing.assert_array_equal(got.indptr, want.indptr)
        np.testing.assert_array_equal(got.indices, want.indices)
        np.testing.assert_array_equal(got.data, want.data)
        assert got.has_canonical_format
    with pytest.raises(ValueError, match="column counts"):
        stacked_rows(top, sp.csr_matrix((1, 29)))


def test_unique_rows_is_numpys_row_unique():
    rng = np.random.default_rng(3)
    rows = rng.integers(-7, 5, size=(4000, 3))
    want, inverse = np.unique(rows, axis=0, return_inverse=True)
    got, which = unique_rows(rows)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(which, inverse.reshape(-1))
    np.testing.assert_array_equal(got[which], rows)
    # spans too wide to pack into one int64: the row-wise unique
    wide = np.array([[0, 0, 0], [2**40, -(2**40), 3], [0, 0, 0], [-(2**40), 2**40, 1]])
    got, which = unique_rows(wide)
    np.testing.assert_array_equal(got, np.unique(wide, axis=0))
    np.testing.assert_array_equal(got[which], wide)
    empty, which = unique_rows(np.zeros((0, 3), dtype=np.int64))
    assert empty.shape == (0, 3) and which.shape == (0,)


@pytest.fixture(scope="module")
def all_slip(problem):
    """Static = kinetic friction: a stuck station slips as soon as it carries any friction."""
    law = StickSlipLaw(0.2, 0.2, 1.0, 0.5)
    return simulate_insertion(problem.tissue, problem.pose, law, problem.targets, embedded())


def test_total_friction_is_kinetic_friction_times_embedded_length(all_slip, problem):
    law = StickSlipLaw(0.2, 0.2, 1.0, 0.5)
    checked = 0
    for s in all_slip.steps:
        if all_slip.puncture_depth_mm is None or s.depth_mm <= all_slip.puncture_depth_mm:
            continue
        if s.n_stuck:
            continue
        friction = s.axial_force_N - s.tip_force_N
        # embedded length: from the tissue's (dragged) entry point to the tip
        assert 0.0 < s.embedded_length_mm <= s.depth_mm
        assert friction == pytest.approx(law.kinetic_N_per_mm * s.embedded_length_mm, rel=0.05)
        checked += 1
    assert checked >= 10
    last = all_slip.steps[-1]
    assert last.n_stuck == 0


def test_tip_force_acts_at_every_step_after_puncture(all_slip):
    assert all_slip.puncture_depth_mm is not None
    after = [s for s in all_slip.steps if s.depth_mm > all_slip.puncture_depth_mm]
    assert after and all(s.tip_force_N == pytest.approx(0.5) for s in after)
    before = [s for s in all_slip.steps if s.depth_mm < all_slip.puncture_depth_mm]
    assert all(0.0 < s.tip_force_N <= 1.0 + 1e-9 for s in before)


def test_force_depth_curve_has_no_pickup_steps(all_slip):
    """With all contacts slipping the force grows by about f x step per step, never in jumps."""
    f = np.array([s.axial_force_N for s in all_slip.steps])
    d = np.array([s.depth_mm for s in all_slip.steps])
    after = d > all_slip.puncture_depth_mm + 2.0
    inc = np.diff(f[after])
    assert inc.size >= 10
    assert np.all(np.abs(inc) <= 1.5 * 0.2 * 2.0)


def test_forces_balance_and_material_points_do_not_drift(all_slip, problem):
    for s in all_slip.steps:
        scale = max(1.0, np.abs(s.needle_force_N).max())
        np.testing.assert_allclose(s.needle_force_N + s.support_force_N, 0.0, atol=1e-5 * scale)
    assert np.all(all_slip.target_reference_drift_mm == 0.0)
    np.testing.assert_array_equal(all_slip.reference_nodes, problem.tissue.mesh.nodes)


def test_zero_friction_and_no_tip_forces_leave_the_tissue_at_rest(problem):
    law = StickSlipLaw(0.0, 0.0, 0.0, 0.0)
    res = simulate_insertion(problem.tissue, problem.pose, law, problem.targets, embedded())
    assert np.abs(res.targets_final - res.targets_initial).max() < 1e-6
    assert res.max_force_N < 1e-6


def test_penalty_stiffness_does_not_change_the_answer(problem):
    a = simulate_insertion(problem.tissue, problem.pose, problem.law, problem.targets, embedded())
    b = simulate_insertion(
        problem.tissue,
        problem.pose,
        problem.law,
        problem.targets,
        embedded(contact_stiffness_N_per_mm2=4.0),
    )
    # the axial drag (what friction does) is insensitive; the lateral position within 0.15 mm
    v = problem.pose.direction
    assert np.abs((a.targets_final - b.targets_final) @ v).max() < 0.02
    assert np.abs(a.targets_final - b.targets_final).max() < 0.15
    assert abs(a.steps[-1].axial_force_N - b.steps[-1].axial_force_N) < 0.05 * abs(
        a.steps[-1].axial_force_N
    )


def test_tip_leaving_the_tissue_is_reported_with_its_depth(problem):
    pose = NeedlePose.from_angles([45.0, 70.0, 30.0], 0.0, 0.0, 80.0)  # the block is 70 deep
    with pytest.raises(InsertionError, match="leaves the tissue at depth 70"):
        simulate_insertion(problem.tissue, pose, problem.law, problem.targets, embedded())


def test_nodal_volume_element_runs_and_is_softer(problem):
    """Without locking the tissue is softer: the same friction drags the targets further."""
    plain = simulate_insertion(
        problem.tissue, problem.pose, problem.law, problem.targets, embedded()
    )
    tissue = dataclasses.replace(problem.tissue, element="nodal_volume_tet")
    soft = simulate_insertion(tissue, problem.pose, problem.law, problem.targets, embedded())
    v = problem.pose.direction
    drag_plain = (plain.targets_final - plain.targets_initial) @ v
    drag_soft = (soft.targets_final - soft.targets_initial) @ v
    assert np.all(drag_soft > drag_plain)


def test_a_needle_on_the_mirror_plane_stays_on_it(problem):
    """The phantom is mirror-symmetric about x = 45 and the needle runs in that plane."""
    res = simulate_insertion(problem.tissue, problem.pose, problem.law, problem.targets, embedded())
    np.testing.assert_allclose(res.targets_final[:, 0], 45.0, atol=1e-9)


def test_stick_slip_passes_settle_after_puncture():
    """The shares-friction fixed point after puncture settles (relaxed passes), every step.

    Its slope is about -0.7 there: plain iteration oscillated through every allowed pass. The
    consistency of each step's friction (2 % of the shares) is reached well within the limit.
    """
    sc = load_scenario(None, ["needle.depth_mm=10", "output.time_series=false"])  # the default
    p = sc.build()
    res = simulate_insertion(p.tissue, p.pose, p.law, p.targets, p.settings)
    assert res.puncture_depth_mm is not None and res.puncture_depth_mm < 10
    assert not any(s.state_limit_hit for s in res.steps)
    # without the relaxation: 12 (the limit) and 7 passes at the two steps after puncture
    assert max(s.state_iterations for s in res.steps) <= 5


@pytest.mark.slow
def test_the_cut_stays_on_the_needle_on_a_mesh_that_resolves_the_contact_ball():
    """The needle holds the tissue it cut through on its line (the normal ball is its radius).

    On 2 mm cells around the needle a 6 mm contact ball is resolved. With one ball for all
    components only the ball's mean is held and its core, the cut, drifts off the needle (the
    single-ball model: 0.08 mm on average here, 4 mm on the 2.5 mm band of docs/convergence.md).
    With the needle's radius for the normal components the cut stays within the penalty gap.
    """
    from needleplan.needle.targets import MaterialPoints

    band = ["mesh.band={half_width_mm=4,element_size_mm=2}", "mesh.axial_element_size_mm=10"]
    p = load_scenario(None, [*FAST, *band, "needle.depth_mm=30"]).build()
    off_axis = {}
    for normal in (None, 0.635):
        settings = embedded(contact_radius_mm=6.0, normal_contact_radius_mm=normal)
        res = simulate_insertion(p.tissue, p.pose, p.law, p.targets, settings)
        cut = MaterialPoints(res.cut_reference_mm)
        cut.locate(p.tissue.mesh.nodes, p.tissue.mesh.tets)
        assert len(res.cut_reference_mm) > 40  # a station every 0.5 mm of the cut
        x = cut.positions(p.tissue.mesh.nodes + res.displacement, p.tissue.mesh.tets)
        rel = x - p.pose.insertion_point
        normal_part = rel - (rel @ p.pose.direction)[:, None] * p.pose.direction
        off_axis[normal] = np.linalg.norm(normal_part, axis=1)
    assert off_axis[0.635].max() < 0.05
    assert off_axis[None].mean() > 5 * off_axis[0.635].mean()


def test_the_straight_path_seed_spares_the_analyses_of_a_growing_coupling(monkeypatch):
    """The embedded needle seeds its run's patterns with the couplings of stations along its
    straight path: its factorizations reach the solver on fewer patterns than when the
    coupling grows into them step by step, and the answer is the same to solver tolerance."""
    import scipy.sparse as sp

    import needleplan as npl
    import needleplan.embedded as em
    from needleplan.fem.linsolve import ScipySolver, pattern_key, register_linear_solver
    from needleplan.scenario import load_scenario

    keys: list[bytes] = []

    class Recording(ScipySolver):
        def factorize(self, matrix, single=False):
            keys.append(pattern_key(sp.csr_matrix(matrix)))
            return super().factorize(matrix, single)

    register_linear_solver("test-recording-seed", Recording("rcm", mixed_form=True))
    solver = "simulation.linear_solver='test-recording-seed'"
    ratio = "simulation.newton_reuse_ratio=0.6"  # more factorizations: more patterns to share
    sc = load_scenario(None, ["mesh.preset=paper", "needle.depth_mm=30", ratio, solver])
    seeded = npl.simulate(sc)[0]
    patterns_seeded = len(set(keys))
    keys.clear()
    monkeypatch.setattr(em.EmbeddedInsertion, "path_coupling", lambda self: None)
    grown = npl.simulate(sc)[0]
    patterns_grown = len(set(keys))
    # measured: 1 pattern against 2 (at 45 and 55 mm: 1 against 3); the run's seed of the
    # tissue's own pattern and free dofs (needleplan.insertion.RunState) is in both
    assert patterns_seeded == 1 < patterns_grown
    np.testing.assert_allclose(seeded.targets_final, grown.targets_final, atol=1e-6)


def _coupling_by_formula(run, depth):
    """The springs' A (3n, 3n) and b (3n,) of an embedded run, dense, from its stations."""
    from needleplan.needle.friction import NodeState

    n, v, k = run.n, run.v, run.k_station
    Q = np.eye(3) - np.outer(v, v)
    W, Wn = run.W.toarray(), run.Wn.toarray()
    A = np.zeros((3 * n, 3 * n))
    b = np.zeros(3 * n)
    for j, state in enumerate(run.state):
        held = state in (NodeState.STUCK, NodeState.TIP)
        anchor = depth if state == NodeState.TIP else run.anchor[j]
        goal = run.p + anchor * v
        normal = held or state == NodeState.SLIP
        for weights, P, on in ((W[j], np.outer(v, v), held), (Wn[j], Q, normal)):
            if not on:
                continue
            A += k * np.kron(np.outer(weights, weights), P)
            b += k * np.kron(weights, P @ (goal - weights @ run.X))
    return A, b


def test_changed_springs_correct_the_kept_factor_instead_of_staling_it(monkeypatch):
    """The stations' springs are named rank-one terms whose matrix and offset are those of the
    springs' formula; with the kept factor corrected for the terms changed since it was
    factored (Woodbury), an insertion refactors less often and ends in the same state to
    solver tolerance."""
    import needleplan as npl
    import needleplan.embedded as em
    from needleplan.fem.linsolve import ScipySolver, register_linear_solver

    seen: list[tuple[np.ndarray, np.ndarray, object, object]] = []
    original = em.EmbeddedInsertion.coupling

    def recording(self, depth, shares):
        out = original(self, depth, shares)
        if len(seen) < 40 and len(seen) % 4 == 0 or len(seen) == 39:
            seen.append((*_coupling_by_formula(self, depth), out[0], out[2]))
        elif len(seen) < 40:
            seen.append((None, None, out[0], out[2]))
        return out

    count = [0]

    class Counting(ScipySolver):
        def factorize(self, matrix, single=False):
            count[0] += 1
            return super().factorize(matrix, single)

    register_linear_solver("test-counting-lowrank", Counting("rcm", mixed_form=True))
    solver = "simulation.linear_solver='test-counting-lowrank'"
    base = ["mesh.preset=paper", "needle.depth_mm=30", solver]
    monkeypatch.setattr(em.EmbeddedInsertion, "coupling", recording)
    corrected = npl.simulate(load_scenario(None, base))[0]
    monkeypatch.setattr(em.EmbeddedInsertion, "coupling", original)
    with_terms = count[0]
    count[0] = 0
    stale = npl.simulate(load_scenario(None, [*base, "simulation.newton_low_rank_terms=0"]))[0]
    checked = 0
    for A, b, b_terms, terms in seen:
        if A is None:
            continue
        checked += 1
        scale = max(abs(A).max(), 1e-300)
        assert abs(terms.matrix().toarray() - A).max() <= 1e-12 * scale
        np.testing.assert_allclose(b_terms, b, rtol=0, atol=1e-12 * max(abs(b).max(), 1e-300))
        x = np.linspace(-1.0, 1.0, A.shape[0])
        np.testing.assert_allclose(terms.apply(x), A @ x, rtol=0, atol=1e-12 * scale)
    assert checked >= 10 and max(t.rank for *_, t in seen) > 0
    # measured: 4 factorizations against 9, targets equal to 3.4e-7 mm
    assert with_terms < count[0]
    np.testing.assert_allclose(corrected.targets_final, stale.targets_final, atol=1e-5)
