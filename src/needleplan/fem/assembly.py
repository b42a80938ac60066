"""Vectorized assembly of P1-tet internal forces and consistent tangents into a fixed CSR pattern.

Degrees of freedom are node-major: dof ``3 * i + c`` is component c (0=x, 1=y, 2=z) of node i.
The sparsity pattern depends only on the connectivity, so it is built once and refilled; a change
of reference coordinates (mesh adaptation) only recomputes the shape-function gradients.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan._arraycache import cached_on_arrays
from needleplan.errors import MeshError
from needleplan.fem.compiled import kernel_for
from needleplan.fem.materials import Material, NeoHookean, jacobian
from needleplan.fem.soa import ComponentMajor, deviatoric_forces

Array = NDArray[np.float64]
T = TypeVar("T")

#: Largest connectivity (elements) whose patterns :func:`connectivity_cached` keeps: a
#: pattern's COO map holds 144 int64 per element (64 MB here), while the set-up it saves
#: matters only where an insertion takes a second or less.
CACHED_ELEMENTS_MAX = 55_000


def connectivity_cached(
    tets: NDArray[np.int64], key: Any, compute: Callable[[], T], nodes: Array | None = None
) -> T:
    """``compute()`` (a pure function of ``tets``, ``key`` and ``nodes``), kept while they live.

    The value's arrays are made read-only. Every simulation on a mesh builds the same patterns
    from its connectivity (about 20 ms of a 0.6 s insertion at the paper's resolution): a
    mesh's ``tets`` are read-only and own their data, so they are computed once per mesh
    (:func:`needleplan._arraycache.cached_on_arrays`). Other arrays (writable, or views) and
    connectivities above :data:`CACHED_ELEMENTS_MAX` elements are computed every time.
    """
    if tets.shape[0] > CACHED_ELEMENTS_MAX:
        return compute()
    return cached_on_arrays((tets,) if nodes is None else (tets, nodes), key, compute)


#: Reference gradients dN_a/dxi_k of the four P1 shape functions, (4, 3).
_DN_DXI = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def shape_gradients(nodes: Array, tets: NDArray[np.int64]) -> tuple[Array, Array]:
    """Reference shape-function gradients G (m, 4, 3) in 1/mm and volumes V (m,) in mm^3."""
    X = nodes[tets]
    Dm = (X[:, 1:, :] - X[:, :1, :]).swapaxes(1, 2)  # (m, 3, 3): columns are edge vectors
    V = np.linalg.det(Dm) / 6.0
    if np.any(V <= 0):
        bad = np.flatnonzero(V <= 0)
        raise MeshError(
            f"{bad.size} reference elements with non-positive volume: {bad[:8].tolist()}"
        )
    G = np.einsum("ak,mkJ->maJ", _DN_DXI, np.linalg.inv(Dm))
    return G, V


def csr_pattern(
    rows: NDArray[np.int64], cols: NDArray[np.int64], n_rows: int, n_cols: int
) -> tuple[NDArray[np.int64], int, NDArray[np.int32], NDArray[np.int32]]:
    """A fixed CSR pattern for COO entries (rows, cols), built once and refilled by bincount.

    Returns the map from each COO entry to its CSR slot, the number of nonzeros, and the CSR
    ``indices`` and ``indptr``: ``data = bincount(map, weights=values, minlength=nnz)``.
    """
    keys = np.asarray(rows, dtype=np.int64) * n_cols + np.asarray(cols, dtype=np.int64)
    unique, inverse = np.unique(keys, return_inverse=True)
    indices = (unique % n_cols).astype(np.int32)
    counts = np.bincount(unique // n_cols, minlength=n_rows)
    indptr = np.zeros(n_rows + 1, dtype=np.int32)
    np.cumsum(counts, out=indptr[1:])
    return inverse.reshape(-1), int(unique.size), indices, indptr


def block_csr_pattern(
    tets: NDArray[np.int64], n_nodes: int
) -> tuple[NDArray[np.int64], int, NDArray[np.int32], NDArray[np.int32]]:
    """:func:`csr_pattern` of the element blocks of 3-dof nodes, built from the node graph.

    The COO entries are those of every element's (4 x 3) x (4 x 3) block in the order
    ``(e, a, i, b, k)`` (row dof ``3 tets[e, a] + i``, column dof ``3 tets[e, b] + k``), as
    :class:`Assembler` lays them out. The same map, nnz, ``indices`` and ``indptr`` as
    ``csr_pattern`` of those entries, for the cost of sorting the node pairs (16 per element)
    instead of the dof pairs (144): node row I with L_I neighbours gives the dof rows
    ``3 I + i``, each of ``3 L_I`` entries starting at ``9 ptr_I + 3 i L_I``.
    """
    t = np.asarray(tets, dtype=np.int64)
    m, k = t.shape
    I = np.repeat(t, k, axis=1).reshape(-1)  # node pairs in the order (e, a, b)
    J = np.tile(t, (1, k)).reshape(-1)
    unique, inverse = np.unique(I * n_nodes + J, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(unique // n_nodes, minlength=n_nodes)
    ptr = np.zeros(n_nodes + 1, dtype=np.int64)
    np.cumsum(counts, out=ptr[1:])
    three = np.arange(3)
    # slot of (pair, i, k): 9 ptr_I + 3 i L_I + 3 (position of J in row I) + k
    base = 9 * ptr[I] + 3 * (inverse - ptr[I])
    slot = base[:, None, None] + three[:, None] * (3 * counts[I])[:, None, None] + three
    nnz = 9 * int(unique.size)
    indices = np.empty(nnz, dtype=np.int32)
    columns = np.broadcast_to(3 * J[:, None, None] + three, slot.shape)
    indices[slot.reshape(-1)] = columns.reshape(-1)
    row_start = 9 * ptr[:-1, None] + three * (3 * counts)[:, None]  # (n, 3)
    indptr = np.empty(3 * n_nodes + 1, dtype=np.int32)
    indptr[:-1] = row_start.reshape(-1)
    indptr[-1] = nnz
    # the COO order (e, a, i, b, k) from the slots' (e, a, b, i, k)
    coo = slot.reshape(m, k, k, 3, 3).transpose(0, 1, 3, 2, 4).reshape(-1)
    return coo, nnz, indices, indptr


class Assembler:
    """Residual, tangent and energy of a tet mesh of one hyperelastic (or linear) material.

    Parameters
    ----------
    nodes : array (n, 3)
        Reference coordinates, mm.
    tets : array of int (m, 4)
        Positively oriented connectivity.
    material : Material
        Constitutive law; its parameters are scalars or (m,) arrays, MPa.
    """

    def __init__(self, nodes: Array, tets: NDArray[np.int64], material: Material) -> None:
        self.tets = np.asarray(tets, dtype=np.int64)
        self.n_nodes = int(np.asarray(nodes).shape[0])
        self.n_dofs = 3 * self.n_nodes
        self.material = material
        self.lam, self.mu = material.parameters(self.tets.shape[0])
        self.set_reference(nodes)
        self._build_pattern()

    # ------------------------------------------------------------------ set-up
    def set_reference(self, nodes: Array, elements: NDArray[np.int64] | None = None) -> None:
        """Set (or move) the reference coordinates (n, 3) mm; the pattern is unchanged.

        ``elements``: the only elements whose nodes moved (those of a relocated node, say):
        their shape gradients and volumes are computed again, the others' kept (the same
        values as computing all, for a fraction of the cost).
        """
        self.reference_nodes = np.array(nodes, dtype=np.float64)
        if elements is None or not hasattr(self, "G"):
            # a mesh's own (read-only) nodes: computed once per mesh
            given = nodes if isinstance(nodes, np.ndarray) else self.reference_nodes
            self.G, self.V = connectivity_cached(
                self.tets,
                "shape_gradients",
                lambda: shape_gradients(self.reference_nodes, self.tets),
                given,
            )
        else:
            el = np.asarray(elements, dtype=np.int64).reshape(-1)
            G, V = self.G.copy(), self.V.copy()  # new arrays: earlier holders keep theirs
            G[el], V[el] = shape_gradients(self.reference_nodes, self.tets[el])
            self.G, self.V = G, V
        self._by_component: ComponentMajor | None = None  # built on first use
        # Size of the nodal forces that a unit strain produces: the round-off floor of residuals.
        w = ((self.lam + 2 * self.mu) * self.V)[:, None, None] * np.abs(self.G)
        per_dof = np.bincount(
            self.tets.ravel(), weights=w.sum(axis=2).ravel(), minlength=self.n_nodes
        )
        self.force_scale = float(np.linalg.norm(per_dof)) * np.sqrt(3.0)

    def _build_pattern(self) -> None:
        m = self.tets.shape[0]
        dofs = (3 * self.tets[:, :, None] + np.arange(3)).reshape(m, 12)
        self.element_dofs = dofs
        self._coo_to_csr, self._nnz, self._indices, self._indptr = connectivity_cached(
            self.tets,
            ("block_csr_pattern", self.n_nodes),
            lambda: block_csr_pattern(self.tets, self.n_nodes),
        )

    def tangent_pattern(self) -> sp.csr_matrix:
        """The tangent's structural pattern (3n, 3n), ones: every dof pair two elements share.

        Assembled tangents are stored on it, but entries that vanish in a state (at u = 0 on a
        structured mesh some do) are dropped by sparse sums; a run that seeds its factorization
        patterns with this one (:meth:`~needleplan.fem.linsolve.PatternMemory.seed`) keeps its
        first factorization's analysis when they reappear.
        """
        return sp.csr_matrix(
            (np.ones(self._nnz), self._indices, self._indptr), shape=(self.n_dofs, self.n_dofs)
        )

    # ------------------------------------------------------------------ kinematics
    def deformation_gradient(self, u: Array) -> Array:
        """F (m, 3, 3) for nodal displacements u (n, 3) mm."""
        ue = np.take(u.reshape(-1, 3), self.tets, axis=0)  # (m, 4, 3)
        return np.eye(3) + np.matmul(ue.swapaxes(1, 2), self.G)

    def jacobians(self, u: Array) -> Array:
        """J = det F (m,) for displacements u (n, 3)."""
        return jacobian(self.deformation_gradient(u))

    # ------------------------------------------------------------------ global quantities
    def component_major(self) -> ComponentMajor:
        """The element arrays by component (:mod:`needleplan.fem.soa`), built once."""
        if self._by_component is None:
            self._by_component = ComponentMajor.of(self.tets, self.G)
        return self._by_component

    def internal_force(self, u: Array) -> Array:
        """Internal nodal forces (3n,) N; raises ElementInversionError where J <= 0."""
        if (compiled := kernel_for(self)) is not None:  # numba, when installed
            return compiled(u, False)[0]
        if type(self.material) is NeoHookean:  # component-major numpy forces
            cm = self.component_major()
            f, J, s_ = deviatoric_forces(cm, u, self.mu)
            f += (self.lam * J * (J - 1.0)) * s_
            f *= self.V
            return cm.scatter(f, self.n_dofs)
        F = self.deformation_gradient(u)
        f, _ = self.material.element_kernels(F, self.G, self.lam, self.mu, want_tangent=False)
        fe = (f * self.V[:, None, None]).reshape(-1, 12)
        return np.bincount(self.element_dofs.ravel(), weights=fe.ravel(), minlength=self.n_dofs)

    def force_and_tangent(self, u: Array) -> tuple[Array, sp.csr_matrix]:
        """Internal forces (3n,) N and the consistent tangent (3n, 3n) N/mm in the fixed pattern."""
        if (compiled := kernel_for(self)) is not None:  # numba, when installed
            return compiled(u, True)  # type: ignore[return-value]
        F = self.deformation_gradient(u)
        f, K = self.material.element_kernels(F, self.G, self.lam, self.mu, want_tangent=True)
        assert K is not None
        fe = (f * self.V[:, None, None]).reshape(-1, 12)
        force = np.bincount(self.element_dofs.ravel(), weights=fe.ravel(), minlength=self.n_dofs)
        Ke = K.reshape(-1, 144) * self.V[:, None]
        data = np.bincount(self._coo_to_csr, weights=Ke.ravel(), minlength=self._nnz)
        matrix = sp.csr_matrix(
            (data, self._indices, self._indptr), shape=(self.n_dofs, self.n_dofs), copy=False
        )
        return force, matrix

    def strain_energy(self, u: Array) -> float:
        """Total stored energy (mJ = N mm) for displacements u (n, 3)."""
        F = self.deformation_gradient(u)
        return float(np.dot(self.material.energy_density(F, self.lam, self.mu), self.V))

    def cauchy_stress(self, u: Array) -> Array:
        """Element Cauchy stress (m, 3, 3) MPa."""
        return self.material.cauchy_stress(self.deformation_gradient(u), self.lam, self.mu)
