"""Pluggable sparse direct solvers: ``factorize(name, A)`` returns a callable ``solve(b)``.

``"scipy"`` (default, SuperLU, always available) and ``"pardiso"`` (MKL via the optional
``pypardiso`` package: ``pip install needleplan[fast]``). Register your own with
``register_linear_solver(name, factory)``, where ``factory(A) -> solve``. Registrations live in
the process that makes them: for work in spawned worker processes (``needleplan reproduce``,
Dask), register at import time of a module that the workers import too.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from needleplan.errors import InputError, SolverError

Solve = Callable[[NDArray[np.float64]], NDArray[np.float64]]
Factory = Callable[[sp.csr_matrix], Solve]

_REGISTRY: dict[str, Factory] = {}


def register_linear_solver(name: str, factory: Factory) -> None:
    """Make ``factory(A) -> solve`` available under ``name``."""
    _REGISTRY[name] = factory


def available_linear_solvers() -> list[str]:
    """Names of the registered solvers whose backing library is importable."""
    names = []
    for name in _REGISTRY:
        if name == "pardiso":
            try:
                import pypardiso  # noqa: F401
            except ImportError:
                continue
        names.append(name)
    return names


def factorize(name: str, matrix: sp.spmatrix) -> Solve:
    """Factor the square sparse ``matrix`` with solver ``name``; returns ``solve(b)``."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise InputError(
            f"unknown linear solver {name!r}; available: {sorted(_REGISTRY)}"
        ) from None
    return factory(matrix)


def _singular_error() -> SolverError:
    return SolverError(
        "the tangent stiffness matrix is singular: the body can move rigidly (fix enough "
        "nodes to remove rigid-body motion) or the state is unstable",
        reason="linear_solver",
    )


def _scipy_superlu(matrix: sp.spmatrix) -> Solve:
    A = sp.csc_matrix(matrix)
    try:
        # The tangent is symmetric (and positive definite on stable states): symmetric ordering
        # with diagonal pivoting first, as it is several times faster than the general path.
        lu = spla.splu(
            A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
    except RuntimeError:
        lu = None
    if lu is not None:
        # Without pivoting the factorization can be unstable on an indefinite matrix: accept it
        # only if its backward error on a probe vector is at round-off level.
        probe = np.ones(A.shape[0])
        x = lu.solve(probe)
        scale = float(abs(A).sum(axis=1).max()) * float(np.abs(x).max()) + 1.0
        if np.all(np.isfinite(x)) and float(np.abs(A @ x - probe).max()) <= 1e-10 * scale:
            return lu.solve
    try:
        lu = spla.splu(A, permc_spec="COLAMD")
    except RuntimeError as exc:  # exactly singular matrix
        raise _singular_error() from exc
    return lu.solve


def _pardiso(matrix: sp.spmatrix) -> Solve:
    try:
        import pypardiso
    except ImportError as exc:  # pragma: no cover - optional
        raise ImportError(
            "linear solver 'pardiso' needs the optional package pypardiso: "
            "pip install 'needleplan[fast]'"
        ) from exc
    A = sp.csr_matrix(matrix)
    solver = pypardiso.PyPardisoSolver(mtype=11)
    solver.set_iparm(1, 1)
    solver.factorize(A)

    def solve(b: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(solver.solve(A, b)).reshape(-1)

    return solve


register_linear_solver("scipy", _scipy_superlu)
register_linear_solver("pardiso", _pardiso)
