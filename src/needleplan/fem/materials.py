"""Constitutive laws: compressible neo-Hookean (paper eqs. 1-5) and small-strain linear elasticity.

Stresses and moduli in MPa, energies in MPa = mJ/mm^3. Every function is vectorized over a
leading batch axis (one deformation gradient per element for P1 tets).

Neo-Hookean (paper eq. 1)::

    W(I, J) = mu/2 (I - 3 - 2 ln J) + lambda/2 (J - 1)^2,   I = tr C,  J = det F

PK2 stress (eq. 3): ``S = mu (1 - C^-1) + lambda J (J - 1) C^-1``; material tangent (eqs. 4-5):
``D = lambda J (2J - 1) C^-1 (x) C^-1 + 2 [mu - lambda J (J - 1)] C^-1 (.) C^-1``.

The assembly works with the first Piola-Kirchhoff stress ``P = F S`` and its derivative
``A = dP/dF``, which for this law has the closed form (``H = F^-T``)::

    A_iJkL = mu d_ik d_JL + c1 H_iL H_kJ + c2 H_iJ H_kL,
    c1 = mu - lambda J (J - 1),  c2 = lambda J (2J - 1)

so an element stiffness needs only the spatial shape-function gradients ``H G``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.errors import ElementInversionError

Array = NDArray[np.float64]


def _as_parameter(value: ArrayLike, name: str) -> Array:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim > 1:
        raise ValueError(f"{name} must be a scalar or have one value per element, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return a


def lame_from_young_poisson(young: ArrayLike, poisson: ArrayLike) -> tuple[Array, Array]:
    """Lame parameters (lambda, mu) from Young's modulus E (any stress unit) and Poisson's ratio."""
    e = np.asarray(young, dtype=np.float64)
    nu = np.asarray(poisson, dtype=np.float64)
    return e * nu / ((1 + nu) * (1 - 2 * nu)), e / (2 * (1 + nu))


def young_poisson_from_lame(lam: ArrayLike, mu: ArrayLike) -> tuple[Array, Array]:
    """Young's modulus and Poisson's ratio from Lame parameters (lambda, mu)."""
    la = np.asarray(lam, dtype=np.float64)
    m = np.asarray(mu, dtype=np.float64)
    return m * (3 * la + 2 * m) / (la + m), la / (2 * (la + m))


def jacobian(F: Array) -> Array:
    """Determinant J (...) of deformation gradients F (..., 3, 3)."""
    return np.linalg.det(F)


def _check_positive(J: Array) -> None:
    if np.any(J <= 0):
        bad = np.flatnonzero(np.asarray(J).reshape(-1) <= 0)
        raise ElementInversionError(
            f"{bad.size} elements inverted (J <= 0), first: {bad[:8].tolist()}",
            reason="inverted",
        )


@dataclass(frozen=True, eq=False)
class Material:
    """Base of the isotropic laws: Lame parameters in MPa, scalars or one value per element."""

    lam: ArrayLike
    mu: ArrayLike

    def __post_init__(self) -> None:
        lam = _as_parameter(self.lam, "lam")
        mu = _as_parameter(self.mu, "mu")
        if np.any(mu <= 0):
            raise ValueError(f"shear modulus mu must be > 0 MPa, got {self.mu!r}")
        if np.any(3 * lam + 2 * mu <= 0):
            raise ValueError("bulk modulus lambda + 2 mu / 3 must be > 0 MPa")
        object.__setattr__(self, "lam", lam)
        object.__setattr__(self, "mu", mu)

    #: True where the law is geometrically non-linear (needs Newton iterations).
    nonlinear: ClassVar[bool] = True

    def parameters(self, n_elements: int) -> tuple[Array, Array]:
        """Per-element (lambda, mu), each (m,) MPa; checks the length of per-element arrays."""
        out = []
        for name in ("lam", "mu"):
            a = np.asarray(getattr(self, name))
            if a.ndim == 1 and a.shape[0] != n_elements:
                raise ValueError(
                    f"material {name} has {a.shape[0]} values but the mesh has "
                    f"{n_elements} elements"
                )
            out.append(np.broadcast_to(a, (n_elements,)).astype(np.float64))
        return out[0], out[1]

    # Interface used by the assembly -------------------------------------------------------
    def energy_density(self, F: Array, lam: Array, mu: Array) -> Array:  # pragma: no cover
        """Strain energy per unit reference volume (m,) MPa for F (m, 3, 3)."""
        raise NotImplementedError

    def element_kernels(
        self, F: Array, G: Array, lam: Array, mu: Array, want_tangent: bool
    ) -> tuple[Array, Array | None]:  # pragma: no cover
        """Nodal forces per unit volume (m, 4, 3) and stiffness per unit volume (m, 4, 3, 4, 3)."""
        raise NotImplementedError

    def cauchy_stress(self, F: Array, lam: Array, mu: Array) -> Array:  # pragma: no cover
        """Cauchy stress (m, 3, 3) MPa."""
        raise NotImplementedError

    def volumetric_measure(
        self, F: Array, G: Array, want_second: bool
    ) -> tuple[Array, Array, Array | None]:  # pragma: no cover
        """Volume change theta (m,), its gradient (m, 4, 3) and Hessian (m, 4, 3, 4, 3) or None.

        The volumetric energy of the law is ``lambda / 2 theta^2`` and the rest of the energy
        is that of the same law with ``lambda = 0``; the nodal-volume element
        (:mod:`needleplan.fem.nodal_volume`) averages theta over the elements around each node.
        """
        raise NotImplementedError


@dataclass(frozen=True, eq=False)
class NeoHookean(Material):
    """Compressible neo-Hookean solid of the paper, eq. (1); lam, mu in MPa."""

    nonlinear: ClassVar[bool] = True

    def energy_density(self, F: Array, lam: Array, mu: Array) -> Array:
        """W = mu/2 (I - 3 - 2 ln J) + lambda/2 (J - 1)^2, (m,) MPa."""
        return neo_hookean_energy(F, lam, mu)

    def first_piola_kirchhoff(self, F: Array, lam: Array, mu: Array) -> Array:
        """P = mu (F - F^-T) + lambda J (J - 1) F^-T, (m, 3, 3) MPa."""
        J = jacobian(F)
        _check_positive(J)
        H = np.linalg.inv(F).swapaxes(-1, -2)
        return mu[:, None, None] * (F - H) + (lam * J * (J - 1))[:, None, None] * H

    def cauchy_stress(self, F: Array, lam: Array, mu: Array) -> Array:
        """Sigma = (mu / J)(b - 1) + lambda (J - 1) 1, (m, 3, 3) MPa."""
        J = jacobian(F)
        _check_positive(J)
        b = F @ F.swapaxes(-1, -2)
        eye = np.eye(3)
        return (mu / J)[:, None, None] * (b - eye) + (lam * (J - 1))[:, None, None] * eye

    def element_kernels(
        self, F: Array, G: Array, lam: Array, mu: Array, want_tangent: bool
    ) -> tuple[Array, Array | None]:
        """Per-unit-volume nodal forces (m, 4, 3) and stiffness (m, 4, 3, 4, 3).

        ``F`` (m, 3, 3) deformation gradients, ``G`` (m, 4, 3) reference shape-function gradients
        (1/mm). Multiply by the reference volume to get N and N/mm.
        """
        Finv, J = inverse_and_determinant(F)
        _check_positive(J)
        s = np.matmul(G, Finv)  # spatial gradients: s_ai = G_aJ Finv_Ji
        coef = lam * J * (J - 1)
        # f_ai = P_iJ G_aJ = mu (G F^T)_ai + (coef - mu) s_ai
        f = mu[:, None, None] * np.matmul(G, F.swapaxes(1, 2)) + (coef - mu)[:, None, None] * s
        if not want_tangent:
            return f, None
        c1 = mu - coef
        c2 = lam * J * (2 * J - 1)
        return f, isotropic_stiffness(G, s, mu, c1, c2)

    def volumetric_measure(
        self, F: Array, G: Array, want_second: bool
    ) -> tuple[Array, Array, Array | None]:
        """Theta = J - 1; dJ/du_ai = J s_ai; d2J/du_ai du_bk = J (s_ai s_bk - s_ak s_bi)."""
        Finv, J = inverse_and_determinant(F)
        _check_positive(J)
        s = np.matmul(G, Finv)
        d = J[:, None, None] * s
        if not want_second:
            return J - 1.0, d, None
        zero = np.zeros_like(J)
        H = isotropic_stiffness(G, s, zero, -J, J)
        return J - 1.0, d, H


@dataclass(frozen=True, eq=False)
class LinearElastic(Material):
    """Small-strain isotropic linear elasticity with the same Lame parameters (MPa).

    The fast option: one linear solve per constraint set, no Newton iterations. Not rotation
    invariant (the paper's argument for the non-linear model).
    """

    nonlinear: ClassVar[bool] = False

    def energy_density(self, F: Array, lam: Array, mu: Array) -> Array:
        """W = lambda/2 tr(eps)^2 + mu eps:eps with eps = sym(F) - 1, (m,) MPa."""
        eps = 0.5 * (F + F.swapaxes(-1, -2)) - np.eye(3)
        tr = np.trace(eps, axis1=-2, axis2=-1)
        return 0.5 * lam * tr**2 + mu * np.einsum("mij,mij->m", eps, eps)

    def cauchy_stress(self, F: Array, lam: Array, mu: Array) -> Array:
        """Sigma = lambda tr(eps) 1 + 2 mu eps, (m, 3, 3) MPa."""
        eps = 0.5 * (F + F.swapaxes(-1, -2)) - np.eye(3)
        tr = np.trace(eps, axis1=-2, axis2=-1)
        return (lam * tr)[:, None, None] * np.eye(3) + 2 * mu[:, None, None] * eps

    first_piola_kirchhoff = cauchy_stress

    def element_kernels(
        self, F: Array, G: Array, lam: Array, mu: Array, want_tangent: bool
    ) -> tuple[Array, Array | None]:
        """Per-unit-volume nodal forces (m, 4, 3) and constant stiffness (m, 4, 3, 4, 3)."""
        sigma = self.cauchy_stress(F, lam, mu)
        f = np.einsum("mij,maj->mai", sigma, G)
        if not want_tangent:
            return f, None
        return f, isotropic_stiffness(G, G, mu, mu, lam)

    def volumetric_measure(
        self, F: Array, G: Array, want_second: bool
    ) -> tuple[Array, Array, Array | None]:
        """Theta = tr(eps) = tr F - 3, gradient G (constant), no second derivative."""
        theta = np.trace(F, axis1=-2, axis2=-1) - 3.0
        return theta, G.copy(), None


def isotropic_stiffness(G: Array, s: Array, mu: Array, c1: Array, c2: Array) -> Array:
    """K_aibk = mu (G_a . G_b) d_ik + c1 s_ak s_bi + c2 s_ai s_bk, shape (m, 4, 3, 4, 3).

    ``G`` (m, 4, 3) reference and ``s`` (m, 4, 3) spatial shape-function gradients. One outer
    product ``s_ai s_bk`` in the final (a i)(b k) layout; the ``c1`` term is the same product
    with the node blocks swapped (a <-> b), which needs a single strided copy.
    """
    m = s.shape[0]
    s12 = s.reshape(m, 12)
    outer = np.matmul(s12[:, :, None], s12[:, None, :])  # (m, 12, 12): s_ai s_bk
    K = np.empty((m, 4, 3, 4, 3))
    np.multiply(
        outer.reshape(m, 4, 3, 4, 3).transpose(0, 3, 2, 1, 4),
        c1[:, None, None, None, None],
        out=K,
    )
    flat = K.reshape(m, 12, 12)
    flat += c2[:, None, None] * outer
    gg = np.matmul(G, G.swapaxes(1, 2)) * mu[:, None, None]  # (m, a, b)
    for i in range(3):
        K[:, :, i, :, i] += gg
    return K


def adjugate_and_determinant(rows: Any) -> tuple[list[list[Array]], Array]:
    """Entries of the adjugates and the determinants of 3 x 3 matrices (cofactors).

    ``rows[i][j]`` is entry (i, j) of every matrix, an array of any shape (element-major
    strided views or contiguous component arrays alike); returns ``adj[i][j]`` of that shape
    and the determinants: the inverse is ``adj / det``.
    """
    (a, b, c), (d, e, f), (g, h, i) = rows
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    adj = [
        [A, c * h - b * i, b * f - c * e],
        [B, a * i - c * g, c * d - a * f],
        [C, b * g - a * h, a * e - b * d],
    ]
    return adj, a * A + b * B + c * C


def inverse_and_determinant(F: Array) -> tuple[Array, Array]:
    """Inverse (m, 3, 3) and determinant (m,) of 3 x 3 matrices by cofactors (vectorized).

    Computed by component (each entry a contiguous (m,) array), then laid out element-major.
    """
    adj, det = adjugate_and_determinant(np.ascontiguousarray(np.moveaxis(F, 0, -1)))
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.array(adj) / det
    return np.ascontiguousarray(np.moveaxis(inv, -1, 0)), det


# ---------------------------------------------------------------------------------------------
# The paper's equations in their own (material, reference-configuration) form.
# ---------------------------------------------------------------------------------------------
def neo_hookean_energy(F: Array, lam: ArrayLike, mu: ArrayLike) -> Array:
    """Eq. (1): W (...) MPa for F (..., 3, 3); raises ElementInversionError where J <= 0."""
    J = jacobian(F)
    _check_positive(J)
    invariant = np.einsum("...ij,...ij->...", F, F)  # I = tr C = F:F
    return (
        0.5 * np.asarray(mu) * (invariant - 3 - 2 * np.log(J))
        + 0.5 * np.asarray(lam) * (J - 1) ** 2
    )


def green_strain(F: Array) -> Array:
    """Eq. (2): E = (C - 1) / 2, (..., 3, 3), with C = F^T F."""
    return 0.5 * (F.swapaxes(-1, -2) @ F - np.eye(3))


def second_piola_kirchhoff(F: Array, lam: ArrayLike, mu: ArrayLike) -> Array:
    """Eq. (3): S_ij = mu (d_ij - C^-1_ij) + lambda J (J - 1) C^-1_ij, (..., 3, 3) MPa."""
    J = jacobian(F)
    _check_positive(J)
    Ci = np.linalg.inv(F.swapaxes(-1, -2) @ F)
    lam_a = np.asarray(lam)[..., None, None]
    mu_a = np.asarray(mu)[..., None, None]
    return mu_a * (np.eye(3) - Ci) + lam_a * (J * (J - 1))[..., None, None] * Ci


def material_tangent(F: Array, lam: ArrayLike, mu: ArrayLike) -> Array:
    """Eqs. (4)-(5): D_ijkl = dS_ij / dE_kl, (..., 3, 3, 3, 3) MPa."""
    J = jacobian(F)
    _check_positive(J)
    Ci = np.linalg.inv(F.swapaxes(-1, -2) @ F)
    lam_a = np.asarray(lam)[..., None, None, None, None]
    mu_a = np.asarray(mu)[..., None, None, None, None]
    Jb = J[..., None, None, None, None]
    outer = np.einsum("...ij,...kl->...ijkl", Ci, Ci)
    sym = 0.5 * (
        np.einsum("...ik,...jl->...ijkl", Ci, Ci) + np.einsum("...il,...jk->...ijkl", Ci, Ci)
    )
    return lam_a * Jb * (2 * Jb - 1) * outer + 2 * (mu_a - lam_a * Jb * (Jb - 1)) * sym


def table1_preset() -> dict[str, dict[str, float]]:
    """Table I of the paper as Lame parameters in MPa (its '(lambda, nu)' are (lambda, mu))."""
    return {
        "prostate": {"lam": 9.8e5 * 1e-6, "mu": 2.01e4 * 1e-6},
        "surrounding": {"lam": 3.3e5 * 1e-6, "mu": 6.7e3 * 1e-6},
    }
