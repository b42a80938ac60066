"""Compiled P1-tetrahedron kernels (optional: numba) for the neo-Hookean and linear materials.

One fused loop per element computes F, J, the nodal forces and the 12 x 12 stiffness and
scatters them straight into the global force vector and the CSR data of the fixed pattern, so
no (m, 4, 3, 4, 3) temporaries are built. The formulas are those of
:meth:`needleplan.fem.materials.NeoHookean.element_kernels` and
:meth:`~needleplan.fem.materials.LinearElastic.element_kernels` (spatial form):

``f_ai = mu (G F^T)_ai + (lambda J (J - 1) - mu) s_ai``,
``K_aibk = mu (G_a . G_b) d_ik + c1 s_ak s_bi + c2 s_ai s_bk`` with ``s = G F^-1``,
``c1 = mu - lambda J (J - 1)``, ``c2 = lambda J (2 J - 1)`` (linear: s = G, c1 = mu,
c2 = lambda, ``f = sigma G``).

:func:`kernel_for` gives the compiled path of an :class:`~needleplan.fem.assembly.Assembler`
when numba is installed (``pip install 'needleplan[fast]'``) and its material is exactly one
of these two, else None (the numpy path). ``NEEDLEPLAN_NUMBA=0`` switches it off.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan.fem.materials import LinearElastic, NeoHookean, _check_positive

Array = NDArray[np.float64]
_KERNEL: Any = None
_TRIED = False


def _compile() -> Any:
    import numba

    @numba.njit(cache=True, fastmath=False, nogil=True)
    def assemble(u, tets, G, V, lam, mu, neo, coo_to_csr, want_K, force, data, J_out):
        m = tets.shape[0]
        F = np.empty((3, 3))
        Fi = np.empty((3, 3))
        s = np.empty((4, 3))
        fe = np.empty((4, 3))
        for e in range(m):
            for i in range(3):
                for j in range(3):
                    F[i, j] = 1.0 if i == j else 0.0
            for a in range(4):
                node = tets[e, a]
                for i in range(3):
                    ua = u[3 * node + i]
                    for j in range(3):
                        F[i, j] += ua * G[e, a, j]
            A0 = F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1]
            A1 = F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2]
            A2 = F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]
            J = F[0, 0] * A0 + F[0, 1] * A1 + F[0, 2] * A2
            J_out[e] = J
            lm, mm, ve = lam[e], mu[e], V[e]
            if neo:
                inv = 1.0 / J
                Fi[0, 0], Fi[1, 0], Fi[2, 0] = A0 * inv, A1 * inv, A2 * inv
                Fi[0, 1] = (F[0, 2] * F[2, 1] - F[0, 1] * F[2, 2]) * inv
                Fi[1, 1] = (F[0, 0] * F[2, 2] - F[0, 2] * F[2, 0]) * inv
                Fi[2, 1] = (F[0, 1] * F[2, 0] - F[0, 0] * F[2, 1]) * inv
                Fi[0, 2] = (F[0, 1] * F[1, 2] - F[0, 2] * F[1, 1]) * inv
                Fi[1, 2] = (F[0, 2] * F[1, 0] - F[0, 0] * F[1, 2]) * inv
                Fi[2, 2] = (F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]) * inv
                coef = lm * J * (J - 1.0)
                for a in range(4):
                    for i in range(3):
                        acc = 0.0
                        gf = 0.0
                        for k in range(3):
                            acc += G[e, a, k] * Fi[k, i]
                            gf += G[e, a, k] * F[i, k]
                        s[a, i] = acc
                        fe[a, i] = mm * gf + (coef - mm) * acc
                c1 = mm - coef
                c2 = lm * J * (2.0 * J - 1.0)
            else:
                tr = F[0, 0] + F[1, 1] + F[2, 2] - 3.0
                for a in range(4):
                    for i in range(3):
                        s[a, i] = G[e, a, i]
                        acc = 0.0
                        for k in range(3):
                            eps = 0.5 * (F[i, k] + F[k, i]) - (1.0 if i == k else 0.0)
                            sig = 2.0 * mm * eps + (lm * tr if i == k else 0.0)
                            acc += sig * G[e, a, k]
                        fe[a, i] = acc
                c1 = mm
                c2 = lm
            for a in range(4):
                node = tets[e, a]
                for i in range(3):
                    force[3 * node + i] += ve * fe[a, i]
            if want_K:
                base = 144 * e
                for a in range(4):
                    for i in range(3):
                        row = base + 12 * (3 * a + i)
                        for b in range(4):
                            gg = 0.0
                            for k in range(3):
                                gg += G[e, a, k] * G[e, b, k]
                            gg *= mm
                            for k in range(3):
                                val = c1 * s[a, k] * s[b, i] + c2 * s[a, i] * s[b, k]
                                if i == k:
                                    val += gg
                                data[coo_to_csr[row + 3 * b + k]] += ve * val

    return assemble


def numba_available() -> bool:
    """Whether numba is importable (the kernel compiles on first use)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def _kernel() -> Any:
    global _KERNEL, _TRIED
    if not _TRIED:
        _TRIED = True
        if numba_available():
            _KERNEL = _compile()
    return _KERNEL


def kernel_for(asm: Any) -> Callable[[Array, bool], tuple[Array, sp.csr_matrix | None]] | None:
    """The compiled ``(u, want_tangent) -> (force, tangent)`` of ``asm``, or None (numpy path)."""
    if os.environ.get("NEEDLEPLAN_NUMBA", "1") == "0":
        return None
    if type(asm.material) not in (NeoHookean, LinearElastic):
        return None
    kern = _kernel()
    if kern is None:
        return None
    return lambda u, want_tangent: compiled_force_and_tangent(asm, u, want_tangent, kern)


def compiled_force_and_tangent(
    asm: Any, u: Array, want_tangent: bool, kernel: Any = None
) -> tuple[Array, sp.csr_matrix | None]:
    """Internal forces (3n,) N and (if wanted) the CSR tangent N/mm of ``asm`` at u (n, 3) mm.

    Raises ElementInversionError where J <= 0, like the numpy path.
    """
    kern = kernel if kernel is not None else _kernel()
    if kern is None:
        raise ImportError("the compiled kernels need numba: pip install 'needleplan[fast]'")
    m = asm.tets.shape[0]
    force = np.zeros(asm.n_dofs)
    data = np.zeros(asm._nnz if want_tangent else 0)
    J = np.empty(m)
    kern(
        np.ascontiguousarray(u, dtype=np.float64).reshape(-1),
        asm.tets,
        asm.G,
        asm.V,
        asm.lam,
        asm.mu,
        isinstance(asm.material, NeoHookean),
        asm._coo_to_csr,
        bool(want_tangent),
        force,
        data,
        J,
    )
    _check_positive(J)
    if not want_tangent:
        return force, None
    matrix = sp.csr_matrix(
        (data, asm._indices, asm._indptr), shape=(asm.n_dofs, asm.n_dofs), copy=False
    )
    return force, matrix
