"""MKL Pardiso as a :class:`~needleplan.fem.linsolve.LinearSolver` (optional: ``needleplan[fast]``).

The MKL runtime comes with the optional package ``pypardiso`` (BSD licence; MKL itself under
Intel's Simplified Software Licence); ``mkl_rt`` is loaded once per process from where that
package's ``mkl`` dependency puts it (:func:`_mkl_runtime`, without importing pypardiso), and
the solver drives Pardiso's phases itself:

- matrix type ``-2`` (real symmetric indefinite, Bunch-Kaufman pivoting; only the upper triangle
  is passed): as fast as Cholesky on the positive definite tangents of stable states, and it
  neither fails on the indefinite tangents met far from equilibrium nor hides them: the number
  of negative eigenvalues is reported (``Factor.negative_eigenvalues``). A matrix that is not
  symmetric (checked with random probes) is factored as a general one (type 11) instead;
- Pardiso's default parameters (``pardisoinit``: METIS nested dissection, 2x2 pivots) with
  zero-based indices; results are the same from run to run, and from ``threaded_from_dofs``
  unknowns (where MKL's threads may be used) the same on any number of threads: there Pardiso
  runs in conditional numerical reproducibility mode (``iparm(34)``, with the sequential METIS
  ordering), which makes its solves 25-40 % slower and is not needed on one thread (tested);
- the symbolic analysis is kept per handle and reused (numeric phase only) when the next matrix
  has the same sparsity pattern;
- a factorization's MKL memory is released as soon as its ``solve`` is dropped (the handle's
  numeric factor is freed; at most ``keep_idle`` handles keep their symbolic analysis for
  reuse);
- on request (``factorize(matrix, single=True)``) the factorization and the solves run in
  single precision (``iparm(28) = 1``): about 1.5x faster for a factor accurate to about 1e-5,
  the preconditioner of Newton-Krylov (:mod:`needleplan.fem.newton`). A symmetric
  single-precision factor uses 1x1 diagonal pivots (``iparm(21) = 0``), which the tangents
  (positive definite, or quasi-definite in their mixed form) need: its solves are 5-15 % faster
  than with 2x2 pivots; where a pivot had to be perturbed, the matrix is factored again with
  Bunch-Kaufman's 2x2 pivots, as in double precision.
"""

from __future__ import annotations

import ctypes
import glob
import importlib.util
import logging
import os
import site
import sys
import threading
import weakref
from ctypes.util import find_library
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan.fem.linsolve import Factor, pattern_key, singular_error
from needleplan.fem.pinned import SymmetricUpper, symmetric_by_probe, upper_triangle

Array = NDArray[np.float64]
log = logging.getLogger(__name__)
_I32P = ctypes.POINTER(ctypes.c_int32)
_I64P = ctypes.POINTER(ctypes.c_int64)
# Pardiso's constant arguments (read only): maxfct = mnum = 1, msglvl = 0
_ONE = ctypes.byref(ctypes.c_int32(1))
_ZERO = ctypes.byref(ctypes.c_int32(0))

_LIB: Any = None
_LIB_ERROR: str | None = None
_LIB_LOCK = threading.Lock()


def _mkl_runtime() -> ctypes.CDLL:
    """``mkl_rt`` loaded: where pypardiso would find it, without importing pypardiso.

    pypardiso is required (it brings MKL), but importing it costs about 0.5 s a process: at
    import and again per solver it searches ``sys.prefix/lib*/**`` recursively (the whole of
    site-packages) whenever ``mkl_rt`` is not on the loader's path, which is the case for the
    ``mkl`` wheel. The wheel puts it directly in ``<prefix>/lib`` (``Library/bin`` on Windows):
    after pypardiso's own ``PYPARDISO_MKL_RT`` that is looked at first (the environment's own
    MKL before a system one), then the loader's path (``find_library``); pypardiso's search
    remains the fallback.
    """
    if importlib.util.find_spec("pypardiso") is None:
        raise ImportError("No module named 'pypardiso'")
    named = os.environ.get("PYPARDISO_MKL_RT")
    if named:
        return ctypes.CDLL(named)
    for base in (b for b in (sys.prefix, site.USER_BASE) if b):
        for folder in ("lib", "Lib", "Library/bin"):
            for path in sorted(glob.glob(os.path.join(base, folder, "*mkl_rt*")), key=len):
                try:
                    return ctypes.CDLL(path)
                except OSError:
                    continue
    named = find_library("mkl_rt")
    if named:
        return ctypes.CDLL(named)
    import pypardiso

    return pypardiso.PyPardisoSolver().libmkl


def _load() -> Any:
    """The loaded ``mkl_rt`` library (:func:`_mkl_runtime`), with the prototypes set; cached."""
    global _LIB, _LIB_ERROR
    with _LIB_LOCK:
        if _LIB is None and _LIB_ERROR is None:
            try:
                lib = _mkl_runtime()
                pt = ctypes.POINTER(ctypes.c_int64)
                i32 = ctypes.POINTER(ctypes.c_int32)
                lib.pardiso.argtypes = [
                    pt,
                    i32,
                    i32,
                    i32,
                    i32,
                    i32,
                    ctypes.c_void_p,
                    i32,
                    i32,
                    i32,
                    i32,
                    i32,
                    i32,
                    ctypes.c_void_p,
                    ctypes.c_void_p,
                    i32,
                ]
                lib.pardiso.restype = None
                lib.pardisoinit.argtypes = [pt, i32, i32]
                lib.pardisoinit.restype = None
                lib.MKL_Set_Num_Threads_Local.argtypes = [ctypes.c_int]
                lib.MKL_Set_Num_Threads_Local.restype = ctypes.c_int
                _LIB = lib
            except (ImportError, OSError, AttributeError) as exc:
                _LIB_ERROR = f"{type(exc).__name__}: {exc}"
    if _LIB is None:
        raise ImportError(
            "linear solver 'pardiso' needs the optional package pypardiso (with MKL): "
            f"pip install 'needleplan[fast]' ({_LIB_ERROR})"
        )
    return _LIB


def pardiso_available() -> bool:
    """Whether MKL Pardiso can be loaded (``pypardiso`` installed and ``mkl_rt`` found)."""
    try:
        _load()
    except ImportError:
        return False
    return True


_ERRORS = {
    -1: "input inconsistent",
    -2: "not enough memory",
    -3: "reordering problem",
    -4: "zero pivot, numerical factorization problem",
    -5: "unclassified (internal) error",
    -6: "reordering failed",
    -7: "diagonal matrix is singular",
    -8: "32-bit integer overflow problem",
    -9: "not enough memory for out-of-core solver",
    -10: "error opening out-of-core files",
    -11: "read/write error with out-of-core files",
    -12: "wrong pardiso_64 parameter",
}


class _Handle:
    """One Pardiso instance (``pt``): a symbolic analysis and at most one numeric factor."""

    def __init__(self, mtype: int, single: bool = False) -> None:
        self.mtype = mtype
        self.single = bool(single)
        self.pt = np.zeros(64, dtype=np.int64)
        self.iparm = np.zeros(64, dtype=np.int32)
        # the arguments that stay the same for every call (ctypes objects cost microseconds
        # each, and a solve of a small system costs tens of them)
        self._pt_arg = self.pt.ctypes.data_as(_I64P)
        self._iparm_arg = self.iparm.ctypes.data_as(_I32P)
        self._args_of: sp.csr_matrix | None = None  # the matrix whose pointers are kept
        self._matrix_args: tuple[Any, Any, Any] = (None, None, None)
        self.key: bytes | None = None  # pattern of the analysis held
        self.defaults = (3, 0)  # pardisoinit's iparm(2) and iparm(34), read by init()
        self.matrix: sp.csr_matrix | None = None  # arrays Pardiso may read again in solves
        self.factored = False
        self.n = 0
        self.threads = 0

    def call(
        self, phase: int, matrix: sp.csr_matrix | None, b: Array | None = None
    ) -> Array | None:
        lib = _load()
        i32 = ctypes.c_int32
        err = i32(0)
        A = matrix if matrix is not None else self.matrix
        if A is None:
            data = ia = ja = None
            n = max(self.n, 1)
        else:
            if A is not self._args_of:
                self._matrix_args = (
                    A.data.ctypes.data,
                    A.indptr.ctypes.data_as(_I32P),
                    A.indices.ctypes.data_as(_I32P),
                )
                # kept for the solves with the factored matrix only (dropped with it)
                self._args_of = A if A is self.matrix else None
            data, ia, ja = self._matrix_args
            n = A.shape[0]
        nrhs = 1
        x = None
        # 0: MKL's global setting (threadpoolctl limits it); small systems run on one thread
        previous = lib.MKL_Set_Num_Threads_Local(self.threads)
        if b is not None:
            nrhs = 1 if b.ndim == 1 else b.shape[1]
            x = np.zeros_like(b)
        lib.pardiso(
            self._pt_arg,
            _ONE,  # maxfct
            _ONE,  # mnum
            ctypes.byref(i32(self.mtype)),
            ctypes.byref(i32(phase)),
            ctypes.byref(i32(n)),
            data,
            ia,
            ja,
            None,  # perm
            ctypes.byref(i32(nrhs)),
            self._iparm_arg,
            _ZERO,  # msglvl
            None if b is None else b.ctypes.data,
            None if x is None else x.ctypes.data,
            ctypes.byref(err),
        )
        lib.MKL_Set_Num_Threads_Local(previous)
        if err.value != 0:
            text = _ERRORS.get(err.value, "unknown error")
            if err.value in (-4, -7):
                raise singular_error(f" (Pardiso error {err.value}: {text})")
            raise RuntimeError(f"Pardiso phase {phase} failed: error {err.value} ({text})")
        return x

    def init(self) -> None:
        """Fresh handle with Pardiso's default parameters for the matrix type, 0-based indices."""
        lib = _load()
        self.pt[:] = 0
        self.iparm[:] = 0
        lib.pardisoinit(
            self.pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
            ctypes.byref(ctypes.c_int32(self.mtype)),
            self.iparm.ctypes.data_as(ctypes.POINTER(ctypes.c_int32)),
        )
        self.defaults = (int(self.iparm[1]), int(self.iparm[33]))  # ordering, reproducibility
        self.iparm[0] = 1  # use the values in iparm (the defaults just set) ...
        self.iparm[34] = 1  # ... with zero-based ia/ja
        self.iparm[27] = 1 if self.single else 0  # precision of the values, factor and solves
        # Iterative refinement only when pivots were perturbed (pardisoinit asks for two steps
        # always for symmetric indefinite matrices, which triples the cost of a solve; Newton
        # iterates anyway).
        self.iparm[7] = 0
        self.iparm[18] = -1  # report the factorization's flops (after the analysis)
        self.key = None
        self.factored = False

    def set_reproducible(self, on: bool) -> None:
        """Reproducibility mode on, or off (pardisoinit's values); before an analysis.

        On, the factor and the solutions are the same to the bit whatever the number of MKL
        threads; without it two threads give other bits from run to run. It needs METIS's
        sequential nested dissection (pardisoinit's default, 3, is the OpenMP one, which is
        not reproducible), and it makes the solves 25-40 % slower (measured on one thread:
        0.93 -> 1.26 ms at the paper's resolution, 4.65 -> 5.65 ms on the band mesh), so it
        is used only where threads may be (see ``PardisoSolver``).
        """
        self.iparm[1] = 2 if on else self.defaults[0]
        self.iparm[33] = 1 if on else self.defaults[1]

    def release_factor(self) -> None:
        """Free the numeric factor (phase 0), keep the symbolic analysis."""
        if self.factored:
            self.call(0, None)
            self.factored = False
        self.matrix = None
        self._args_of = None
        self._matrix_args = (None, None, None)

    def free(self) -> None:
        """Free all memory of this handle (phase -1)."""
        if self.key is not None or self.factored:
            self.call(-1, None)
        self.key = None
        self.factored = False
        self.matrix = None
        self._args_of = None
        self._matrix_args = (None, None, None)


class PardisoSolver:
    """MKL Pardiso (see the module docstring); needs ``pip install 'needleplan[fast]'``.

    Parameters
    ----------
    symmetric : bool
        Treat matrices as symmetric (matrix type -2, upper triangle) when they are; unsymmetric
        ones always fall back to the general type 11.
    keep_idle : int
        Handles of dropped factorizations kept (factor freed, symbolic analysis kept) so that
        the next matrix with the same pattern skips the analysis.
    threads : int or None
        MKL threads for Pardiso. None: one thread below ``threaded_from_dofs`` unknowns (where
        threads cost more than they save, and spin against the caller's numpy), MKL's global
        setting above (which ``threadpoolctl.threadpool_limits`` lowers in parallel runs).
    threaded_from_dofs : int
        Size (unknowns) from which MKL's threads are used when ``threads`` is None, and from
        which Pardiso runs in reproducibility mode (whatever ``threads``), so that a large
        system's answer is the same on one thread (parallel runs) or several (a single run).
    mixed_form : bool
        Factor tangents that come with condensed parts (the nodal-volume tet's, see
        :mod:`needleplan.fem.condensed`) in their mixed, one-ring form (symmetric indefinite,
        which type -2 handles).

    The object itself holds no MKL state when pickled: workers start with empty handles.
    """

    #: it keeps the symbolic analysis of recent patterns (see ``linsolve.factorize_free``)
    pattern_reuse = True
    #: it factors in single precision on request (``factorize(matrix, single=True)``)
    single_precision = True
    #: a factorization's flop is worth this many solve flops (``linsolve.refactor_flop_ratio``):
    #: the band mesh's single-precision factor takes 2129 Mflop in about 0.16 s and its solve
    #: 13.6 Mflop in about 5 ms (5x the rate), and an iteration also evaluates the forces;
    #: target set 5 on the band mesh, alternating in one process: 4 -> 0.89x, 8 -> 0.85-0.94x, 16 ->
    #: 0.98x of the time without the rule (473 -> 403 iterations for 10 -> 12 factorizations
    #: at 8); at the paper's resolution 0.95-0.97x at 4, 8 and 16
    refactor_flop_ratio = 8.0

    def __init__(
        self,
        symmetric: bool = True,
        keep_idle: int = 2,
        threads: int | None = None,
        threaded_from_dofs: int = 30000,
        mixed_form: bool = True,
    ) -> None:
        self.symmetric = bool(symmetric)
        self.mixed_form = bool(mixed_form)
        self.keep_idle = int(keep_idle)
        self.threads = threads
        self.threaded_from_dofs = int(threaded_from_dofs)
        self._idle: list[_Handle] = []
        self._lock = threading.Lock()
        self.analyses = 0  # symbolic analyses done by this object
        self.factorizations = 0

    @property
    def prefers_mixed_form(self) -> bool:
        """Whether tangents with condensed parts are factored in their mixed form."""
        return self.mixed_form and self.symmetric

    @property
    def symmetric_upper(self) -> bool:
        """Whether :meth:`factorize` takes :class:`~needleplan.fem.pinned.SymmetricUpper`.

        Such a matrix comes as its upper triangle and pattern key: nothing to prepare.
        """
        return self.symmetric

    def __repr__(self) -> str:
        return (
            f"PardisoSolver(symmetric={self.symmetric}, keep_idle={self.keep_idle}, "
            f"threads={self.threads}, mixed_form={self.mixed_form})"
        )

    def __getstate__(self) -> dict[str, Any]:
        return {
            "symmetric": self.symmetric,
            "keep_idle": self.keep_idle,
            "threads": self.threads,
            "threaded_from_dofs": self.threaded_from_dofs,
            "mixed_form": self.mixed_form,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state)  # type: ignore[misc]

    def __del__(self) -> None:
        for h in getattr(self, "_idle", []):
            try:
                h.free()
            except Exception:  # noqa: BLE001 - interpreter shutdown
                pass

    # ------------------------------------------------------------------ handle pool
    def _take(self, key: bytes, mtype: int, single: bool = False) -> _Handle:
        with self._lock:
            for i, h in enumerate(self._idle):
                if h.key == key and h.mtype == mtype and h.single == single:
                    return self._idle.pop(i)
            if self._idle and self._idle[0].mtype == mtype and self._idle[0].single == single:
                h = self._idle.pop(0)  # the oldest idle one: drop its analysis
                h.free()
                h.init()
                return h
        h = _Handle(mtype, single)
        h.init()
        return h

    def _give_back(self, h: _Handle) -> None:
        try:
            h.release_factor()
        except Exception:  # noqa: BLE001 - finalizer: never raise
            h.key = None
        with self._lock:
            self._idle.append(h)
            while len(self._idle) > self.keep_idle:
                old = self._idle.pop(0)
                try:
                    old.free()
                except Exception:  # noqa: BLE001
                    pass

    def release(self) -> None:
        """Free the idle handles' memory now."""
        with self._lock:
            idle, self._idle = self._idle, []
        for h in idle:
            h.free()

    # ------------------------------------------------------------------ factorization
    def _threads(self, n: int) -> int:
        if self.threads is not None:
            return max(1, int(self.threads))
        return 1 if n < self.threaded_from_dofs else 0

    def _reproducible(self, n: int) -> bool:
        """Whether an n-unknown system is factored in reproducibility mode.

        Where threads may be used: from ``threaded_from_dofs`` unknowns whatever ``threads``
        says (so one thread and several give the same bits), and at any size with more than
        one thread asked for.
        """
        return n >= self.threaded_from_dofs or (self.threads is not None and self.threads > 1)

    def prepare(self, matrix: sp.spmatrix, single: bool = False) -> tuple[sp.csr_matrix, int]:
        """The matrix as Pardiso reads it (upper triangle for symmetric) and its type.

        ``single``: with float32 values.
        """
        A = sp.csr_matrix(matrix, dtype=np.float64)
        if A.shape[0] != A.shape[1]:
            raise ValueError(f"the matrix must be square, got shape {A.shape}")
        if not np.all(np.isfinite(A.data)):
            raise singular_error(" (non-finite entries)")
        mtype = -2 if self.symmetric and symmetric_by_probe(A) else 11
        if not A.has_sorted_indices:
            A = A.copy()
            A.sort_indices()
        if mtype == -2:
            A = upper_triangle(A)
        elif np.any(np.diff(A.indptr) == 0):
            raise singular_error(" (an empty row)")
        A.indptr = A.indptr.astype(np.int32, copy=False)
        A.indices = A.indices.astype(np.int32, copy=False)
        if single:
            A = sp.csr_matrix((A.data.astype(np.float32), A.indices, A.indptr), shape=A.shape)
        return A, mtype

    def analyse(self, matrix: sp.spmatrix) -> None:
        """Do the symbolic analysis of ``matrix``'s pattern now (kept in an idle handle)."""
        A, mtype = self.prepare(matrix)
        h = self._take(pattern_key(A), mtype)
        h.threads = self._threads(A.shape[0])
        if h.key is None:
            h.set_reproducible(self._reproducible(A.shape[0]))
            h.call(11, A)
            h.key = pattern_key(A)
            h.n = A.shape[0]
            self.analyses += 1
        self._give_back(h)

    def factorize(self, matrix: sp.spmatrix | SymmetricUpper, single: bool = False) -> Factor:
        """Factor ``matrix`` (square, sparse); the factor is freed when the result is dropped.

        ``single``: factor and solve in single precision (a preconditioner's factor, accurate
        to about 1e-5 relative; right-hand sides and solutions stay float64 for the caller).
        A :class:`~needleplan.fem.pinned.SymmetricUpper` matrix is taken as it is (its upper
        triangle and pattern key: no symmetry probe, no triangle to take, no digest to compute).
        """
        if isinstance(matrix, SymmetricUpper) and self.symmetric:
            A, mtype, key = matrix.matrix, -2, matrix.key
            if not np.all(np.isfinite(A.data)):
                raise singular_error(" (non-finite entries)")
            if single:
                A = sp.csr_matrix((A.data.astype(np.float32), A.indices, A.indptr), shape=A.shape)
        else:
            if isinstance(matrix, SymmetricUpper):
                matrix = matrix.full()
            A, mtype = self.prepare(matrix, single)
            key = pattern_key(A)
        n = A.shape[0]
        h = self._take(key, mtype, single)
        h.threads = self._threads(n)
        if h.single and mtype == -2:
            # 1x1 diagonal pivots (module docstring), tried first by every factorization, so
            # that a fallback to 2x2 pivots below leaves no history on the handle
            h.iparm[20] = 0
        try:
            if h.key == key:
                h.call(22, A)
            else:
                h.set_reproducible(self._reproducible(n))
                h.call(12, A)
                h.key = key
                self.analyses += 1
            if h.iparm[13] > 0 and mtype == -2 and h.iparm[20] == 0:
                # a diagonal pivot was too small: again with 2x2 pivots (Bunch-Kaufman)
                h.iparm[20] = 1
                h.call(22, A)
        except BaseException:
            h.free()
            raise
        h.n = n
        h.matrix = A
        h.factored = True
        self.factorizations += 1
        neg = int(h.iparm[22]) if mtype == -2 else None
        solve = _HandleSolve(h)
        # iparm(19): Mflops of the factorization (from the analysis); iparm(18): entries of
        # the factors (L's for a symmetric matrix, solved forward and backward: 4 flops each)
        per_entry = 4.0 if mtype == -2 else 2.0
        costs = (float(h.iparm[18]) * 1e6, per_entry * float(h.iparm[17]))
        factor = Factor(solve, n, neg, single=single, costs=costs if costs[0] > 0 else None)
        weakref.finalize(factor, self._give_back, h)
        if h.iparm[13] > 0:
            # Pivots were perturbed (by 1e-8 of the norm): fine on an indefinite matrix, but on
            # a singular one the solution is garbage (a probe is not solved to 1e-6 relative:
            # condition number beyond ~1e10).
            full = (
                matrix.full()
                if isinstance(matrix, SymmetricUpper)
                else sp.csr_matrix(matrix, dtype=np.float64)
            )
            probe = np.ones(n)
            x = solve(probe)
            if not (
                np.all(np.isfinite(x))
                and np.abs(full @ x - probe).max() <= (1e-3 if single else 1e-6)
            ):
                raise singular_error(f" ({int(h.iparm[13])} perturbed pivots in Pardiso)")
        return factor


class _HandleSolve:
    """Back-substitution with a factored handle (phase 33)."""

    def __init__(self, handle: _Handle) -> None:
        self.h = handle

    def __call__(self, b: Array) -> Array:
        rhs = np.asfortranarray(b, dtype=np.float32 if self.h.single else np.float64)
        x = self.h.call(33, None, rhs)
        assert x is not None
        return np.ascontiguousarray(x, dtype=np.float64)


def _register() -> None:
    from needleplan.fem import linsolve

    if "pardiso" not in linsolve._REGISTRY:
        linsolve.register_linear_solver("pardiso", PardisoSolver())


_register()
