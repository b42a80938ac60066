"""Patterns computed from a mesh's connectivity once per mesh, and never from a stale one."""

import gc

import numpy as np
import pytest

from needleplan import _arraycache
from needleplan.fem import assembly
from needleplan.fem.assembly import block_csr_pattern, connectivity_cached
from needleplan.fem.materials import NeoHookean
from needleplan.fem.nodal_volume import NodalVolumeAssembler
from needleplan.mesh.phantom import box_with_ellipsoid


@pytest.fixture(scope="module")
def mesh():
    return box_with_ellipsoid(element_size_mm=12.0)


def test_a_meshs_connectivity_computes_once_and_its_values_are_read_only(mesh):
    calls = []

    def compute():
        calls.append(1)
        return block_csr_pattern(mesh.tets, mesh.n_nodes)

    first = connectivity_cached(mesh.tets, ("test", mesh.n_nodes), compute)
    again = connectivity_cached(mesh.tets, ("test", mesh.n_nodes), compute)
    assert again is first and calls == [1]
    assert not first[0].flags.writeable and not first[2].flags.writeable
    # another key is another value
    connectivity_cached(mesh.tets, ("test", mesh.n_nodes + 1), compute)
    assert calls == [1, 1]


def test_writable_or_large_connectivities_are_computed_every_time(mesh, monkeypatch):
    calls = []
    tets = mesh.tets.copy()  # writable: its contents may change between calls
    for _ in range(2):
        connectivity_cached(tets, "w", lambda: calls.append(1))
    assert calls == [1, 1]
    monkeypatch.setattr(assembly, "CACHED_ELEMENTS_MAX", mesh.n_elements - 1)
    for _ in range(2):
        connectivity_cached(mesh.tets, "large", lambda: calls.append(1))
    assert calls == [1, 1, 1, 1]


def test_a_value_holding_its_keys_memory_is_not_kept(mesh):
    """A value that refers to the arrays it is keyed on would keep them alive for ever."""
    calls = []

    def view():
        calls.append(1)
        return (mesh.tets[:2],)

    for _ in range(2):
        connectivity_cached(mesh.tets, "a view of the key", view)
    assert calls == [1, 1]


def test_an_entry_goes_with_its_connectivity(mesh):
    tets = mesh.tets.copy()
    tets.setflags(write=False)
    connectivity_cached(tets, "gone", lambda: (np.arange(3),))
    key = (id(tets), "gone")
    assert key in _arraycache._VALUES
    del tets
    gc.collect()
    assert key not in _arraycache._VALUES


def test_assemblers_on_one_mesh_share_patterns_and_give_the_same_forces(mesh):
    law = NeoHookean(lam=0.4, mu=0.02)
    a = NodalVolumeAssembler(mesh.nodes, mesh.tets, law)
    b = NodalVolumeAssembler(mesh.nodes, mesh.tets, law)
    assert a._coo_to_csr is b._coo_to_csr and a._b_map is b._b_map
    # a fresh computation (a writable copy of the connectivity is not cached) agrees
    c = NodalVolumeAssembler(mesh.nodes, mesh.tets.copy(), law)
    np.testing.assert_array_equal(a._coo_to_csr, c._coo_to_csr)
    np.testing.assert_array_equal(a._b_indices, c._b_indices)
    np.testing.assert_array_equal(a.corner_group, c.corner_group)
    u = 1e-2 * np.sin(mesh.nodes / 13.0).reshape(-1)
    fa, Ka = a.force_and_tangent(u)
    fc, Kc = c.force_and_tangent(u)
    np.testing.assert_array_equal(fa, fc)
    assert abs(Ka - Kc).max() == 0.0
