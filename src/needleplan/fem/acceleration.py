"""Anderson acceleration of a fixed-point iteration (for modified Newton).

Modified Newton iterates ``x <- x + g(x)`` with ``g(x) = -K0^{-1} r(x)``, a kept factorization
``K0`` of an earlier tangent: it converges linearly, at a rate set by how far the current
tangent has moved from ``K0``. Anderson's method (type II, mixing 1; Walker & Ni, SIAM J.
Numer. Anal. 49, 2011) replaces the step ``g_k`` by

    d_k = g_k - (dX + dG) gamma,   gamma = argmin || g_k - dG gamma ||_2,

where the columns of ``dX`` and ``dG`` are the last ``m`` differences of the iterates and of
their steps. On a linear problem this is GMRES on the preconditioned system ``K0^{-1} K``
(the same iterates, without products with ``K``), so error components that ``K0`` handles
badly (a changed contact, a stiffened region) are removed in a few iterations instead of
decaying geometrically. Each step costs a small least-squares problem (``n x m``) and no
extra residual or solve.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class AndersonMixing:
    """The last ``depth`` iterates and steps of one fixed-point iteration, and its mixing.

    Parameters
    ----------
    depth : number of differences kept (m >= 1).
    max_growth : a mixed step longer than this many times the plain step is not trusted
        (the least-squares problem was ill-conditioned): the plain step is used and the
        history restarted.
    """

    def __init__(self, depth: int, max_growth: float = 10.0) -> None:
        if depth < 1:
            raise ValueError("depth must be >= 1")
        self.depth = int(depth)
        self.max_growth = float(max_growth)
        self._x: Array | None = None  # last iterate, (n,)
        self._g: Array | None = None  # its plain step, (n,)
        self._dx: list[Array] = []
        self._dg: list[Array] = []
        self._gram = np.zeros((0, 0))  # dG^T dG of the differences held, (size, size)

    def reset(self) -> None:
        """Forget the history (the map changed: a new factorization or new constraints)."""
        self._x = self._g = None
        self._dx.clear()
        self._dg.clear()
        self._gram = np.zeros((0, 0))

    def restart(self) -> None:
        """Forget the last iterate, keep the differences.

        For the same map shifted by a constant (new loads or prescribed values with the same
        factorization, free dofs and frames): each difference pair still samples the same
        Jacobian, but the last iterate and the next one belong to different maps.
        """
        self._x = self._g = None

    @property
    def size(self) -> int:
        """Differences held."""
        return len(self._dx)

    def step(self, x: Array, g: Array) -> Array:
        """The mixed step at iterate ``x`` (n,) with plain step ``g`` (n,); records both.

        The least-squares problem is solved through the Gram matrix ``dG^T dG`` (m x m, kept
        up to date: m dot products per step), with the directions of its eigenvalues below
        ``1e-14`` of the largest left out (``dG`` singular values below 1e-7 of the largest).
        """
        if self._x is not None and self._g is not None:
            dg = g - self._g
            if len(self._dx) == self.depth:
                del self._dx[0], self._dg[0]
                self._gram = self._gram[1:, 1:]
            row = np.array([float(d @ dg) for d in self._dg] + [float(dg @ dg)])
            m = row.size
            gram = np.empty((m, m))
            gram[: m - 1, : m - 1] = self._gram
            gram[m - 1, :] = row
            gram[:, m - 1] = row
            self._gram = gram
            self._dx.append(x - self._x)
            self._dg.append(dg)
        self._x, self._g = x.copy(), g.copy()
        if not self._dx:
            return g
        lam, V = np.linalg.eigh(self._gram)
        keep = lam > 1e-14 * max(float(lam[-1]), 0.0)
        if not keep.any():
            gamma = np.zeros(lam.size)
        else:
            rhs = np.array([float(d @ g) for d in self._dg])
            Vk = V[:, keep]
            gamma = Vk @ ((Vk.T @ rhs) / lam[keep])
        d = g.copy()
        for c, dx, dg_ in zip(gamma, self._dx, self._dg, strict=True):
            d -= c * (dx + dg_)
        longest = self.max_growth * float(np.linalg.norm(g))
        if not (np.all(np.isfinite(d)) and float(np.linalg.norm(d)) <= longest):
            self.reset()
            self._x, self._g = x.copy(), g.copy()
            return g
        return d
