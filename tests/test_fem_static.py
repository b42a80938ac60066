"""Static solves against the closed-form homogeneous solutions of docs/physics.md."""

import numpy as np
import pytest
import scipy.sparse as sp

import needleplan as npl
from conftest import box_mesh
from needleplan.fem import Assembler, NeoHookean, NodalConstraints
from needleplan.fem.constraints import _blocky_places

LAM, MU = 0.98, 0.0201  # prostate, MPa
L = 10.0  # mm
RTOL = 1e-8


@pytest.fixture(scope="module")
def mesh():
    return box_mesh((3, 3, 3), (L, L, L))


def cauchy_closed_form(F):
    """sigma = (mu / J)(b - 1) + lambda (J - 1) 1, written here independently of the package."""
    J = np.linalg.det(F)
    return (MU / J) * (F @ F.T - np.eye(3)) + LAM * (J - 1) * np.eye(3)


def nominal_stress(F):
    """P = J sigma F^-T from the closed-form Cauchy stress (not from the package)."""
    return np.linalg.det(F) * cauchy_closed_form(F) @ np.linalg.inv(F).T


def consistent_tractions(mesh, P, skip=()):
    """Nodal forces (n, 3) N of the dead nominal traction P N on the boundary (reference areas)."""
    faces = mesh.boundary_faces()
    x = mesh.nodes[faces]
    area_normal = 0.5 * np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])  # outward, |.| = area
    keep = np.ones(len(faces), bool)
    for name in skip:
        keep &= ~np.all(np.isin(faces, mesh.node_sets[name]), axis=1)
    f = np.zeros((mesh.n_nodes, 3))
    t = area_normal[keep] @ P.T / 3.0
    for k in range(3):
        np.add.at(f, faces[keep, k], t)
    return f


def affine(mesh, F):
    return mesh.nodes @ (F - np.eye(3)).T


def uniaxial_t(l):
    return np.sqrt(np.roots([LAM * l**2, MU - LAM * l, -MU]).max())


def equibiaxial_t(l):
    return np.roots([LAM * l**4 + MU, -LAM * l**2, -MU]).max()


def hydrostatic_p(a):
    return MU * (a**2 - 1) / a**3 + LAM * (a**3 - 1)


CASES = {
    "uniaxial": np.diag([0.8, uniaxial_t(0.8), uniaxial_t(0.8)]),
    "equibiaxial": np.diag([1.15, 1.15, equibiaxial_t(1.15)]),
    "hydrostatic": 1.05 * np.eye(3),
    "confined": np.diag([0.85, 1.0, 1.0]),
    "simple_shear": np.eye(3) + 0.3 * np.outer([1, 0, 0], [0, 1, 0]),
}


def test_closed_form_stresses_match_notes():
    def sig(F):
        return NeoHookean(lam=LAM, mu=MU).cauchy_stress(F[None], np.array([LAM]), np.array([MU]))[0]  # noqa: E731

    s = sig(CASES["uniaxial"])
    assert abs(s[1, 1]) < 1e-12 and abs(s[2, 2]) < 1e-12
    s = sig(CASES["equibiaxial"])
    assert abs(s[2, 2]) < 1e-12
    s = sig(CASES["hydrostatic"])
    np.testing.assert_allclose(np.diag(s), hydrostatic_p(1.05), rtol=1e-12)
    s = sig(CASES["confined"])
    assert s[0, 0] == pytest.approx(MU * (0.85 - 1 / 0.85) + LAM * (0.85 - 1), rel=1e-12)
    assert s[1, 1] == pytest.approx(LAM * (0.85 - 1), rel=1e-12)
    s = sig(CASES["simple_shear"])
    assert s[0, 1] == pytest.approx(MU * 0.3, rel=1e-12)
    assert s[0, 0] == pytest.approx(MU * 0.09, rel=1e-12)
    assert np.abs(s[[1, 2, 2, 0, 1], [1, 2, 0, 2, 2]]).max() < 1e-14


@pytest.mark.parametrize("case", sorted(CASES))
def test_displacement_driven_homogeneous(mesh, case):
    F = CASES[case]
    b = mesh.boundary_nodes()
    u_exact = affine(mesh, F)
    res = npl.solve_static(mesh, NeoHookean(lam=LAM, mu=MU), b, u_exact[b])
    scale = np.abs(u_exact).max()
    np.testing.assert_allclose(res.displacement, u_exact, atol=RTOL * scale)
    P = nominal_stress(F)
    expected_reaction = consistent_tractions(mesh, P)
    np.testing.assert_allclose(
        res.reaction, expected_reaction, atol=RTOL * np.abs(expected_reaction).max()
    )
    sigma = cauchy_closed_form(F)
    np.testing.assert_allclose(res.stress, np.broadcast_to(sigma, res.stress.shape), atol=RTOL * MU)


@pytest.mark.parametrize("case", sorted(CASES))
def test_force_driven_homogeneous(mesh, case):
    """One face held at the exact displacement, dead nominal tractions on all others."""
    F = CASES[case]
    P = nominal_stress(F)
    held = mesh.node_sets["xmin"]
    u_exact = affine(mesh, F)
    forces = consistent_tractions(mesh, P, skip=("xmin",))
    forces[held] = 0.0
    res = npl.solve_static(mesh, NeoHookean(lam=LAM, mu=MU), held, u_exact[held], forces)
    np.testing.assert_allclose(res.displacement, u_exact, atol=RTOL * np.abs(u_exact).max())
    # The held face carries the traction -P e1 over its area L^2.
    total = res.reaction[held].sum(axis=0)
    np.testing.assert_allclose(total, -P[:, 0] * L * L, atol=RTOL * np.abs(P).max() * L * L)


def test_uniaxial_free_lateral_faces_with_rollers(mesh):
    """Rollers on three faces, stretch prescribed on x = L: lateral stretch from the quadratic."""
    l = 0.8
    n = mesh.n_nodes
    mask = np.zeros((n, 3), bool)
    vals = np.zeros((n, 3))
    mask[mesh.node_sets["xmin"], 0] = True
    mask[mesh.node_sets["ymin"], 1] = True
    mask[mesh.node_sets["zmin"], 2] = True
    xmax = mesh.node_sets["xmax"]
    mask[xmax, 0] = True
    vals[xmax, 0] = (l - 1) * L
    held = np.flatnonzero(mask.any(axis=1))
    rollers = NodalConstraints.components(held, mask[held], vals[held])
    res = npl.solve_static(
        mesh, NeoHookean(lam=LAM, mu=MU), [], np.zeros((0, 3)), constraints=rollers
    )
    t = uniaxial_t(l)
    u_exact = affine(mesh, np.diag([l, t, t]))
    np.testing.assert_allclose(res.displacement, u_exact, atol=RTOL * L)
    total = res.reaction[xmax].sum(axis=0)
    P11 = MU * (l - t**2 / l)
    assert total[0] == pytest.approx(P11 * L * L, rel=RTOL)
    assert P11 * 1e6 == pytest.approx(-15168.465, abs=1e-3)  # Pa, the value in the notes


def test_rigid_rotation_gives_zero_stress_and_reaction(mesh):
    th = np.deg2rad(70)
    R = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
    b = mesh.boundary_nodes()
    u = affine(mesh, R)
    res = npl.solve_static(mesh, NeoHookean(lam=LAM, mu=MU), b, u[b])
    np.testing.assert_allclose(res.displacement, u, atol=1e-9 * L)
    assert np.abs(res.stress).max() < 1e-10 * MU
    assert np.abs(res.reaction).max() < 1e-10 * MU * L * L


def test_small_strain_neo_hookean_equals_linear_elasticity():
    mesh = box_mesh((2, 2, 3), (L, L, 1.5 * L))
    bottom, top = mesh.node_sets["zmin"], mesh.node_sets["zmax"]
    nodes = np.concatenate([bottom, top])
    eps = 1e-7
    vals = np.zeros((nodes.size, 3))
    vals[bottom.size :] = [eps * L, 0.3 * eps * L, -0.5 * eps * L]
    nh = npl.solve_static(mesh, NeoHookean(lam=LAM, mu=MU), nodes, vals)
    lin = npl.solve_static(mesh, npl.LinearElastic(lam=LAM, mu=MU), nodes, vals)
    scale = np.abs(lin.displacement).max()
    assert scale > 0.1 * eps * L
    np.testing.assert_allclose(nh.displacement, lin.displacement, atol=1e-6 * scale)
    np.testing.assert_allclose(nh.reaction, lin.reaction, atol=1e-6 * np.abs(lin.reaction).max())


def test_rotated_frame_constraints_are_frame_invariant():
    """A problem with rollers in global axes, rotated rigidly with rollers in rotated frames."""
    mesh = box_mesh((2, 2, 2), (L, L, L))
    zmin, zmax = mesh.node_sets["zmin"], mesh.node_sets["zmax"]
    # bottom fixed; top: x and y prescribed (shear), z free with a dead axial load on each node
    top_vals = np.tile([0.8, -0.5, 0.0], (zmax.size, 1))
    forces = np.zeros((mesh.n_nodes, 3))
    forces[zmax, 2] = 0.02
    c = NodalConstraints.concatenate(
        [
            NodalConstraints.fixed(zmin),
            NodalConstraints.components(zmax, [True, True, False], top_vals),
        ]
    )
    mat = NeoHookean(lam=LAM, mu=MU)
    ref = npl.solve_static(mesh, mat, [], np.zeros((0, 3)), forces, constraints=c)

    # Rotate everything by Q: frames of the rotated problem are the rotated global axes.
    a = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
    th = 0.9
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    Q = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
    rmesh = npl.TetMesh(mesh.nodes @ Q.T, mesh.tets)
    frames = np.broadcast_to(Q.T, (zmax.size, 3, 3))  # rows: Q e_x, Q e_y, Q e_z
    c_rot = NodalConstraints.concatenate(
        [
            NodalConstraints.fixed(zmin),
            NodalConstraints(zmax, frames, np.tile([True, True, False], (zmax.size, 1)), top_vals),
        ]
    )
    rot = npl.solve_static(rmesh, mat, [], np.zeros((0, 3)), forces @ Q.T, constraints=c_rot)
    np.testing.assert_allclose(rot.displacement, ref.displacement @ Q.T, atol=1e-9 * L)
    np.testing.assert_allclose(rot.reaction, ref.reaction @ Q.T, atol=1e-9)
    # the free axial component carries no reaction; the prescribed ones do
    axial = np.einsum("kj,j->k", rot.reaction[zmax], Q[:, 2])
    assert np.abs(axial).max() < 1e-12
    assert np.abs(ref.reaction[zmax, :2]).max() > 1e-3


def test_global_equilibrium_of_reactions_and_loads():
    mesh = box_mesh((3, 2, 2), (1.5 * L, L, L))
    fixed = mesh.node_sets["xmin"]
    forces = np.zeros((mesh.n_nodes, 3))
    tip = mesh.node_sets["xmax"]
    forces[tip] = [0.0, 0.0, -0.004]
    res = npl.solve_static(
        mesh, NeoHookean(lam=LAM, mu=MU), fixed, np.zeros((fixed.size, 3)), forces
    )
    # Reactions balance the loads; moments balance in the deformed configuration.
    np.testing.assert_allclose(res.reaction.sum(axis=0), -forces.sum(axis=0), atol=1e-10)
    x = mesh.nodes + res.displacement
    moment = np.cross(x, forces + res.reaction).sum(axis=0)
    assert np.abs(moment).max() < 1e-9
    assert np.abs(res.reaction[np.setdiff1d(np.arange(mesh.n_nodes), fixed)]).max() == 0.0


def test_assembler_tangent_matches_finite_differences(rng):
    mesh = box_mesh((2, 2, 2), (L, L, L))
    asm = Assembler(mesh.nodes, mesh.tets, NeoHookean(lam=LAM, mu=MU))
    u = 0.3 * rng.standard_normal(mesh.n_nodes * 3)
    f, K = asm.force_and_tangent(u)
    Kd = K.toarray()
    assert np.abs(Kd - Kd.T).max() < 1e-12 * np.abs(Kd).max()
    h = 1e-6
    cols = rng.choice(u.size, 12, replace=False)
    for j in cols:
        e = np.zeros_like(u)
        e[j] = h
        fd = (asm.internal_force(u + e) - asm.internal_force(u - e)) / (2 * h)
        np.testing.assert_allclose(Kd[:, j], fd, rtol=1e-5, atol=1e-9 * np.abs(Kd).max())
    # internal force is the gradient of the stored energy
    for j in cols[:4]:
        e = np.zeros_like(u)
        e[j] = h
        fd = (asm.strain_energy(u + e) - asm.strain_energy(u - e)) / (2 * h)
        assert f[j] == pytest.approx(fd, rel=1e-5, abs=1e-10)


def test_block_pattern_from_the_node_graph_is_the_dof_pattern():
    """The tangent's CSR pattern built from node pairs is, bitwise, the one sorted from all
    (12 x 12) dof pairs of every element: same slots for every element entry, indices, indptr."""
    from needleplan.fem.assembly import block_csr_pattern, csr_pattern
    from needleplan.mesh import box_with_ellipsoid

    mesh = box_with_ellipsoid(element_size_mm=10.0)
    tets, n = mesh.tets, mesh.n_nodes
    m = tets.shape[0]
    dofs = (3 * tets[:, :, None] + np.arange(3)).reshape(m, 12)
    rows, cols = np.repeat(dofs, 12, axis=1).ravel(), np.tile(dofs, (1, 12)).ravel()
    expected = csr_pattern(rows, cols, 3 * n, 3 * n)
    got = block_csr_pattern(tets, n)
    assert got[1] == expected[1]  # nnz
    for i in (0, 2, 3):  # slots, indices, indptr
        np.testing.assert_array_equal(got[i], expected[i])
        assert got[i].dtype == expected[i].dtype


def _frames(rng, k):
    """k random orthonormal frames (rows: local axes)."""
    q = np.linalg.qr(rng.standard_normal((k, 3, 3)))[0]
    return q.swapaxes(1, 2)


def test_compiled_and_numpy_frame_rotations_agree(monkeypatch):
    """numba's rotation of the turned nodes' components and numpy's give the same vectors."""
    pytest.importorskip("numba")
    rng = np.random.default_rng(8)
    n = 40
    nodes = np.array([3, 11, 12, 39])
    c = NodalConstraints(nodes, _frames(rng, 4), np.ones((4, 3), bool), np.zeros((4, 3)))
    v = rng.standard_normal(3 * n)
    compiled = c.to_local(v), c.to_global(v)
    monkeypatch.setenv("NEEDLEPLAN_NUMBA", "0")
    plain = c.to_local(v), c.to_global(v)
    for a, b in zip(compiled, plain, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-15, atol=1e-15)
    untouched = np.setdiff1d(np.arange(n), nodes)
    kept = compiled[0].reshape(-1, 3)[untouched]
    np.testing.assert_array_equal(kept, v.reshape(-1, 3)[untouched])


def test_local_components_of_vectors_and_matrices_match_the_transformation():
    """``to_local``, ``to_global`` and ``local_matrix`` against ``T`` built explicitly: on an
    assembled tangent (node-blocky pattern: the in-place path) with a few turned nodes among
    identity-framed ones, and on a matrix whose pattern is not blocky (the product path);
    ``to_global`` inverts ``to_local``."""
    rng = np.random.default_rng(3)
    mesh = box_mesh((2, 2, 3), (10.0, 10.0, 15.0))
    asm = Assembler(mesh.nodes, mesh.tets, NeoHookean(lam=0.98, mu=0.0201))
    u = 0.2 * rng.standard_normal((mesh.n_nodes, 3))
    _, K = asm.force_and_tangent(u)
    n = mesh.n_nodes
    nodes = np.array([0, 5, 7, n - 1])
    frames = np.concatenate([np.eye(3)[None], _frames(rng, 3)])  # node 0 keeps the axes
    c = NodalConstraints(nodes, frames, np.ones((4, 3), bool), np.zeros((4, 3)))
    T = c.transformation(n).toarray()
    v = rng.standard_normal(3 * n)
    np.testing.assert_allclose(c.to_local(v), T.T @ v, atol=1e-13)
    np.testing.assert_allclose(c.to_global(c.to_local(v)), v, atol=1e-13)
    dense = T.T @ K.toarray() @ T
    fast = c.local_matrix(K)
    np.testing.assert_allclose(fast.toarray(), dense, atol=1e-12 * np.abs(dense).max())
    assert _blocky_places(K, nodes[1:]) is not None  # the in-place path
    assert fast.nnz == K.nnz  # with K's pattern
    np.testing.assert_array_equal(K.toarray(), asm.force_and_tangent(u)[1].toarray())  # K kept
    # a pattern that is not node-blocky (one extra entry) goes through T
    odd = sp.csr_matrix(K + sp.csr_matrix(([1.0], ([3 * 5 + 1], [3 * 7])), shape=K.shape))
    assert _blocky_places(odd, nodes[1:]) is None
    np.testing.assert_allclose(
        c.local_matrix(odd).toarray(), T.T @ odd.toarray() @ T, atol=1e-12 * np.abs(dense).max()
    )
    assert not NodalConstraints.fixed([1, 2]).rotated and c.rotated


def test_joined_constraints_are_the_constructors_set_and_refuse_what_it_refuses():
    """``joined`` (a needle step adds its nodes to the supports') gives the set the
    constructor builds from the concatenated arrays, turned frames included, and the same
    errors: a node in both sets, a frame that is not orthonormal, a non-finite value."""
    rng = np.random.default_rng(3)
    supports = NodalConstraints.fixed(np.arange(10))
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    nodes = np.array([12, 15, 11])
    frames = np.stack([Q, np.eye(3), Q])
    mask = np.array([[False, True, True], [True, True, True], [True, False, True]])
    values = rng.normal(size=(3, 3))
    got = supports.joined(nodes, frames, mask, values)
    want = NodalConstraints(
        np.r_[supports.nodes, nodes],
        np.concatenate([supports.frames, frames]),
        np.concatenate([supports.prescribed, mask]),
        np.concatenate([supports.values, values]),
    )
    for name in ("nodes", "frames", "prescribed", "values"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
        assert not getattr(got, name).flags.writeable
    for a, b in zip(got._turned, want._turned, strict=True):
        np.testing.assert_array_equal(a, b)
    assert got.rotated and not supports.rotated
    np.testing.assert_array_equal(got.prescribed_dofs(), want.prescribed_dofs())
    with pytest.raises(ValueError, match="more than once"):
        supports.joined([3], np.eye(3), [True, True, True], np.zeros(3))
    with pytest.raises(ValueError, match="orthonormal"):
        supports.joined([20], 2.0 * np.eye(3), [True, True, True], np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        supports.joined([20], np.eye(3), [True, True, True], [np.nan, 0.0, 0.0])
