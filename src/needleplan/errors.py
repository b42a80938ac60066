"""Exception hierarchy: every failure the library reports derives from NeedleplanError."""

from __future__ import annotations

from typing import Any


class NeedleplanError(Exception):
    """Base class of all needleplan errors."""


class MeshError(NeedleplanError, ValueError):
    """A mesh is unusable: bad shape, NaN coordinates, inverted or degenerate elements, ..."""


class SolverError(NeedleplanError, RuntimeError):
    """The equilibrium solver failed.

    Attributes
    ----------
    reason : str
        One of ``"diverged"``, ``"iteration_limit"``, ``"inverted"``, ``"linear_solver"``.
    last_converged : numpy.ndarray or None
        Displacement (n, 3) mm of the last converged state, when there was one.
    load_fraction : float
        Fraction of the requested load step that had converged when the solver gave up.
    """

    def __init__(
        self,
        message: str,
        *,
        reason: str,
        last_converged: Any = None,
        load_fraction: float = 0.0,
    ) -> None:
        super().__init__(message)
        self.reason = reason
        self.last_converged = last_converged
        self.load_fraction = load_fraction


class ConvergenceError(SolverError):
    """Newton-Raphson did not converge (iteration limit or divergence) even after cut-backs."""


class ElementInversionError(SolverError):
    """Every admissible step would invert an element (J <= 0)."""
