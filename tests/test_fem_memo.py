"""LastEvaluation: repeats an assembler's last evaluation, exactly, and only for the same u."""

import numpy as np
import pytest

from conftest import FAST_EMBEDDED as FAST
from conftest import box_mesh
from needleplan.fem import NeoHookean
from needleplan.fem.memo import LastEvaluation
from needleplan.fem.nodal_volume import NodalVolumeAssembler
from needleplan.insertion import simulate_insertion
from needleplan.scenario import load_scenario


class Counting:
    """An assembler that counts its evaluations."""

    def __init__(self, base):
        self.base, self.calls = base, 0

    def __getattr__(self, name):
        return getattr(self.base, name)

    def force_and_tangent(self, u):
        self.calls += 1
        return self.base.force_and_tangent(u)

    def internal_force(self, u):
        self.calls += 1
        return self.base.internal_force(u)

    def set_reference(self, nodes):
        self.base.set_reference(nodes)


@pytest.fixture()
def counted():
    mesh = box_mesh((2, 2, 2), (10.0, 10.0, 10.0))
    base = NodalVolumeAssembler(mesh.nodes, mesh.tets, NeoHookean(lam=0.98, mu=0.0201))
    return base, Counting(base)


def test_same_displacement_is_not_assembled_twice(counted):
    base, counter = counted
    memo = LastEvaluation(counter)
    u = np.random.default_rng(1).normal(scale=0.3, size=base.n_dofs)
    f1, K1 = memo.force_and_tangent(u)
    f2, K2 = memo.force_and_tangent(u.copy())  # equal values, another array
    f3 = memo.internal_force(u)
    assert counter.calls == 1
    f_ref, K_ref = base.force_and_tangent(u)
    for f in (f1, f2, f3):
        np.testing.assert_array_equal(f, f_ref)
    assert abs(K2 - K_ref).max() == 0.0 and K1 is K2
    f2[:] = 0.0  # a caller's change does not reach the memory
    np.testing.assert_array_equal(memo.internal_force(u), f_ref)
    assert memo.n_dofs == base.n_dofs  # everything else is the wrapped assembler's


def test_another_displacement_or_reference_is_assembled_again(counted):
    base, counter = counted
    memo = LastEvaluation(counter)
    u = np.random.default_rng(2).normal(scale=0.3, size=base.n_dofs)
    memo.force_and_tangent(u)
    v = u.copy()
    v[5] += 1e-12  # any change at all
    f_v, _ = memo.force_and_tangent(v)
    assert counter.calls == 2
    np.testing.assert_array_equal(f_v, base.force_and_tangent(v)[0])
    memo.set_reference(base.reference_nodes)
    memo.force_and_tangent(v)
    assert counter.calls == 3


def test_an_embedded_insertion_is_unchanged_by_the_memory(monkeypatch):
    """The memory only saves assemblies: the insertion's every number is the same."""
    import needleplan.embedded as em

    p = load_scenario(None, [*FAST, 'material.element="nodal_volume_tet"']).build()
    a = simulate_insertion(p.tissue, p.pose, p.law, p.targets, p.settings)
    monkeypatch.setattr(em, "LastEvaluation", lambda asm: asm)  # no memory
    b = simulate_insertion(p.tissue, p.pose, p.law, p.targets, p.settings)
    np.testing.assert_array_equal(a.displacement, b.displacement)
    assert [s.newton_iterations for s in a.steps] == [s.newton_iterations for s in b.steps]
