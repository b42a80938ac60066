"""Sparse direct solvers as values: ``solver.factorize(A)`` returns a callable ``solve(b)``.

A linear solver is any object with a ``factorize(matrix) -> solve`` method (the
:class:`LinearSolver` protocol); ``solve(b)`` returns x with ``A x = b`` for b of shape (n,) or
(n, k). Pass solver objects wherever a solver is asked for (``NewtonOptions(linear_solver=...)``),
or a name of the registry below, which is a thin layer over such objects:

- ``"scipy"``: :class:`ScipySolver`, SuperLU from scipy, always available; symmetric mode with a
  fill-reducing ordering, an LU with partial pivoting as fallback on indefinite matrices;
- ``"pardiso"``: :class:`needleplan.fem.pardiso.PardisoSolver`, MKL Pardiso through the optional
  package ``pypardiso`` (``pip install 'needleplan[fast]'``), symmetric indefinite;
- ``"auto"`` (the default): the fastest of these that is installed (Pardiso, else scipy).

The factors our solvers return (:class:`Factor`) also tell ``negative_eigenvalues`` (the inertia
of a symmetric matrix: 0 on a stable equilibrium) where the factorization provides it.

Solvers may do work once per sparsity pattern (``analyse(matrix)``: a fill-reducing ordering,
Pardiso's symbolic factorization) and reuse it for every matrix with that pattern;
``factorize`` calls it by itself. Solvers that say ``single_precision = True`` also factor in
single precision on request (``factorize(matrix, single=True)``): half the memory traffic of a
solve, for a factor accurate to about 1e-5, which is what a preconditioner needs
(:func:`factorize_free`, Newton-Krylov in :mod:`needleplan.fem.newton`).
``register_linear_solver(name, solver)`` adds a solver object,
or a plain ``factory(A) -> solve`` function, under a name. Registrations live in the process that
makes them: for work in spawned worker processes (``needleplan reproduce``, Dask), register at
import time of a module that the workers import too, or pass the solver object itself (picklable).
"""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan.errors import SolverError
from needleplan.fem import pinned
from needleplan.fem.condensed import CondensedParts

Array = NDArray[np.float64]
Solve = Callable[[Array], Array]
Factory = Callable[[sp.csr_matrix], Solve]
log = logging.getLogger(__name__)


@runtime_checkable
class LinearSolver(Protocol):
    """What the Newton solver needs: factor a square sparse matrix, get a ``solve(b)`` back."""

    def factorize(self, matrix: sp.spmatrix) -> Solve:
        """Factor ``matrix`` (n, n); the returned callable maps b (n,) or (n, k) to x."""
        ...


class Factor:
    """A factorized matrix: ``factor(b)`` solves ``A x = b``.

    Attributes
    ----------
    n : int
        Size of the matrix.
    negative_eigenvalues : int or None
        Number of negative eigenvalues of the (symmetric) matrix, from the factorization's
        inertia; None when the factorization does not provide it (unsymmetric or pivoted LU).
    single : bool
        Factored in single precision: solves are accurate to about 1e-5 relative (a
        preconditioner), not to round-off.
    costs : (float, float) or None
        ``(factorization flops, flops of one solve)``: the floating-point operations the
        factorization took and those of one back-substitution (two per stored entry of the
        triangular factors), where the solver tells or they can be counted; None otherwise.
        The Newton solver weighs a kept factor against a fresh one with them
        (``NewtonOptions.refactor_flop_ratio``).
    """

    def __init__(
        self,
        solve: Solve,
        n: int,
        negative_eigenvalues: int | None | Callable[[], int | None] = None,
        single: bool = False,
        costs: tuple[float, float] | None | Callable[[], tuple[float, float] | None] = None,
    ) -> None:
        self._solve = solve
        self.n = n
        self._neg = negative_eigenvalues
        self.single = bool(single)
        self._costs = costs

    def __call__(self, b: Array) -> Array:
        """Solve ``A x = b`` for b (n,) or (n, k)."""
        b = np.asarray(b, dtype=np.float64)
        if b.shape[0] != self.n:
            raise ValueError(f"right-hand side has {b.shape[0]} rows, the matrix {self.n}")
        return self._solve(b)

    @property
    def negative_eigenvalues(self) -> int | None:
        """Inertia: the number of negative eigenvalues, or None if unknown."""
        if callable(self._neg):
            self._neg = self._neg()
        return self._neg

    @property
    def costs(self) -> tuple[float, float] | None:
        """``(factorization flops, flops of one solve)``, or None if unknown."""
        if callable(self._costs):
            self._costs = self._costs()
        return self._costs


def pattern_key(matrix: sp.csr_matrix | sp.csc_matrix) -> bytes:
    """A digest of the shape and sparsity pattern of a compressed sparse matrix."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.asarray(matrix.shape, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(matrix.indptr).tobytes())
    h.update(np.ascontiguousarray(matrix.indices).tobytes())
    return h.digest()


def singular_error(detail: str = "") -> SolverError:
    """The error raised for a (numerically) singular tangent."""
    return SolverError(
        "the tangent stiffness matrix is singular: the body can move rigidly (fix enough "
        "nodes to remove rigid-body motion) or the state is unstable" + detail,
        reason="linear_solver",
    )


def _check_square(matrix: sp.spmatrix) -> None:
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1]:
        raise ValueError(f"the matrix must be square, got shape {matrix.shape}")


class ScipySolver:
    """SuperLU (scipy) in symmetric mode with a fill-reducing ordering; always available.

    The tangent is symmetric (and positive definite on stable states), so the factorization
    first runs SuperLU's symmetric mode (the same symmetric permutation of rows and columns, no
    off-diagonal pivoting) and accepts it when its backward error on a probe vector is at
    round-off level; otherwise (indefinite, badly conditioned) a general LU with partial
    pivoting (COLAMD) is used.

    Parameters
    ----------
    ordering : ``"auto"``, ``"metis"``, ``"rcm"``, ``"mmd"`` or ``"colamd"``
        Fill-reducing ordering. ``"metis"`` (nested dissection, optional package ``pymetis``)
        and ``"rcm"`` (reverse Cuthill-McKee) are computed here once per sparsity pattern and
        applied symmetrically before SuperLU (which then keeps the order); ``"mmd"`` and
        ``"colamd"`` are SuperLU's own (``MMD_AT_PLUS_A``, ``COLAMD``), recomputed at every
        factorization. ``"auto"``: ``"metis"`` when pymetis is installed, else ``"mmd"``.
    cache_patterns : int
        How many sparsity patterns keep their ordering.
    mixed_form : bool or None
        Factor tangents that come with condensed parts (the nodal-volume tet's, see
        :mod:`needleplan.fem.condensed`) in their mixed, one-ring form. None: with the
        ``"metis"`` and ``"mmd"`` orderings, where it was measured (set 5 on the 2624-node band
        mesh, same Newton iterations and factorizations: 1.37x faster insertions with either;
        no change at 653 nodes); ``"rcm"`` and ``"colamd"`` factor the condensed matrix.
    """

    orderings = ("auto", "metis", "rcm", "mmd", "colamd")
    #: it caches an analysis per sparsity pattern (see :func:`factorize_free`)
    pattern_reuse = True
    #: it factors in single precision on request (``factorize(matrix, single=True)``)
    single_precision = True
    #: no cost-based renewal of kept factors (:func:`refactor_flop_ratio`): measured on the
    #: band mesh (set 5, plain install), 3 gave 473 -> 466 iterations for the same 10
    #: factorizations (within noise) and 8 renewed too early (425 iterations, 11
    #: factorizations, 4 % slower): SuperLU's factorization is slow per flop
    refactor_flop_ratio = 0.0

    def __init__(
        self, ordering: str = "auto", cache_patterns: int = 64, mixed_form: bool | None = None
    ) -> None:
        if ordering not in self.orderings:
            raise ValueError(f"unknown ordering {ordering!r}; known: {list(self.orderings)}")
        self.ordering = ordering
        self.cache_patterns = int(cache_patterns)
        self.mixed_form = mixed_form
        self._cache: OrderedDict[bytes, NDArray[np.int64]] = OrderedDict()

    def __repr__(self) -> str:
        extra = "" if self.mixed_form is None else f", mixed_form={self.mixed_form!r}"
        return f"ScipySolver(ordering={self.ordering!r}{extra})"

    def __getstate__(self) -> dict[str, Any]:
        return {
            "ordering": self.ordering,
            "cache_patterns": self.cache_patterns,
            "mixed_form": self.mixed_form,
        }

    @property
    def prefers_mixed_form(self) -> bool:
        """Whether tangents with condensed parts are factored in their mixed form."""
        if self.mixed_form is not None:
            return bool(self.mixed_form)
        return self.resolved_ordering() in ("metis", "mmd")

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state)  # type: ignore[misc]

    def resolved_ordering(self) -> str:
        """The ordering actually used (``"auto"`` resolved)."""
        if self.ordering != "auto":
            return self.ordering
        from needleplan.fem.ordering import have_metis

        return "metis" if have_metis() else "mmd"

    def analyse(self, matrix: sp.spmatrix) -> NDArray[np.int64] | None:
        """The fill-reducing permutation of ``matrix``'s pattern (cached), or None for SuperLU's."""
        method = self.resolved_ordering()
        if method in ("mmd", "colamd"):
            return None
        A = sp.csr_matrix(matrix)
        key = pattern_key(A)
        perm = self._cache.get(key)
        if perm is None:
            from needleplan.fem.ordering import fill_reducing_permutation

            perm = fill_reducing_permutation(A, method)
            self._cache[key] = perm
            while len(self._cache) > self.cache_patterns:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return perm

    def factorize(self, matrix: sp.spmatrix, single: bool = False) -> Factor:
        """Factor the square sparse ``matrix``; returns a :class:`Factor`.

        ``single``: factor in single precision (SuperLU's ``s`` routines), for a
        preconditioner: solves accurate to about 1e-5 relative, about twice as fast.
        """
        import scipy.sparse.linalg as spla

        _check_square(matrix)
        n = matrix.shape[0]
        method = self.resolved_ordering()
        perm = self.analyse(matrix)
        A = sp.csc_matrix(matrix)
        Ap = A if perm is None else sp.csc_matrix(A[perm][:, perm])
        dtype = np.float32 if single else np.float64
        if single:
            Ap = Ap.astype(np.float32)
        # backward error on the probe accepted from the symmetric mode: round-off of the
        # precision (1e-10 in double; float32's epsilon is 1.2e-7)
        backward_tol = 1e-4 if single else 1e-10
        spec = {"metis": "NATURAL", "rcm": "NATURAL", "mmd": "MMD_AT_PLUS_A", "colamd": "COLAMD"}
        lu = None
        if method != "colamd":
            try:
                lu = spla.splu(
                    Ap,
                    permc_spec=spec[method],
                    diag_pivot_thresh=0.0,
                    options={"SymmetricMode": True},
                )
            except RuntimeError:
                lu = None
        if lu is not None:
            # Without pivoting the factorization can be unstable on an indefinite matrix:
            # accept it only if its backward error on a probe vector is at round-off level.
            probe = np.ones(n, dtype=dtype)
            x = lu.solve(probe).astype(np.float64)
            scale = float(abs(Ap).sum(axis=1).max()) * float(np.abs(x).max()) + 1.0
            backward = float(np.abs(Ap @ x - 1.0).max())
            if not (np.all(np.isfinite(x)) and backward <= backward_tol * scale):
                lu = None
        symmetric = lu is not None
        if lu is None:
            try:
                lu = spla.splu(Ap, permc_spec="COLAMD")
            except RuntimeError as exc:  # exactly singular matrix
                raise singular_error() from exc
        lu_ = lu

        if perm is None and not single:
            solve: Solve = lu_.solve
        else:
            inverse = None
            if perm is not None:
                inverse = np.empty_like(perm)
                inverse[perm] = np.arange(n)

            def solve(b: Array) -> Array:
                x = lu_.solve(np.ascontiguousarray(b if perm is None else b[perm], dtype=dtype))
                return (x if inverse is None else x[inverse]).astype(np.float64, copy=False)

        def inertia() -> int | None:
            # symmetric mode: A_p = L U with U = D L^T and equal row and column permutations,
            # so the signs of U's diagonal are the signs of the eigenvalues (Sylvester).
            if not symmetric or not np.array_equal(lu_.perm_r, lu_.perm_c):
                return None
            return int(np.count_nonzero(lu_.U.diagonal() < 0))

        return Factor(solve, n, inertia, single=single, costs=lambda: lu_costs(lu_))


def lu_costs(lu: Any) -> tuple[float, float]:
    """``(factorization flops, solve flops)`` of a SuperLU factorization ``P_r A P_c = L U``.

    Eliminating pivot k takes one division per entry below it in L and a multiply-add per
    pair of entries of L's column k (below the diagonal) and U's row k (right of it):
    ``sum_k l_k + 2 l_k u_k``; a solve takes two flops per stored entry of L and U. (Reads
    the factors' patterns: a copy of L and U, about 1 % of the factorization.)
    """
    L, U = lu.L, lu.U
    n = L.shape[0]
    below = np.diff(L.indptr).astype(np.float64) - 1.0  # L stores its unit diagonal
    right = np.bincount(U.indices, minlength=n).astype(np.float64) - 1.0
    flops = float(below.sum() + 2.0 * np.dot(below, right))
    return flops, 2.0 * float(L.nnz + U.nnz - n)


class FunctionSolver:
    """Adapter of a plain ``factory(A) -> solve`` function to the :class:`LinearSolver` protocol."""

    def __init__(self, factory: Factory) -> None:
        self.factory = factory

    def __repr__(self) -> str:
        return f"FunctionSolver({getattr(self.factory, '__name__', self.factory)!r})"

    def factorize(self, matrix: sp.spmatrix) -> Solve:
        """``factory(matrix)``."""
        return self.factory(sp.csr_matrix(matrix))


class AutoSolver:
    """The fastest installed solver: Pardiso when ``pypardiso`` loads, else :class:`ScipySolver`.

    Resolved on first use in each process (so a pickled ``"auto"`` picks what the worker has).
    """

    def __init__(self) -> None:
        self._chosen: LinearSolver | None = None

    def __repr__(self) -> str:
        return "AutoSolver()"

    def __getstate__(self) -> dict[str, Any]:
        return {}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._chosen = None

    def chosen(self) -> LinearSolver:
        """The solver this resolves to in this process."""
        if self._chosen is None:
            from needleplan.fem.pardiso import pardiso_available

            name = "pardiso" if pardiso_available() else "scipy"
            self._chosen = _REGISTRY[name]
            log.debug("linear solver 'auto' is %r", self._chosen)
        return self._chosen

    def factorize(self, matrix: sp.spmatrix, single: bool = False) -> Solve:
        """Factor with the chosen solver (``single``: in single precision, if it can)."""
        chosen = self.chosen()
        return _factor(chosen, matrix, single and supports_single_precision(chosen))

    @property
    def single_precision(self) -> bool:
        """Whether the chosen solver factors in single precision on request."""
        return supports_single_precision(self.chosen())

    @property
    def pattern_reuse(self) -> bool:
        """Whether the chosen solver keeps an analysis per sparsity pattern.

        :func:`factorize_free` then hands it every free block on one pattern (the pinned
        whole matrix), so that one analysis serves a whole insertion.
        """
        return reuses_patterns(self.chosen())

    @property
    def prefers_mixed_form(self) -> bool:
        """Whether the chosen solver factors condensed tangents in their mixed form."""
        return prefers_mixed_form(self.chosen())

    @property
    def symmetric_upper(self) -> bool:
        """Whether the chosen solver factors symmetric matrices given by their upper triangle."""
        return takes_symmetric_upper(self.chosen())

    @property
    def refactor_flop_ratio(self) -> float:
        """The chosen solver's :func:`refactor_flop_ratio`."""
        return refactor_flop_ratio(self.chosen())


_REGISTRY: dict[str, LinearSolver] = {}


def register_linear_solver(name: str, solver: LinearSolver | Factory) -> None:
    """Make ``solver`` (an object with ``factorize``, or a ``factory(A) -> solve``) a name."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a solver name must be a non-empty string, got {name!r}")
    if not isinstance(solver, LinearSolver):
        if not callable(solver):
            raise TypeError(f"solver {name!r} must have a factorize method or be callable")
        solver = FunctionSolver(solver)
    _REGISTRY[name] = solver


def linear_solver_names() -> list[str]:
    """Every registered name (whether or not its library is installed)."""
    return sorted(_REGISTRY)


def available_linear_solvers() -> list[str]:
    """Names of the registered solvers whose backing library is importable."""
    from needleplan.fem.pardiso import PardisoSolver, pardiso_available

    return [
        name
        for name, solver in _REGISTRY.items()
        if not isinstance(solver, PardisoSolver) or pardiso_available()
    ]


def get_linear_solver(spec: str | LinearSolver) -> LinearSolver:
    """The solver object for a registered name, or ``spec`` itself if it is a solver."""
    if isinstance(spec, str):
        try:
            return _REGISTRY[spec]
        except KeyError:
            raise ValueError(
                f"unknown linear solver {spec!r}; available: {sorted(_REGISTRY)}"
            ) from None
    # what isinstance(spec, LinearSolver) checks, without the Protocol's slow machinery (7 ms
    # of a 0.5 s insertion: Newton asks for its solver's properties at every solve)
    if callable(getattr(spec, "factorize", None)):
        return spec
    raise TypeError(f"a linear solver is a name or an object with factorize(), got {spec!r}")


def factorize(solver: str | LinearSolver, matrix: sp.spmatrix) -> Solve:
    """Factor the square sparse ``matrix`` with ``solver`` (name or object); returns solve(b)."""
    return get_linear_solver(solver).factorize(matrix)


class PatternMemory:
    """What :func:`factorize_free` remembers from one simulation's earlier factorizations.

    - per matrix size, the dofs free so far (those never free, the supports, are left out of
      the factored block; the others stay in it, pinned when not free this time);
    - per block shape, a reference pattern: the union of the patterns seen (explicit zeros
      added where a matrix lacks an entry).

    Every block then reaches the solver on one pattern that changes only when it grows, so a
    solver that keeps an analysis per pattern (:func:`reuses_patterns`) analyses a handful of
    times per insertion instead of at every factorization: sparse products drop entries that
    cancel to zero, the needle's constrained set changes at almost every step, and the embedded
    needle's coupling reaches new node pairs as it advances.

    One memory per simulation (the insertion's run state makes one): a simulation's numbers
    then depend on its inputs only, not on what the process solved before. The patterns change
    only the solver's orderings, so the results of different memories agree to round-off.
    """

    #: sizes and shapes remembered (the oldest are forgotten)
    keep = 4

    def __init__(self) -> None:
        self.ever_free: OrderedDict[int, NDArray[np.bool_]] = OrderedDict()
        self.reference: OrderedDict[tuple[int, int], sp.csr_matrix] = OrderedDict()
        self.growths = 0  # times a reference pattern grew (or was made)
        self.expected: sp.csr_matrix | None = None  # entries stored from the start (seed)
        self.may_be_free: NDArray[np.bool_] | None = None  # dofs kept from the start
        # per block shape: the reference's upper triangle and its digest (built when asked)
        self._upper: dict[tuple[int, int], tuple[sp.csr_matrix, bytes]] = {}

    def seed(self, pattern: sp.spmatrix) -> None:
        """Entries (N, N) that later matrices will have: store them from the first on.

        A simulation that knows where its coupling will grow (the embedded needle's stations
        along its straight path) seeds the reference patterns with it, so that they need not
        grow, and be analysed again, as the coupling reaches new entries. Every matrix of
        :func:`factorize_free` whose leading block is N x N (the mixed form's included) gets
        these entries as explicit zeros where it has none. Give whole 3 x 3 node blocks, so that
        the pattern holds in any per-node frames. Seeds add up: a second one joins the first
        (same shape).
        """
        P = sp.csr_matrix(pattern, dtype=np.float64)
        if P.shape[0] != P.shape[1]:
            raise ValueError(f"a seed pattern must be square, got {P.shape}")
        P.sum_duplicates()
        P.data[:] = 1.0
        if self.expected is not None:
            if self.expected.shape != P.shape:
                raise ValueError(
                    f"a seed of shape {P.shape} cannot join the seed of shape {self.expected.shape}"
                )
            P = (self.expected + P).tocsr()
            P.data[:] = 1.0
        self.expected = P

    def seeded(self, M: sp.csr_matrix, keep: NDArray[np.int64] | None = None) -> sp.csr_matrix:
        """``M`` stored on its pattern plus the seed's (values unchanged, nothing dropped).

        ``keep``: ``M`` is the block ``[keep][:, keep]`` of a matrix whose leading block the
        seed is; only the first block of each shape needs the seed (its reference pattern then
        holds it, see :meth:`on_reference_pattern`), so :func:`factorize_free` seeds only that.
        """
        P = self.expected
        n = M.shape[0]
        if P is None or M.shape[1] != n:
            return M
        if keep is not None:  # sorted: the seeded dofs first, then any extra unknowns
            inside = keep[keep < P.shape[0]]
            P = P[inside][:, inside]
        if n < P.shape[0]:
            return M
        if n > P.shape[0]:  # the leading block of a larger (mixed) matrix
            P = sp.csr_matrix(
                (P.data, P.indices, np.r_[P.indptr, np.full(n - P.shape[0], P.nnz)]), shape=M.shape
            )
        return _on_union(sp.csr_matrix(M), P)

    def __repr__(self) -> str:
        return f"PatternMemory(sizes={list(self.ever_free)}, growths={self.growths})"

    def expect_free(self, mask: NDArray[np.bool_]) -> None:
        """Dofs (N,) that later factorizations may free: kept in the factored block from the first.

        A simulation that knows which dofs can ever be free (all but the supports' prescribed
        ones) says so, so that a dof freed later (a needle node released from its prescribed
        position) does not grow the block and make it analysed again; the dofs of ``mask`` not
        free in a factorization are pinned in it. Applies to matrices of N unknowns and to
        larger ones whose leading block they are (the mixed form: its extra unknowns are free).
        """
        self.may_be_free = np.asarray(mask, dtype=bool).reshape(-1).copy()

    def free_so_far(self, n: int, free: NDArray[np.int64]) -> NDArray[np.bool_]:
        """(n,) mask of the dofs free in any factorization of size n so far, ``free`` included.

        With :meth:`expect_free` the dofs it names count as free from the first factorization.
        """
        ever = self.ever_free.get(n)
        if ever is None and self.may_be_free is not None and n >= self.may_be_free.size:
            ever = np.ones(n, dtype=bool)
            ever[: self.may_be_free.size] = self.may_be_free
            self.ever_free[n] = ever
        if ever is None or not np.all(ever[free]):
            ever = np.zeros(n, dtype=bool) if ever is None else ever.copy()
            ever[free] = True
            self.ever_free[n] = ever
            while len(self.ever_free) > self.keep:
                self.ever_free.popitem(last=False)
        return ever

    def upper_reference(self, shape: tuple[int, int]) -> tuple[sp.csr_matrix, bytes] | None:
        """The reference pattern of ``shape`` as its upper triangle, and that triangle's key.

        Every diagonal entry is stored; the key is :func:`pattern_key`'s. None before a block
        of that shape was factored.
        """
        ref = self.reference.get(shape)
        if ref is None:
            return None
        got = self._upper.get(shape)
        if got is None:
            U = pinned.upper_pattern(ref)
            got = (U, pattern_key(U))
            self._upper[shape] = got
        return got

    def on_reference_pattern(self, A: sp.csr_matrix) -> sp.csr_matrix:
        """A stored on the union of the patterns seen for its shape (explicit zeros added).

        ``A`` is modified (duplicates summed, indices sorted) and may be returned itself.
        """
        A.sum_duplicates()  # also sorts the indices
        ref = self.reference.get(A.shape)
        if ref is None:
            self.reference[A.shape] = sp.csr_matrix(
                (np.zeros(A.nnz), A.indices.copy(), A.indptr.copy()), shape=A.shape
            )
            self.growths += 1
            while len(self.reference) > self.keep:
                gone, _ = self.reference.popitem(last=False)
                self._upper.pop(gone, None)
            return A
        self.reference.move_to_end(A.shape)
        if np.array_equal(ref.indptr, A.indptr) and np.array_equal(ref.indices, A.indices):
            return A
        U = _on_union(A, ref)
        if U.nnz != ref.nnz:  # the reference grows to the union
            self.reference[A.shape] = sp.csr_matrix(
                (np.zeros(U.nnz), U.indices.copy(), U.indptr.copy()), shape=A.shape
            )
            self._upper.pop(A.shape, None)
            self.growths += 1
        return U


def _on_union(A: sp.csr_matrix, P: sp.csr_matrix) -> sp.csr_matrix:
    """``A``'s values stored on the union of its pattern and ``P``'s (explicit zeros added).

    One sparse sum in C: an imaginary unit on every stored entry of both keeps entries that
    cancel (or an explicit zero of ``A``) from being dropped; the real part is A's value, or 0
    off its pattern.
    """
    R = sp.csr_matrix((np.full(P.nnz, 1j), P.indices, P.indptr), shape=A.shape)
    S = sp.csr_matrix((A.data + 1j, A.indices, A.indptr), shape=A.shape) + R
    return sp.csr_matrix((S.data.real.copy(), S.indices, S.indptr), shape=A.shape)


def pinned_matrix(
    matrix: sp.spmatrix, free: NDArray[np.int64], memory: PatternMemory | None = None
) -> sp.csr_matrix | None:
    """``matrix`` with the rows and columns outside ``free`` zeroed and a unit diagonal there.

    The sparsity pattern (the stored entries) is the whole matrix's, whatever ``free`` is, so
    an analysis of it serves every set of free dofs; the values of the free block are those of
    ``matrix[free][:, free]``, and the pinned dofs decouple (their diagonal is the mean absolute
    diagonal of the free block: positive, so the inertia is that of the free block). None when a
    pinned dof has no stored diagonal entry. With a ``memory``, the pattern is its reference
    pattern for this shape (:meth:`PatternMemory.on_reference_pattern`).
    """
    A = sp.csr_matrix(matrix, dtype=np.float64, copy=True)
    A = A if memory is None else memory.on_reference_pattern(A)
    n = A.shape[0]
    pinned = np.ones(n, dtype=bool)
    pinned[free] = False
    rows = np.repeat(np.arange(n), np.diff(A.indptr))
    cols = A.indices
    on_diag = rows == cols
    diag_pinned = on_diag & pinned[rows]
    if np.count_nonzero(diag_pinned) != np.count_nonzero(pinned):
        return None
    free_diag = np.abs(A.data[on_diag & ~pinned[rows]])
    scale = float(free_diag.mean()) if free_diag.size else 1.0
    A.data[pinned[rows] | pinned[cols]] = 0.0
    A.data[diag_pinned] = scale if scale > 0 else 1.0
    return A


class _FreeBlockFactor(Factor):
    """Solves with ``matrix[free][:, free]`` through a factor of the pinned whole matrix."""

    def __init__(self, inner: Solve, n_all: int, free: NDArray[np.int64]) -> None:
        self.inner = inner
        self.free = free
        self.n_all = n_all

        def solve(b: Array) -> Array:  # no reference to self: freed as soon as dropped
            full = np.zeros((n_all,) + b.shape[1:])
            full[free] = b
            return np.asarray(inner(full))[free]

        # the inertia stays lazy: SuperLU's costs a copy of U (20 ms on the band mesh)
        super().__init__(
            solve,
            free.size,
            (lambda: inner.negative_eigenvalues) if isinstance(inner, Factor) else None,
            single=bool(getattr(inner, "single", False)),
            costs=(lambda: inner.costs) if isinstance(inner, Factor) else None,
        )


def supports_single_precision(solver: str | LinearSolver) -> bool:
    """Whether ``solver`` factors in single precision on request (``single_precision`` says)."""
    return bool(getattr(get_linear_solver(solver), "single_precision", False))


def reuses_patterns(solver: str | LinearSolver) -> bool:
    """Whether ``solver`` keeps an analysis per sparsity pattern (``pattern_reuse`` says)."""
    return bool(getattr(get_linear_solver(solver), "pattern_reuse", False))


def refactor_flop_ratio(solver: str | LinearSolver) -> float:
    """How many times a solve's flop a factorization's is worth to ``solver`` (0: unknown).

    Solvers say so by a ``refactor_flop_ratio`` attribute, measured for their factors:
    the Newton solver renews an aging kept factor when its factorization flops over this
    many solves' flops cost less than the iterations it saves
    (``NewtonOptions.refactor_flop_ratio``); 0 keeps the kept factor's old rule.
    """
    return float(getattr(get_linear_solver(solver), "refactor_flop_ratio", 0.0))


def prefers_mixed_form(solver: str | LinearSolver) -> bool:
    """Whether ``solver`` factors tangents with condensed parts in their mixed form.

    Solvers say so by a ``prefers_mixed_form`` attribute (:class:`ScipySolver` with METIS,
    Pardiso); others (plain factory functions, which may expect a definite matrix) never see
    the indefinite mixed matrix.
    """
    return bool(getattr(get_linear_solver(solver), "prefers_mixed_form", False))


def factorize_free(
    solver: str | LinearSolver,
    matrix: sp.spmatrix,
    free: NDArray[np.int64],
    parts: CondensedParts | None = None,
    single: bool = False,
    memory: PatternMemory | None = None,
) -> Solve:
    """Factor the block ``matrix[free][:, free]`` (a tangent reduced to its free dofs).

    With a ``memory`` (:class:`PatternMemory`, one per simulation), solvers that keep a
    per-pattern analysis (:func:`reuses_patterns`: :class:`ScipySolver`, Pardiso, ``"auto"``)
    factor instead the block of every dof that has been free so far with the dofs not free this
    time pinned (:func:`pinned_matrix`), on the memory's reference pattern: it does not change
    when the needle's constrained set does, so a few analyses serve a whole simulation. Other
    solvers, and every solver without a memory, get the extracted block.

    ``parts`` (optional) are the condensed parts of ``matrix``
    (:class:`~needleplan.fem.condensed.CondensedParts`, ``matrix = local + C^T diag(w) C``):
    a solver that :func:`prefers_mixed_form` then factors the mixed matrix of the free block
    instead, which solves the same system to round-off and reports the same inertia.

    ``single``: factor in single precision where the solver can
    (:func:`supports_single_precision`; else in double): a preconditioner's factor, accurate to
    about 1e-5 relative (the result's ``single`` attribute says which it is).

    The patterns depend on what was factored with the same memory before, so the results
    depend on the memory's history at round-off level only (the solver's ordering).
    """
    s = get_linear_solver(solver)
    free = np.asarray(free, dtype=np.int64)
    single = single and supports_single_precision(s)
    if parts is not None and prefers_mixed_form(s):
        n = parts.local.shape[0]
        g = parts.weights.size
        free_mixed = np.r_[free, n + np.arange(g)]
        inner = _factorize_pinned_upper(
            s, parts.local, parts.C, -1.0 / parts.weights, free_mixed, single, memory
        )
        if inner is None:
            inner = _factorize_block(s, parts.mixed_matrix(), free_mixed, single, memory)
        return _SchurFactor(inner, free.size, g)
    matrix = sp.csr_matrix(matrix)
    fast = _factorize_pinned_upper(s, matrix, None, None, free, single, memory)
    return fast if fast is not None else _factorize_block(s, matrix, free, single, memory)


def _factorize_pinned_upper(
    s: LinearSolver,
    leading: sp.csr_matrix,
    C: sp.csr_matrix | None,
    trailing: Array | None,
    free: NDArray[np.int64],
    single: bool,
    memory: PatternMemory | None,
) -> Solve | None:
    """The pinned block of ``[[leading, C^T], [C, diag(trailing)]]``, factored (C: (g, n)).

    Its upper triangle is built in one compiled pass (:mod:`needleplan.fem.pinned`), for a
    solver that takes :class:`~needleplan.fem.pinned.SymmetricUpper` matrices (Pardiso); the
    same matrix to the bit as :func:`_factorize_block` would hand it. None where that pass
    cannot serve (no memory or no reference pattern yet, no numba, an unsymmetric ``leading``,
    an entry outside the reference): then :func:`_factorize_block` does.
    """
    if memory is None or not takes_symmetric_upper(s) or not reuses_patterns(s):
        return None
    if not pinned.available():
        return None
    n_all = leading.shape[0] + (0 if C is None else C.shape[0])
    keep = np.flatnonzero(memory.free_so_far(n_all, free))
    ref = memory.upper_reference((keep.size, keep.size))
    if ref is None or not pinned.symmetric_by_probe(leading):
        return None
    upper, key = ref
    inner_free = np.searchsorted(keep, free)
    coupling = None if C is None else C.T.tocsr()
    values = pinned.pinned_upper_values(leading, coupling, trailing, keep, inner_free, upper)
    if values is None:
        return None
    memory.reference.move_to_end((keep.size, keep.size))
    U = sp.csr_matrix((values, upper.indices, upper.indptr), shape=upper.shape, copy=False)
    inner = _factor(s, pinned.SymmetricUpper(U, key), single)
    return _FreeBlockFactor(inner, keep.size, inner_free)


def takes_symmetric_upper(solver: str | LinearSolver) -> bool:
    """Whether ``solver`` factors :class:`~needleplan.fem.pinned.SymmetricUpper` matrices.

    A ``symmetric_upper`` attribute says.
    """
    return bool(getattr(get_linear_solver(solver), "symmetric_upper", False))


def _factor(s: LinearSolver, A: sp.spmatrix, single: bool) -> Solve:
    return s.factorize(A, single=True) if single else s.factorize(A)  # type: ignore[call-arg]


def _factorize_block(
    s: LinearSolver,
    M: sp.csr_matrix,
    free: NDArray[np.int64],
    single: bool = False,
    memory: PatternMemory | None = None,
) -> Solve:
    if memory is not None and reuses_patterns(s):
        # Dofs never free so far (the supports) are left out altogether: pinning them would
        # only add fill. The others stay in the pattern, pinned when not free this time.
        n = M.shape[0]
        keep = np.flatnonzero(memory.free_so_far(n, free))
        sub = M[keep][:, keep] if keep.size < n else M
        if memory.expected is not None and sub.shape not in memory.reference:
            sub = memory.seeded(sp.csr_matrix(sub), keep)  # the first block of its shape
        inner_free = np.searchsorted(keep, free)
        A = pinned_matrix(sub, inner_free, memory)
        if A is not None:
            return _FreeBlockFactor(_factor(s, A, single), keep.size, inner_free)
    return _factor(s, M[free][:, free], single)


class _SchurFactor(Factor):
    """Solves ``K x = b`` through a factor of the mixed matrix ``[[L, C^T], [C, -D]]``.

    ``K = L + C^T D^-1 C`` is the Schur complement of the ``g`` extra unknowns, so
    ``x = (M^-1 [b; 0])[:f]``, and ``K`` has ``g`` negative eigenvalues fewer than ``M``
    (``-D`` is negative definite).
    """

    def __init__(self, inner: Solve, f: int, g: int) -> None:
        def solve(b: Array) -> Array:  # no reference to self: freed as soon as dropped
            full = np.zeros((f + g,) + b.shape[1:])
            full[:f] = b
            return np.asarray(inner(full))[:f]

        def inertia() -> int | None:
            neg = getattr(inner, "negative_eigenvalues", None)
            return None if neg is None else int(neg) - g

        super().__init__(
            solve,
            f,
            inertia if isinstance(inner, Factor) else None,
            single=bool(getattr(inner, "single", False)),
            costs=(lambda: inner.costs) if isinstance(inner, Factor) else None,
        )


def _register_builtins() -> None:
    from needleplan.fem import pardiso

    register_linear_solver("scipy", ScipySolver())
    register_linear_solver("auto", AutoSolver())
    # When pardiso is imported first, it is only half-built here (it imported this module);
    # it registers itself once built.
    if hasattr(pardiso, "PardisoSolver"):
        register_linear_solver("pardiso", pardiso.PardisoSolver())


_register_builtins()
