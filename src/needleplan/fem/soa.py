"""Neo-Hookean element forces in numpy, component-major (the numpy path's fast forces).

The element arrays of :class:`~needleplan.fem.assembly.Assembler` are element-major (``G`` is
(m, 4, 3)): a batched 3 x 3 product then costs numpy a small matrix per element, and reading
one component of every element strides through memory. Here every quantity is stored by
component, each component a contiguous (m,) array (``G_t`` is (4, 3, m)), so that the
deformation gradient, its cofactor inverse and the spatial gradients are a few dozen whole-array
operations: about 4x faster than the element-major path for the same formulas (those of
:meth:`needleplan.fem.materials.NeoHookean.element_kernels`, spatial form, with the volumetric
part through a pressure, as in :mod:`needleplan.fem.compiled`)::

    f_ai = mu (G F^T)_ai - mu s_ai + p J s_ai,    s = G F^-1,

with ``p = lambda (J - 1)`` for plain tets and the averaged pressure for the nodal-volume tet.
Used for forces only, when numba is not installed (the compiled kernels do the same in one
loop); tangents keep the element-major path. Units: mm, N, MPa.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needleplan.fem.materials import _check_positive, adjugate_and_determinant

Array = NDArray[np.float64]

__all__ = ["ComponentMajor", "deviatoric_forces"]


@dataclass(frozen=True, eq=False)
class ComponentMajor:
    """An assembler's element arrays by component.

    Attributes
    ----------
    tets_t : (4, m) int, connectivity by corner
    G_t : (4, 3, m) 1/mm, reference shape-function gradients ``G_t[a, j, e] = G[e, a, j]``
    dofs_t : (4, 3, m) int, global dof of every corner and component
    """

    tets_t: NDArray[np.int64]
    G_t: Array
    dofs_t: NDArray[np.int64]

    @classmethod
    def of(cls, tets: NDArray[np.int64], G: Array) -> ComponentMajor:
        """From connectivity (m, 4) and gradients (m, 4, 3)."""
        tets_t = np.ascontiguousarray(np.asarray(tets, dtype=np.int64).T)
        G_t = np.ascontiguousarray(np.transpose(G, (1, 2, 0)))
        dofs_t = np.ascontiguousarray(3 * tets_t[:, None, :] + np.arange(3)[None, :, None])
        return cls(tets_t, G_t, dofs_t)

    def scatter(self, f: Array, n_dofs: int) -> Array:
        """Sum element terms (4, 3, m) into global dofs (n_dofs,)."""
        return np.bincount(self.dofs_t.ravel(), weights=f.ravel(), minlength=n_dofs)


def deviatoric_forces(cm: ComponentMajor, u: Array, mu: Array) -> tuple[Array, Array, Array]:
    """Per-unit-volume deviatoric forces, Jacobians and spatial gradients at displacements u.

    Parameters
    ----------
    cm : ComponentMajor
    u : (3n,) mm
    mu : (m,) MPa

    Returns
    -------
    f_dev : (4, 3, m) MPa/mm, ``mu (G F^T - s)``
    J : (m,), det F (raises ElementInversionError where J <= 0)
    s : (4, 3, m) 1/mm, spatial gradients ``G F^-1``; a pressure p adds ``p J s`` to the forces
    """
    u_t = np.ascontiguousarray(np.asarray(u, dtype=np.float64).reshape(-1, 3).T)  # (3, n)
    ue = np.take(u_t, cm.tets_t, axis=1)  # (3, 4, m): ue[i, a] = u_i of corner a
    F = np.einsum("iam,ajm->ijm", ue, cm.G_t)
    F[0, 0] += 1.0
    F[1, 1] += 1.0
    F[2, 2] += 1.0
    adj, J = adjugate_and_determinant(F)
    _check_positive(J)
    Finv = np.array(adj) / J  # (3, 3, m)
    s = np.einsum("ajm,jim->aim", cm.G_t, Finv)
    f_dev = np.einsum("ajm,ijm->aim", cm.G_t, F)
    f_dev -= s
    f_dev *= mu
    return f_dev, J, s
