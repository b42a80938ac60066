"""An assembler that remembers its last evaluation.

Solves that follow each other start where the last one ended: the embedded needle's stick-slip
passes call the equilibrium solver again and again from the state the previous pass converged
to, with only the penalty springs changed (:class:`needleplan.fem.augmented.AugmentedAssembler`
adds them on top of the tissue's assembler). The tissue's force and tangent at that state were
already assembled by the last line-search trial. ``LastEvaluation`` wraps an assembler and
returns that evaluation again when it is asked for the same displacement (compared exactly), so
each pass saves one tangent assembly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan.fem.condensed import force_and_tangent, is_summed

Array = NDArray[np.float64]


class LastEvaluation:
    """Wraps an assembler (same interface); repeats its last evaluation for the same ``u``."""

    def __init__(self, base: Any) -> None:
        self.base = base
        self._u: Array | None = None
        self._f: Array | None = None
        self._K: sp.csr_matrix | None = None

    def __getattr__(self, name: str) -> Any:
        if name == "base":  # not yet set (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.base, name)

    def _hit(self, u: Array) -> bool:
        return self._u is not None and self._u.shape == u.shape and np.array_equal(self._u, u)

    def force_and_tangent(self, u: Array, summed: bool = True) -> tuple[Array, sp.csr_matrix]:
        """Internal forces (3n,) N and tangent (3n, 3n) N/mm (the tangent is shared: read only).

        ``summed=False`` is passed on (see :mod:`needleplan.fem.condensed`); a remembered summed
        tangent serves either request, an unsummed one only unsummed requests.
        """
        if self._K is not None and self._hit(u) and (not summed or is_summed(self._K)):
            assert self._f is not None
            return self._f.copy(), self._K
        f, K = force_and_tangent(self.base, u, summed)
        self._u, self._f, self._K = np.array(u, dtype=np.float64), f.copy(), K
        return f, K

    def internal_force(self, u: Array) -> Array:
        """Internal forces (3n,) N."""
        if self._f is not None and self._hit(u):
            return self._f.copy()
        return self.base.internal_force(u)

    def set_reference(self, nodes: Array, elements: NDArray[np.int64] | None = None) -> None:
        """Move the reference configuration (forgets the last evaluation)."""
        self._u = self._f = self._K = None
        if elements is None:  # (a base may take the nodes only)
            self.base.set_reference(nodes)
        else:
            self.base.set_reference(nodes, elements)
