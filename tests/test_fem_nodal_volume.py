"""The averaged-nodal-volume tet: derivatives, homogeneous closed forms, and no volumetric locking.

The locking test is Lame's thick-walled tube under internal pressure (plane strain), whose radial
displacement is known in closed form; at nu = 0.49 plain linear tets come out too stiff, the
nodal-volume tets do not, and at nu = 0.3 (no locking) the two agree.
"""

import numpy as np
import pytest

import needleplan as npl
from conftest import box_mesh
from needleplan.fem import LinearElastic, NeoHookean, NodalConstraints
from needleplan.fem.materials import lame_from_young_poisson
from needleplan.fem.nodal_volume import NodalVolumeAssembler
from needleplan.mesh.tetmesh import TetMesh, signed_volumes

LAM, MU = 0.98, 0.0201  # prostate, MPa


@pytest.fixture(scope="module")
def two_material_mesh():
    mesh = box_mesh((3, 3, 3), (10.0, 10.0, 10.0))
    c = mesh.centroids()
    regions = (c[:, 0] > 5.0).astype(np.int64)
    return TetMesh(mesh.nodes, mesh.tets, regions=regions, node_sets=mesh.node_sets)


@pytest.mark.parametrize("beta", [0.0, None, 0.3, 1.0])
@pytest.mark.parametrize("law", [NeoHookean, LinearElastic])
def test_force_is_energy_gradient_and_tangent_is_force_derivative(
    two_material_mesh, law, beta, rng
):
    mesh = two_material_mesh
    lam = np.where(mesh.regions == 1, 0.98, 0.33)
    mu = np.where(mesh.regions == 1, 0.0201, 0.0067)
    asm = NodalVolumeAssembler(mesh.nodes, mesh.tets, law(lam=lam, mu=mu), stabilization=beta)
    u = rng.normal(scale=0.2, size=3 * mesh.n_nodes)
    d = rng.normal(size=u.size)
    eps = 1e-6
    f, K = asm.force_and_tangent(u)
    de = (asm.strain_energy(u + eps * d) - asm.strain_energy(u - eps * d)) / (2 * eps)
    assert de == pytest.approx(f @ d, rel=1e-7)
    df = (asm.internal_force(u + eps * d) - asm.internal_force(u - eps * d)) / (2 * eps)
    assert np.linalg.norm(df - K @ d) <= 1e-7 * np.linalg.norm(K @ d)
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()
    # the interface nodes average each material separately: more groups than nodes
    assert asm.n_groups > mesh.n_nodes


def test_homogeneous_uniaxial_stretch_matches_closed_form():
    """F = diag(l, t, t) with free lateral faces: t from the closed form, P_11 from it."""
    mesh = box_mesh((3, 3, 3), (10.0, 10.0, 10.0))
    l = 0.8
    t = np.sqrt(np.roots([LAM * l**2, MU - LAM * l, -MU]).max())
    sets = mesh.node_sets
    mask = np.zeros((mesh.n_nodes, 3), bool)
    values = np.zeros((mesh.n_nodes, 3))
    mask[sets["xmin"], 0] = mask[sets["xmax"], 0] = True
    values[sets["xmax"], 0] = 10.0 * (l - 1)
    mask[sets["ymin"], 1] = mask[sets["zmin"], 2] = True
    held = np.flatnonzero(mask.any(axis=1))
    cons = NodalConstraints.components(held, mask[held], values[held])
    res = npl.solve_static(
        mesh,
        NeoHookean(lam=LAM, mu=MU),
        np.zeros(0, np.int64),
        np.zeros((0, 3)),
        constraints=cons,
        element="nodal_volume_tet",
    )
    F = np.diag([l, t, t])
    expected = mesh.nodes @ (F - np.eye(3)).T
    assert np.abs(res.displacement - expected).max() < 1e-7
    p11 = MU * (l - t**2 / l)
    force = res.reaction[sets["xmax"], 0].sum()
    assert force == pytest.approx(p11 * 100.0, rel=1e-7)


def tube_mesh(nr, nt, a=10.0, b=20.0, thickness=2.0):
    """Quarter of a thick-walled tube a <= r <= b, 0 <= theta <= 90 deg, one layer in z."""
    box = box_mesh((nr, nt, 1), (b - a, np.pi / 2, thickness), origin=(a, 0.0, 0.0))
    r, th, z = box.nodes.T
    nodes = np.column_stack([r * np.cos(th), r * np.sin(th), z])
    tets = box.tets.copy()
    neg = signed_volumes(nodes, tets) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return TetMesh(nodes, tets), r


def lame_tube_inner_displacement(p, a, b, young, nu):
    """Radial displacement (mm) of the inner wall, plane strain (Lame)."""
    return (1 + nu) * p * a**2 / (young * (b**2 - a**2)) * ((1 - 2 * nu) * a + b**2 / a)


def tube_inner_displacement(element, nu, nr=4, nt=8):
    young, p = 0.06, 1e-4
    mesh, r = tube_mesh(nr, nt)
    lam, mu = lame_from_young_poisson(young, nu)
    x = mesh.nodes
    tol = 1e-9
    on_x0 = np.flatnonzero(np.abs(x[:, 0]) < tol)  # theta = 90 deg: u_x = 0
    on_y0 = np.flatnonzero(np.abs(x[:, 1]) < tol)  # theta = 0: u_y = 0
    mask = np.zeros((mesh.n_nodes, 3), bool)
    mask[:, 2] = True  # plane strain
    mask[on_x0, 0] = True
    mask[on_y0, 1] = True
    cons = NodalConstraints.components(np.arange(mesh.n_nodes), mask)
    # consistent pressure loads on the inner wall (reference configuration; small strain)
    faces = mesh.boundary_faces()
    inner = np.all(np.abs(r[faces] - 10.0) < tol, axis=1)
    xf = x[faces[inner]]
    area_normal = 0.5 * np.cross(xf[:, 1] - xf[:, 0], xf[:, 2] - xf[:, 0])  # outward of body
    forces = np.zeros((mesh.n_nodes, 3))
    for k in range(3):
        np.add.at(forces, faces[inner][:, k], -p * area_normal / 3.0)
    res = npl.solve_static(
        mesh,
        LinearElastic(lam=lam, mu=mu),
        np.zeros(0, np.int64),
        np.zeros((0, 3)),
        forces=forces,
        constraints=cons,
        element=element,
    )
    ids = np.flatnonzero(np.abs(r - 10.0) < tol)
    ur = np.einsum("ki,ki->k", res.displacement[ids, :2], x[ids, :2] / 10.0)
    return float(ur.mean()), lame_tube_inner_displacement(p, 10.0, 20.0, young, nu)


def test_no_volumetric_locking_at_nu_049(monkeypatch):
    import needleplan.fem.nodal_volume as nv

    monkeypatch.setattr(nv, "STABILIZATION", 0.0)  # the pure nodal average
    plain, exact = tube_inner_displacement("linear_tet", 0.49)
    nodal, _ = tube_inner_displacement("nodal_volume_tet", 0.49)
    err_plain = abs(plain - exact) / exact
    err_nodal = abs(nodal - exact) / exact
    assert plain < exact  # locking: too stiff
    assert err_nodal < 0.05
    assert err_nodal < err_plain / 3


def test_stabilization_keeps_most_of_the_locking_away(monkeypatch):
    """beta = 0.2 on an 8x16 tube: within 4 %, and under half plain tets' error."""
    import needleplan.fem.nodal_volume as nv

    monkeypatch.setattr(nv, "STABILIZATION", 0.2)
    plain, exact = tube_inner_displacement("linear_tet", 0.49, nr=8, nt=16)
    blend, _ = tube_inner_displacement("nodal_volume_tet", 0.49, nr=8, nt=16)
    err_plain, err_blend = abs(plain - exact) / exact, abs(blend - exact) / exact
    assert err_blend < 0.04
    assert err_blend < 0.5 * err_plain


def test_both_elements_agree_without_locking_at_nu_03():
    plain, exact = tube_inner_displacement("linear_tet", 0.3)
    nodal, _ = tube_inner_displacement("nodal_volume_tet", 0.3)
    assert abs(plain - exact) / exact < 0.05
    assert abs(nodal - exact) / exact < 0.05
    assert abs(plain - nodal) / exact < 0.05


@pytest.mark.parametrize("beta", [0.0, 0.2])
def test_mesh_refinement_converges_nodal_volume_tube(monkeypatch, beta):
    """Error falls under refinement (halving the element size at least halves it)."""
    import needleplan.fem.nodal_volume as nv

    monkeypatch.setattr(nv, "STABILIZATION", beta)
    coarse, exact = tube_inner_displacement("nodal_volume_tet", 0.49, nr=2, nt=4)
    fine, _ = tube_inner_displacement("nodal_volume_tet", 0.49, nr=4, nt=8)
    assert abs(fine - exact) < 0.5 * abs(coarse - exact)


def test_full_stabilization_is_the_plain_linear_tet(two_material_mesh, rng):
    """beta = 1 puts the whole volumetric energy back on the elements: plain linear tets."""
    mesh = two_material_mesh
    law = NeoHookean(lam=np.where(mesh.regions == 1, 0.98, 0.33), mu=0.0067)
    blend = NodalVolumeAssembler(mesh.nodes, mesh.tets, law, stabilization=1.0)
    plain = npl.fem.Assembler(mesh.nodes, mesh.tets, law)
    u = rng.normal(scale=0.2, size=3 * mesh.n_nodes)
    f1, K1 = blend.force_and_tangent(u)
    f0, K0 = plain.force_and_tangent(u)
    assert np.abs(f1 - f0).max() <= 1e-12 * np.abs(f0).max()
    assert abs(K1 - K0).max() <= 1e-12 * abs(K0).max()
    assert blend.strain_energy(u) == pytest.approx(plain.strain_energy(u), rel=1e-12)
    with pytest.raises(ValueError, match="stabilization"):
        NodalVolumeAssembler(mesh.nodes, mesh.tets, law, stabilization=1.5)


@pytest.mark.parametrize("element", ["linear_tet", "nodal_volume_tet"])
def test_moving_a_node_updates_only_its_elements_to_the_fresh_values(two_material_mesh, element):
    """``set_reference(nodes, elements)`` (a relocation moves one node) computes the shape
    gradients and volumes of the given elements again and keeps the others': the same arrays,
    forces and nodal volumes to the bit as setting the whole reference afresh."""
    from needleplan.fem.nodal_volume import make_assembler

    mesh = two_material_mesh
    lam = np.where(mesh.regions == 1, LAM, 0.33)
    mu = np.where(mesh.regions == 1, MU, 0.0067)
    law = NeoHookean(lam=lam, mu=mu)
    asm = make_assembler(mesh.nodes, mesh.tets, law, element)
    fresh = make_assembler(mesh.nodes, mesh.tets, law, element)
    G_before = asm.G.copy()
    old_G = asm.G  # an earlier holder keeps its array
    node = int(np.argmin(np.linalg.norm(mesh.nodes - mesh.nodes.mean(axis=0), axis=1)))
    moved = mesh.nodes.copy()
    moved[node] += [0.4, -0.3, 0.2]
    touched = np.flatnonzero(np.any(mesh.tets == node, axis=1))
    asm.set_reference(moved, touched)
    fresh.set_reference(moved)
    np.testing.assert_array_equal(asm.G, fresh.G)
    np.testing.assert_array_equal(asm.V, fresh.V)
    assert asm.force_scale == fresh.force_scale
    assert not np.array_equal(asm.G[touched], G_before[touched])
    np.testing.assert_array_equal(old_G, G_before)
    u = np.random.default_rng(3).normal(scale=0.1, size=3 * mesh.n_nodes)
    np.testing.assert_array_equal(asm.internal_force(u), fresh.internal_force(u))
    if element == "nodal_volume_tet":
        np.testing.assert_array_equal(asm.group_volume, fresh.group_volume)
