"""The component-major numpy forces against the element-major numpy path and the energy."""

import numpy as np
import pytest

from needleplan.errors import ElementInversionError
from needleplan.fem import Assembler, NeoHookean
from needleplan.fem.nodal_volume import NodalVolumeAssembler
from needleplan.mesh.phantom import box_with_ellipsoid


@pytest.fixture
def numpy_path(monkeypatch):
    monkeypatch.setenv("NEEDLEPLAN_NUMBA", "0")


def _element_major_force(asm, u, lam, extra=None):
    F = asm.deformation_gradient(u)
    f, _ = asm.material.element_kernels(F, asm.G, lam, asm.mu, want_tangent=False)
    if extra is not None:
        f = f + extra
    fe = (f * asm.V[:, None, None]).reshape(-1, 12)
    return np.bincount(asm.element_dofs.ravel(), weights=fe.ravel(), minlength=asm.n_dofs)


def _case(rng, element_size_mm=15.0, amplitude=0.5):
    mesh = box_with_ellipsoid(element_size_mm=element_size_mm)
    lam = np.where(mesh.regions == 1, 0.98, 0.33)
    mu = np.where(mesh.regions == 1, 0.0201, 0.0067)
    x = mesh.nodes
    u = amplitude * np.sin(x / 17.0) * (x[:, 2:3] / 60.0) + 0.05 * rng.standard_normal(x.shape)
    return mesh, NeoHookean(lam=lam, mu=mu), u.reshape(-1)


def test_plain_tet_forces_by_component_are_the_element_major_ones(numpy_path, rng):
    mesh, material, u = _case(rng)
    asm = Assembler(mesh.nodes, mesh.tets, material)
    f = asm.internal_force(u)
    f_ref = _element_major_force(asm, u, asm.lam)
    np.testing.assert_allclose(f, f_ref, rtol=0, atol=1e-13 * np.abs(f_ref).max())
    f_t, _ = asm.force_and_tangent(u)  # the tangent's path (element-major) gives the same
    np.testing.assert_allclose(f, f_t, rtol=0, atol=1e-13 * np.abs(f_ref).max())


@pytest.mark.parametrize("beta", [0.0, 0.3])
def test_nodal_volume_forces_by_component_are_the_element_major_ones(numpy_path, rng, beta):
    mesh, material, u = _case(rng)
    asm = NodalVolumeAssembler(mesh.nodes, mesh.tets, material, beta)
    f = asm.internal_force(u)
    f_ref, _ = asm.force_and_tangent(u)
    assert np.abs(f_ref).max() > 1e-4
    np.testing.assert_allclose(f, f_ref, rtol=0, atol=1e-13 * np.abs(f_ref).max())


def test_forces_by_component_are_the_energy_gradient(numpy_path, rng):
    """Central differences of the strain energy along random directions (plain tets)."""
    mesh, material, u = _case(rng, element_size_mm=20.0, amplitude=0.3)
    asm = Assembler(mesh.nodes, mesh.tets, material)
    f = asm.internal_force(u)
    h = 1e-5
    for _ in range(3):
        d = rng.standard_normal(u.size)
        fd = (asm.strain_energy(u + h * d) - asm.strain_energy(u - h * d)) / (2 * h)
        assert fd == pytest.approx(f @ d, rel=1e-6)


def test_forces_by_component_refuse_inverted_elements(numpy_path):
    mesh = box_with_ellipsoid(element_size_mm=20.0)
    asm = Assembler(mesh.nodes, mesh.tets, NeoHookean(lam=1.0, mu=0.1))
    u = (-2.0 * mesh.nodes).reshape(-1)  # x -> -x: every element inverted
    with pytest.raises(ElementInversionError, match="inverted"):
        asm.internal_force(u)
    # a moved reference: the component-major arrays follow it
    moved = mesh.nodes * 1.1
    asm.set_reference(moved)
    u = 0.01 * np.ones(asm.n_dofs)
    np.testing.assert_allclose(
        asm.internal_force(u), _element_major_force(asm, u, asm.lam), atol=1e-13
    )
