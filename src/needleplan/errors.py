"""Exception hierarchy: every failure the library reports derives from NeedleplanError.

Every failure of the user's making (a bad scenario, mesh, pose, output location, or a run that
would exceed the work limits) raises a subclass of :class:`NeedleplanError` with a message that
names the file, the field and the value; the command line prints that message (no traceback)
and exits with status 2. Library messages never name command-line flags: the CLI adds them.

::

    NeedleplanError
    |-- InputError (ValueError)             invalid arguments to a library function (shapes,
    |                                       ranges), or geometry a method cannot handle
    |-- ScenarioError (ValueError)          invalid scenario file, field or override
    |   |-- OverrideError                   a malformed ``dotted.field=value`` override
    |   `-- WorkLimitError                  the scenario implies more work than the limits allow
    |-- MeshError (ValueError)              unusable mesh (shape, NaN, inverted, unreadable file)
    |   |-- MeshFileError (FileNotFoundError) the mesh file is missing or not a regular file
    |   `-- PointOutsideMeshError           points outside the mesh
    |-- InsertionError (RuntimeError)       the insertion cannot start or continue
    |   `-- NeedlePathError (ValueError)    the pose is not physically meaningful (heading out of
    |                                       the tissue, needle leaving it, target outside)
    |-- OutputError (OSError)               the output location is unusable or not ours to replace
    `-- SolverError (RuntimeError)          equilibrium failed
        |-- ConvergenceError
        `-- ElementInversionError
"""

from __future__ import annotations

from typing import Any


class NeedleplanError(Exception):
    """Base class of all needleplan errors."""


class InputError(NeedleplanError, ValueError):
    """Invalid arguments to a library function, or a geometry the method cannot handle."""


class ScenarioError(NeedleplanError, ValueError):
    """A scenario file or override is invalid; the message names the file, field and value."""


class OverrideError(ScenarioError):
    """A ``dotted.field=value`` override is malformed (the CLI adds the flag's name)."""


class WorkLimitError(ScenarioError):
    """The scenario implies more work than the limits allow.

    Attributes
    ----------
    fields : tuple of str
        The scenario fields that determine the offending quantity.
    limit : str
        The name of the limit (a field of the ``limits`` section).
    """

    def __init__(self, message: str, *, fields: tuple[str, ...] = (), limit: str = "") -> None:
        super().__init__(message)
        self.fields = fields
        self.limit = limit


class MeshError(NeedleplanError, ValueError):
    """A mesh is unusable: bad shape, NaN coordinates, inverted or degenerate elements, ..."""


class MeshFileError(MeshError, FileNotFoundError):
    """A mesh file is missing, a directory or not a regular file."""


class PointOutsideMeshError(MeshError):
    """Raised when points that must lie inside the mesh are outside it.

    Attributes
    ----------
    indices : numpy.ndarray
        Indices (0-based) of the offending points.
    """

    def __init__(self, message: str, indices: Any) -> None:
        import numpy as np  # lazily: importing the errors (the CLI does) loads no numpy

        super().__init__(message)
        self.indices = np.asarray(indices, dtype=np.int64)


class InsertionError(NeedleplanError, RuntimeError):
    """The insertion cannot start or continue (no surface node at the entry, bad targets, ...)."""


class NeedlePathError(InsertionError, ValueError):
    """The needle pose is not physically meaningful for the tissue.

    Attributes
    ----------
    field : str
        What is wrong: ``"insertion_point"``, ``"heading"``, ``"depth"`` or ``"targets"``
        (the scenario maps it to its field names).
    """

    def __init__(self, message: str, *, field: str) -> None:
        super().__init__(message)
        self.field = field


class OutputError(NeedleplanError, OSError):
    """The output location cannot be used (not a folder, not writable, holds foreign files)."""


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


def as_index_array(values: Any, what: str, error: type[NeedleplanError] = MeshError) -> Any:
    """Integer array from ``values``; floats only if they are exact integers (no truncation).

    Parameters
    ----------
    values : array-like of int
    what : str
        Name used in the error message.
    error : exception class raised on bad input.

    Returns
    -------
    numpy.ndarray of int64, same shape.
    """
    import numpy as np

    a = np.asarray(values)
    if a.dtype == np.bool_:
        raise error(f"{what} must be integers, got booleans")
    if a.size == 0:
        return np.zeros(a.shape, dtype=np.int64)
    if np.issubdtype(a.dtype, np.integer):
        return a.astype(np.int64)
    if not np.issubdtype(a.dtype, np.floating):
        raise error(f"{what} must be integers, got {a.dtype} values")
    finite = np.isfinite(a)
    if not finite.all() or not np.all(a == np.round(a)):
        bad = a[~finite | (a != np.round(np.where(finite, a, 0)))].reshape(-1)[:3]
        raise error(f"{what} must be integers, got non-integer values such as {bad.tolist()}")
    if np.abs(a).max() >= 2.0**62:
        raise error(f"{what} are too large to be indices")
    return a.astype(np.int64)
