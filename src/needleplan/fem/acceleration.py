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

from needleplan._lazy import numba_kernel

Array = NDArray[np.float64]


class AndersonMixing:
    """The last ``depth`` iterates and steps of one fixed-point iteration, and its mixing.

    Parameters
    ----------
    depth : number of differences kept (m >= 1).
    max_growth : a mixed step longer than this many times the plain step is not trusted
        (the least-squares problem was ill-conditioned): the plain step is used and the
        history restarted.
    compiled : take each step in one numba call (:mod:`needleplan.fem._numba_anderson`: the
        same steps to round-off, several times faster at the paper's 1710 unknowns) instead of
        numpy's array operations; None (default): when numba is installed and
        ``NEEDLEPLAN_NUMBA`` is not 0.
    """

    def __init__(
        self, depth: int, max_growth: float = 10.0, compiled: bool | None = None
    ) -> None:
        if depth < 1:
            raise ValueError("depth must be >= 1")
        self.depth = int(depth)
        self.max_growth = float(max_growth)
        self._kernel = (
            numba_kernel("needleplan.fem._numba_anderson", "anderson_step")
            if compiled is not False
            else None
        )
        if compiled and self._kernel is None:
            raise ImportError(
                "the compiled Anderson step needs numba: pip install 'needleplan[fast]'"
            )
        # the compiled step's arrays (allocated at its first step): the last pair (2, n), the
        # ring of differences (2, depth, n), dG^T dG by slots, [held, oldest, has last]
        self._last = np.zeros((2, 0))
        self._ring = np.zeros((2, self.depth, 0))
        self._slot_gram = np.zeros((self.depth, self.depth))
        self._state = np.zeros(3, dtype=np.int64)
        self._x: Array | None = None  # last iterate, (n,)
        self._g: Array | None = None  # its plain step, (n,)
        self._dx: list[Array] = []
        self._dg: list[Array] = []
        self._gram = np.zeros((0, 0))  # dG^T dG of the differences held, (size, size)

    def reset(self) -> None:
        """Forget the history (the map changed: a new factorization or new constraints)."""
        self._state[:] = 0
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
        self._state[2] = 0
        self._x = self._g = None

    @property
    def size(self) -> int:
        """Differences held."""
        return int(self._state[0]) if self._kernel is not None else len(self._dx)

    def _compiled_step(self, x: Array, g: Array) -> Array:
        x = np.ascontiguousarray(x, dtype=np.float64)
        g = np.ascontiguousarray(g, dtype=np.float64)
        if self._last.shape[1] != g.size:
            self._last = np.zeros((2, g.size))
            self._ring = np.zeros((2, self.depth, g.size))
            self._state[:] = 0
        out = np.empty(g.size)
        status = self._kernel(  # type: ignore[misc]
            x, g, self._last, self._ring, self._slot_gram, self._state, self.max_growth, out
        )
        if status == 2:  # not trusted: the differences are forgotten, (x, g) kept
            self._state[0] = self._state[1] = 0
        return out

    def step(self, x: Array, g: Array) -> Array:
        """The mixed step at iterate ``x`` (n,) with plain step ``g`` (n,); records both.

        The least-squares problem is solved through the Gram matrix ``dG^T dG`` (m x m, kept
        up to date: m dot products per step), with the directions of its eigenvalues below
        ``1e-14`` of the largest left out (``dG`` singular values below 1e-7 of the largest).
        """
        if self._kernel is not None:
            return self._compiled_step(x, g)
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
