"""Linear tets without volumetric locking: the volume change averaged over the elements at a node.

Linear tetrahedra lock when the material is nearly incompressible (the paper's tissue has
nu = 0.49, lambda / mu = 49): with one volume constraint per element and about five elements per
node, the mesh has barely more displacement freedom than constraints and comes out too stiff.
The averaged-nodal-volume formulation (Bonet and Burton 1998, "A simple average nodal pressure
tetrahedral element for incompressible and nearly incompressible dynamic explicit applications")
keeps the deviatoric part of the energy per element and evaluates the volumetric part at the
nodes, from the volume change averaged over the elements around each node::

    Pi(u) = sum_e V_e W(F_e; lambda = 0) + sum_g V_g lambda_g / 2 theta_g^2,
    theta_g = (1 / V_g) sum_{(e, a) in g} (V_e / 4) theta_e,    V_g = sum_{(e, a) in g} V_e / 4

``theta_e`` is the law's volume measure (``J - 1`` for the neo-Hookean law of the paper, whose
volumetric energy is ``lambda / 2 (J - 1)^2``; ``tr eps`` for linear elasticity). A group ``g``
is one node together with one material (elements with the same lambda), so a node on the
prostate interface averages each side separately and the two regions keep their own bulk
moduli. The energy is exact for homogeneous deformations (every theta equal), so every
closed-form homogeneous solution is reproduced exactly, as with plain linear tets.

The internal force stays element-local (``V_e pbar_e dtheta_e``, ``pbar_e`` the mean of the
nodal pressures ``lambda_g theta_g`` of the element's corners); the tangent gains the term
``sum_g (lambda_g / V_g) b_g b_g^T`` that couples the nodes around a node (two rings of the mesh
graph), assembled as ``B^T diag(lambda / V) B`` from a fixed pattern of ``B``. The tangent
carries its one-ring parts (:mod:`needleplan.fem.condensed`), so solvers with a
nested-dissection ordering factor the sparser mixed (displacement-pressure) form instead.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan.fem.assembly import Assembler, connectivity_cached, csr_pattern
from needleplan.fem.compiled import PressureKernels, pressure_kernels_for
from needleplan.fem.condensed import CondensedParts, attach_parts
from needleplan.fem.materials import Material, NeoHookean, isotropic_stiffness
from needleplan.fem.soa import deviatoric_forces

Array = NDArray[np.float64]


#: [choice] Default share ``beta`` of the element-wise volumetric energy blended into the
#: nodal average: ``Pi_vol = (1 - beta) sum_g V_g lambda_g / 2 theta_g^2 + beta sum_e V_e
#: lambda_e / 2 theta_e^2`` (beta = 1: plain linear tets). The pure nodal average (beta = 0)
#: leaves element-level volume modes restrained by the shear modulus alone. With a single contact
#: ball those modes let the cut drift off the needle on meshes graded along it (set 5, 2624-node
#: band, contact radius 10 mm: error 28.7 / 17.9 / 12.1 / 9.1 mm for beta = 0 / 0.05 / 0.2 / 1),
#: which is why beta = 0.2 was the default for a while. The drift was the contact model's (plain
#: tets drift too, one refinement later); with the needle holding the cut at its own radius
#: (needleplan.embedded) the pure average converges on band meshes (set 5: 8.65 / 8.70 mm on
#: 5 / 3.3 mm band cells) and beats beta = 0.2 on uniform ones (docs/convergence.md, section 5).
#: Lame's tube at nu = 0.49 (4x8 and 8x16 cells) is off by 3.2 / 0.8 % at beta = 0, 8.4 /
#: 2.6 % at beta = 0.2 and 16.5 / 7.3 % for plain tets.
STABILIZATION = 0.0


class NodalVolumeAssembler(Assembler):
    """Assembler of the averaged-nodal-volume linear tet (same interface as :class:`Assembler`).

    Parameters
    ----------
    nodes : array (n, 3)
        Reference coordinates, mm.
    tets : array of int (m, 4)
        Positively oriented connectivity.
    material : Material
        A law that provides :meth:`Material.volumetric_measure` (neo-Hookean, linear).
    """

    def __init__(
        self,
        nodes: Array,
        tets: NDArray[np.int64],
        material: Material,
        stabilization: float | None = None,
    ) -> None:
        super().__init__(nodes, tets, material)
        beta = STABILIZATION if stabilization is None else float(stabilization)
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"stabilization must lie in [0, 1], got {stabilization!r}")
        self.beta = beta
        self._zero = np.zeros_like(self.lam)
        # groups: (node, material) pairs, and the pattern of B: the connectivity's and the
        # materials' (the same for every simulation on a mesh: computed once per mesh)
        lam = np.ascontiguousarray(self.lam, dtype=np.float64)
        (
            self.corner_group,
            self.n_groups,
            self._b_map,
            self._b_nnz,
            self._b_indices,
            self._b_indptr,
        ) = connectivity_cached(
            self.tets, ("nodal_volume_groups", lam.tobytes()), lambda: self._groups(lam)
        )
        self.group_lam = np.zeros(self.n_groups)
        self.group_lam[self.corner_group] = self.lam[:, None]
        self._group_volumes()

    def set_reference(self, nodes: Array, elements: NDArray[np.int64] | None = None) -> None:
        """Set (or move) the reference coordinates (n, 3) mm (``elements``: as the base's)."""
        super().set_reference(nodes, elements)
        if hasattr(self, "corner_group"):
            self._group_volumes()

    def _group_volumes(self) -> None:
        w = np.repeat(self.V / 4.0, 4)
        self.group_volume = np.bincount(
            self.corner_group.ravel(), weights=w, minlength=self.n_groups
        )

    def _groups(self, lam: Array) -> tuple[Any, ...]:
        """Corner groups (m, 4), their number, and B's CSR pattern (map, nnz, indices, indptr).

        A group is a (node, material) pair. B[g, dof] = sum over corners (e, a) of group g of
        V_e / 4 * dtheta_e / du_dof.
        """
        _, material_id = np.unique(lam, return_inverse=True)
        n_mat = int(material_id.max(initial=0)) + 1
        keys = self.tets * n_mat + material_id[:, None]
        group_keys, corner_group = np.unique(keys.ravel(), return_inverse=True)
        corner_group = corner_group.reshape(self.tets.shape)
        n_groups = int(group_keys.size)
        rows = np.repeat(corner_group, 12, axis=1).ravel()  # (m*4*12,)
        cols = np.tile(self.element_dofs, (1, 4)).ravel()
        return (corner_group, n_groups, *csr_pattern(rows, cols, n_groups, self.n_dofs))

    # ------------------------------------------------------------------ volumetric part
    def nodal_volume_change(self, u: Array) -> Array:
        """Averaged volume change theta_g (n_groups,) of every (node, material) group."""
        theta, _, _ = self.material.volumetric_measure(
            self.deformation_gradient(u), self.G, want_second=False
        )
        return self._average(theta)

    def _average(self, theta: Array) -> Array:
        w = np.repeat(self.V * theta / 4.0, 4)
        return np.bincount(self.corner_group.ravel(), weights=w, minlength=self.n_groups) / (
            self.group_volume
        )

    def _element_pressure(self, theta_g: Array, theta: Array) -> Array:
        """Element pressure (m,) MPa: the blend ``(1 - beta) pbar_e + beta lambda_e theta_e``.

        ``pbar_e`` is the mean nodal pressure ``lambda_g theta_g`` over the element's corners.
        """
        pbar = (self.group_lam * theta_g)[self.corner_group].mean(axis=1)
        if self.beta == 0.0:
            return pbar
        return (1.0 - self.beta) * pbar + self.beta * self.lam * theta

    # ------------------------------------------------------------------ global quantities
    def _compiled(self) -> PressureKernels | None:
        # looked up per call (cheap), so NEEDLEPLAN_NUMBA=0 and pickling behave as for Assembler
        return pressure_kernels_for(self)

    def _compiled_terms(
        self, kern: PressureKernels, u: Array, want_tangent: bool
    ) -> tuple[Array, Array | None, Array | None]:
        """Forces, element-block data and (with the tangent) dtheta, compiled."""
        theta = kern.theta(u)
        pbar = kern.averaged_pressure(theta)
        return kern.element_terms(
            u, pbar, self.beta * self.lam, want_tangent, want_dtheta=want_tangent
        )

    def internal_force(self, u: Array) -> Array:
        """Internal nodal forces (3n,) N."""
        if (kern := self._compiled()) is not None:  # numba, when installed
            return self._compiled_terms(kern, u, False)[0]
        if type(self.material) is NeoHookean:  # component-major numpy forces
            cm = self.component_major()
            f_dev, J, s = deviatoric_forces(cm, u, self.mu)
            pbar = self._element_pressure(self._average(J - 1.0), J - 1.0)
            f_dev += (pbar * J) * s
            f_dev *= self.V
            return cm.scatter(f_dev, self.n_dofs)
        F = self.deformation_gradient(u)
        f, _ = self.material.element_kernels(F, self.G, self._zero, self.mu, want_tangent=False)
        theta, dtheta, _ = self.material.volumetric_measure(F, self.G, want_second=False)
        pbar = self._element_pressure(self._average(theta), theta)
        fe = ((f + pbar[:, None, None] * dtheta) * self.V[:, None, None]).reshape(-1, 12)
        return np.bincount(self.element_dofs.ravel(), weights=fe.ravel(), minlength=self.n_dofs)

    def _numpy_terms(self, u: Array) -> tuple[Array, Array, Array]:
        """Forces (3n,) N, element-block CSR data (nnz,) N/mm and dtheta (m, 4, 3) at u."""
        F = self.deformation_gradient(u)
        f, _ = self.material.element_kernels(F, self.G, self._zero, self.mu, want_tangent=False)
        theta, dtheta, _ = self.material.volumetric_measure(F, self.G, want_second=False)
        theta_g = self._average(theta)
        pbar = self._element_pressure(theta_g, theta)
        fe = ((f + pbar[:, None, None] * dtheta) * self.V[:, None, None]).reshape(-1, 12)
        force = np.bincount(self.element_dofs.ravel(), weights=fe.ravel(), minlength=self.n_dofs)
        # The element block in one pass: every term is a combination of mu (G_a . G_b) d_ik,
        # s_ak s_bi and s_ai s_bk with the spatial gradients s (the reference G for the linear
        # model). Deviatoric part (lambda = 0): mu, c1 = mu; pressure times d2J/du2 =
        # J (s_ai s_bk - s_ak s_bi); the element-wise share beta lambda (dJ/du)(dJ/du)^T =
        # beta lambda J^2 s_ai s_bk.
        if self.material.nonlinear:
            J = theta + 1.0
            s = dtheta / J[:, None, None]
            c1 = self.mu - pbar * J
            c2 = pbar * J + self.beta * self.lam * J**2
        else:
            s = dtheta  # = G
            c1 = self.mu
            c2 = self.beta * self.lam
        Ke = isotropic_stiffness(self.G, s, self.mu, c1, c2).reshape(-1, 144)
        Ke = Ke * self.V[:, None]
        data = np.bincount(self._coo_to_csr, weights=Ke.ravel(), minlength=self._nnz)
        return force, data, dtheta

    #: it gives tangents with the coupling unsummed on request (see needleplan.fem.condensed)
    condensed_tangent = True

    def force_and_tangent(self, u: Array, summed: bool = True) -> tuple[Array, sp.csr_matrix]:
        """Internal forces (3n,) N and the consistent tangent (3n, 3n) N/mm.

        The tangent carries its condensed parts; ``summed=False``: the matrix is the one-ring
        part only, marked unsummed (:mod:`needleplan.fem.condensed`), when parts exist.
        """
        if (kern := self._compiled()) is not None:  # numba, when installed
            force, data, dtheta = self._compiled_terms(kern, u, True)
            assert dtheta is not None
            b_data = kern.corner_rows(dtheta)
        else:
            force, data, dtheta = self._numpy_terms(u)
            b_vals = (dtheta.reshape(-1, 1, 12) * (self.V / 4.0)[:, None, None]).repeat(4, axis=1)
            b_data = np.bincount(self._b_map, weights=b_vals.ravel(), minlength=self._b_nnz)
        local = sp.csr_matrix(
            (data, self._indices, self._indptr), shape=(self.n_dofs, self.n_dofs), copy=False
        )
        B = sp.csr_matrix(
            (b_data, self._b_indices, self._b_indptr), shape=(self.n_groups, self.n_dofs)
        )
        weights = (1.0 - self.beta) * self.group_lam / self.group_volume
        has_parts = self.beta < 1.0 and bool(np.all(weights > 0))
        if has_parts and not summed:
            return force, attach_parts(local, CondensedParts(local, B, weights), summed=False)
        coupling = (B.T @ (sp.diags(weights) @ B)).tocsr()
        K = (local + coupling).tocsr()
        if has_parts:
            # the one-ring parts, for solvers that factor the mixed form (fem.condensed)
            attach_parts(K, CondensedParts(local, B, weights))
        return force, K

    def strain_energy(self, u: Array) -> float:
        """Total stored energy (mJ = N mm)."""
        F = self.deformation_gradient(u)
        dev = float(np.dot(self.material.energy_density(F, self._zero, self.mu), self.V))
        theta, _, _ = self.material.volumetric_measure(F, self.G, want_second=False)
        theta_g = self._average(theta)
        nodal = float(np.sum(0.5 * self.group_lam * self.group_volume * theta_g**2))
        element = float(np.sum(0.5 * self.lam * self.V * theta**2))
        return dev + (1.0 - self.beta) * nodal + self.beta * element

    def cauchy_stress(self, u: Array) -> Array:
        """Element Cauchy stress (m, 3, 3) MPa: deviatoric part plus the averaged pressure."""
        F = self.deformation_gradient(u)
        sigma = self.material.cauchy_stress(F, self._zero, self.mu)
        theta, _, _ = self.material.volumetric_measure(F, self.G, want_second=False)
        pbar = self._element_pressure(self._average(theta), theta)
        return sigma + pbar[:, None, None] * np.eye(3)


#: Element formulations by name (scenario field ``material.element``).
ELEMENTS = {"linear_tet": Assembler, "nodal_volume_tet": NodalVolumeAssembler}


def make_assembler(
    nodes: Array,
    tets: NDArray[np.int64],
    material: Material,
    element: str = "linear_tet",
    stabilization: float | None = None,
) -> Assembler:
    """The assembler of the named element formulation (``linear_tet`` or ``nodal_volume_tet``).

    ``stabilization`` is the nodal-volume element's ``beta`` (None: :data:`STABILIZATION`).
    """
    try:
        cls = ELEMENTS[element]
    except KeyError:
        raise ValueError(f"unknown element {element!r}; known: {sorted(ELEMENTS)}") from None
    if cls is NodalVolumeAssembler:
        return NodalVolumeAssembler(nodes, tets, material, stabilization)
    return cls(nodes, tets, material)
