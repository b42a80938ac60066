"""Static equilibrium by Newton-Raphson with load stepping, cut-back and a J > 0 line search.

Solves ``f_int(u) = f_ext`` on the free dofs, with prescribed local displacement components
(see :mod:`needleplan.fem.constraints`). The load parameter t in [0, 1] moves the prescribed
values and the external forces linearly from their values at the start state to the requested
ones; a failed increment is halved (cut-back) and retried from the last converged state.

Convergence of an increment: ``||r_free|| <= rtol * max(||f_int||, ||f_ext||) + atol + r_eps``
and ``||du_next|| <= dtol * ||u|| + 1e-9 L``, with the next increment estimated from the
last one times the residual reduction it achieved (L the body size; the test is skipped for
linear materials and for residuals at round-off level), where
``r_eps`` is the round-off level of the residual (1e3 machine epsilons of the forces a unit strain
produces), so that stress-free states such as rigid motions converge.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan.errors import ConvergenceError, ElementInversionError, SolverError
from needleplan.fem.acceleration import AndersonMixing
from needleplan.fem.assembly import Assembler
from needleplan.fem.bordered import BorderedSolve
from needleplan.fem.compressed import restricted_rows
from needleplan.fem.condensed import (
    condensed_parts,
    force_and_tangent,
    summed_matrix,
    tangent_operator,
)
from needleplan.fem.constraints import NodalConstraints
from needleplan.fem.krylov import RecycledDirections, preconditioned_solve
from needleplan.fem.linsolve import (
    LinearSolver,
    PatternMemory,
    factorize_free,
    prefers_mixed_form,
    refactor_flop_ratio,
)
from needleplan.fem.lowrank import CorrectedSolve, LowRankTerms

Array = NDArray[np.float64]
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NewtonOptions:
    """Settings of the equilibrium solver.

    Attributes
    ----------
    rtol : relative residual tolerance (against the internal/external force norm).
    dtol : relative increment tolerance (against the displacement norm).
    atol : absolute residual floor, N.
    max_iterations : Newton iterations per load increment before a cut-back.
    max_cutbacks : halvings of the load increment before giving up.
    line_search_steps : halvings allowed to keep J > 0 and reduce the residual.
    linear_solver : a :class:`~needleplan.fem.linsolve.LinearSolver` object or a registered name
        (default ``"auto"``: Pardiso when installed, else scipy's SuperLU).
    reuse_factorization : modified Newton: keep the factorized tangent (also across solves with
        the same constrained dofs) while each iteration reduces the residual at least by the
        factor ``reuse_max_ratio``; refactor at the current state otherwise. Exact Newton
        (quadratic convergence) when False.
    krylov_iterations : with ``reuse_factorization``, solve each Newton system with the
        *current* tangent by GMRES preconditioned with the kept factorization, at most this
        many iterations (0: off, plain modified Newton). A kept factorization of a nearby
        tangent makes GMRES converge in a few iterations, and in at most r + 1 when the two
        differ by a rank-r change (new contact springs), so the Newton iterations stay those
        of exact Newton while factorizations become rare. When GMRES does not converge the
        tangent is refactored at the current state and solved directly.
    krylov_refactor_after : refactor for the next solve once a GMRES solve needed more than
        this many iterations (the kept factorization has gone stale). On the band mesh 8
        refactors 21 times instead of 9 and solves 1206 times instead of 1884: 4 % faster with
        SuperLU, 11 % slower with Pardiso on a quiet machine (benchmarks/bench_krylov_refactor.py),
        so 15 stays.
    krylov_forcing_max : the largest relative linear residual GMRES may leave (the forcing term
        of inexact Newton): each solve stops at ``0.3 x`` the Newton tolerance over the residual,
        clipped to [1e-8, krylov_forcing_max], so far from convergence the step is cheap and
        near it accurate; the converged state is the same to the Newton tolerance.
    krylov_min_dofs : GMRES is used only for systems of at least this many free dofs; below,
        factorizations are cheaper than the tangent assemblies GMRES needs (measured: the
        653-node default insertion takes 8.6 s with GMRES against 6.5 s without).
    krylov_recycle : with GMRES, carry this many directions of earlier solves into the next
        (GCRO-DR, :mod:`needleplan.fem.krylov`; 0: restarted GMRES, each solve from nothing).
        The directions a stale preconditioner leaves slow are found once, not in every solve:
        on the 5k phantom with GMRES forced, 1622 -> 910 preconditioner solves and 6 -> 4
        factorizations for 10 directions, the same Newton iterations.
    krylov_single_precision : with GMRES, factor the preconditioner in single precision where
        the linear solver can (:func:`~needleplan.fem.linsolve.supports_single_precision`):
        its solves, most of an insertion's time, cost about half as much, and GMRES (whose
        residuals are in double precision) needs as many iterations, since a kept factor is
        far less accurate as a preconditioner than float32 round-off. The step after a
        refactorization then comes from GMRES too (one or two iterations), not from the factor
        alone; the converged state is the same to the Newton tolerance.
    anderson_depth : with ``reuse_factorization`` and without GMRES, accelerate the modified
        Newton iterations of a kept factorization by Anderson mixing of the last this many
        steps (:mod:`needleplan.fem.acceleration`; 0: off). The kept factor's linear
        convergence becomes that of GMRES on the preconditioned system, without products with
        the tangent; fewer iterations also mean fewer refactorizations (each is triggered by a
        slow iteration). The history restarts at every refactorization.
    modified_single_precision : with ``reuse_factorization`` and without GMRES, factor the
        kept tangent in single precision where the solver can: its factorizations and solves,
        most of an insertion's time, cost about two thirds, and the iterations do not change
        (the residual is evaluated in double precision, and a factor's 1e-5 relative error is
        far smaller than its staleness a few iterations on), nor does the converged state. If
        the first iteration of a fresh single-precision factor converges slowly (its residual
        ratio exceeds ``reuse_max_ratio``), the solve refactors in double precision from then
        on.
    max_low_rank_terms : with ``reuse_factorization``, an assembler that names the rank-one
        terms of a penalty coupling (a ``low_rank_terms`` attribute,
        :class:`~needleplan.fem.lowrank.LowRankTerms`: the embedded needle's springs) has a
        kept factor corrected exactly for the terms that changed since it was factored
        (Woodbury, :class:`~needleplan.fem.lowrank.CorrectedSolve`: one solve per new term),
        as long as at most this many changed (0: off). Springs added or released between
        steps then no longer make the kept factor slow; the material's tangent still ages.
        Modified Newton solves with the corrected factor; GMRES is preconditioned by it (each
        new spring otherwise costs about one GMRES iteration per Newton iteration, and the
        spikes trigger refactorizations: 10 -> 6 on the 5k phantom with GMRES forced).
    max_constraint_changes : with ``reuse_factorization``, a kept factor whose constrained
        set differs from the solve's at a few nodes (the nodal needle picks up a node, a node
        sticks or slips) solves the new reduced system exactly for the tangent it factored,
        by bordering (:class:`~needleplan.fem.bordered.BorderedSolve`: one solve per removed
        or added direction, kept with the factor), as long as at most this many directions
        changed since it was factored (0: off: refactor at every change). Modified Newton
        solves with it; GMRES is preconditioned by it. The factor keeps its tangent for
        that.
    refactor_flop_ratio : with ``reuse_factorization`` and without GMRES, also renew an aging
        kept factor before a solve when a fresh one is cheaper on average (0: off, only the
        ``reuse_max_ratio`` rule; None: the linear solver's ``refactor_flop_ratio`` attribute,
        0 without one). The factor's cost in iterations is its factorization flops over this
        many times the flops of one of its solves (the solver's
        :attr:`~needleplan.fem.linsolve.Factor.costs`; factors without them are kept as
        before): a factorization's flop runs several times faster than a solve's (blocked
        against memory-bound), and an iteration also evaluates the forces. The rule is that
        of least average cost per solve (:func:`renewal_due`). Deterministic: the counts of
        flops and iterations decide, not timings.
    """

    rtol: float = 1e-10
    dtol: float = 1e-6
    atol: float = 1e-14
    max_iterations: int = 25
    max_cutbacks: int = 12
    line_search_steps: int = 12
    linear_solver: str | LinearSolver = "auto"
    reuse_factorization: bool = False
    reuse_max_ratio: float = 0.2
    krylov_iterations: int = 0
    krylov_refactor_after: int = 15
    krylov_min_dofs: int = 0
    krylov_forcing_max: float = 1e-2
    krylov_single_precision: bool = True
    krylov_recycle: int = 0
    anderson_depth: int = 0
    modified_single_precision: bool = False
    max_low_rank_terms: int = 0
    max_constraint_changes: int = 0
    refactor_flop_ratio: float | None = 0.0

    def __post_init__(self) -> None:
        if not (self.rtol > 0 and self.dtol > 0 and self.atol >= 0):
            raise ValueError("tolerances must be positive")
        if self.refactor_flop_ratio is not None and not self.refactor_flop_ratio >= 0:
            raise ValueError("refactor_flop_ratio must be >= 0 (or None: the solver's)")
        if self.max_iterations < 1 or self.max_cutbacks < 0 or self.line_search_steps < 0:
            raise ValueError("iteration limits must be non-negative (max_iterations >= 1)")
        if not 1e-8 <= self.krylov_forcing_max < 1:
            raise ValueError("krylov_forcing_max must be in [1e-8, 1)")
        if min(self.anderson_depth, self.max_low_rank_terms, self.max_constraint_changes) < 0:
            raise ValueError(
                "anderson_depth, max_low_rank_terms and max_constraint_changes must be >= 0"
            )
        if (
            min(self.krylov_iterations, self.krylov_min_dofs, self.krylov_recycle) < 0
            or self.krylov_refactor_after < 1
        ):
            raise ValueError(
                "krylov_iterations, krylov_min_dofs and krylov_recycle must be >= 0, "
                "krylov_refactor_after >= 1"
            )

    @property
    def krylov(self) -> bool:
        """Whether Newton systems are solved by GMRES preconditioned with a kept factorization."""
        return self.reuse_factorization and self.krylov_iterations > 0


@dataclass(frozen=True, eq=False)
class Factorization:
    """A factorized reduced tangent, reusable while the constrained dofs stay the same."""

    key: bytes
    solve: object
    K_fp: sp.csr_matrix
    #: the assembler's named low-rank terms the factored tangent held (None: none named)
    terms: LowRankTerms | None = None
    #: K0^-1 c of the terms corrections have needed so far, by key (shared by them)
    solved_terms: dict[int, Array] = field(default_factory=dict)
    #: the Newton iterations of every solve this factor served, in order
    served: list[int] = field(default_factory=list)
    #: the summed tangent (3n, 3n) it factored and its constraint set, kept for bordering
    #: (:class:`~needleplan.fem.bordered.BorderedSolve`; None: not kept)
    tangent: sp.csr_matrix | None = field(default=None, repr=False)
    constraints: NodalConstraints | None = field(default=None, repr=False)
    #: the bordering columns and their solves, by direction (shared by the borderings)
    bordering: dict[bytes, tuple[Array, Array]] = field(default_factory=dict, repr=False)
    #: the last bordering built, by the key of its constraint set (the next solves mostly
    #: have the same set)
    last_bordered: dict[bytes, BorderedSolve] = field(default_factory=dict, repr=False)
    #: GMRES's directions of earlier solves (carried to the next factor and the next solves)
    recycled: RecycledDirections | None = field(default=None, repr=False)

    @property
    def single(self) -> bool:
        """Factored in single precision: a preconditioner, not a direct solver."""
        return bool(getattr(self.solve, "single", False))

    def cost_in_iterations(self, flop_ratio: float) -> float | None:
        """A fresh factorization's cost in iterations on this factor, or None if unknown.

        ``factorization flops / (flop_ratio x solve flops)`` from the solver's counts
        (:attr:`~needleplan.fem.linsolve.Factor.costs`).
        """
        costs = getattr(self.solve, "costs", None)
        if costs is None or not flop_ratio > 0 or not costs[1] > 0:
            return None
        return float(costs[0]) / (flop_ratio * float(costs[1]))


def renewal_due(served: list[int], cost: float) -> bool:
    """Whether to replace a kept factor by a fresh one before the next solve.

    ``served``: the iterations of the solves the factor served so far (n_1 ... n_k);
    ``cost``: a fresh factorization's cost in iterations (F). A factor serves solves that take
    more iterations as it ages, so the average cost per solve of a factor that serves k solves,
    ``(F + n_1 + ... + n_k) / k``, is least where the next solve would cost more than that
    average (the rule of least average cost of a renewal process). With the next solve
    estimated by the last one: renew when ``k n_k > F + n_1 + ... + n_k``. Never after one
    solve.
    """
    k = len(served)
    return k >= 2 and k * served[-1] > cost + sum(served)


@dataclass
class EquilibriumResult:
    """A converged equilibrium state.

    Attributes
    ----------
    displacement : (n, 3) mm
    reaction : (n, 3) N, the force the constraints exert on the body; zero at free nodes and
        in free local components.
    internal_force : (n, 3) N
    iterations : total Newton iterations (linear solves)
    increments : converged load increments
    cutbacks : load-increment halvings
    residual_history : residual norm (N) at every iteration
    tangent : (3n, 3n) N/mm, the last tangent, as the assembler gave it: with a solver that
        factors the mixed form it may hold the one-ring part only
        (:func:`needleplan.fem.condensed.summed_matrix` gives the whole).
    """

    displacement: Array
    reaction: Array
    internal_force: Array
    iterations: int
    increments: int
    cutbacks: int
    residual_history: list[float] = field(default_factory=list)
    tangent: sp.csr_matrix | None = field(default=None, repr=False)
    factorizations: int = 0
    factorization: Factorization | None = field(default=None, repr=False)
    krylov_iterations: int = 0

    def take_factorization(self) -> Factorization | None:
        """The kept factorization, handed over: the result no longer refers to it."""
        fact, self.factorization = self.factorization, None
        return fact


class _Increment:
    """One load increment: Newton iterations from a converged state to given targets."""

    def __init__(
        self,
        assembler: Assembler,
        constraints: NodalConstraints,
        options: NewtonOptions,
        factorization: Factorization | None = None,
        patterns: PatternMemory | None = None,
    ) -> None:
        self.asm = assembler
        self.patterns = PatternMemory() if patterns is None else patterns
        self.c = constraints
        self.opt = options
        n_dofs = assembler.n_dofs
        self.rotated = constraints.rotated  # some constrained frames are turned
        self._T: sp.csr_matrix | None = None  # their transformation, built when first needed
        self.pd = constraints.prescribed_dofs()
        self.free = constraints.free_dofs(n_dofs)
        self.key = b"".join(
            [self.pd.tobytes(), constraints.nodes.tobytes(), constraints.frames.tobytes()]
        )
        self.fact = (
            factorization if factorization is not None and factorization.key == self.key else None
        )
        # the kept factor extended by bordering to this solve's constrained set (None: as it is)
        self.bordered: BorderedSolve | None = None
        self.factorizations = 0
        self.iterations = 0
        self.krylov_iterations = 0
        self.stale = False  # the kept factorization needed many GMRES iterations last time
        self.krylov = options.krylov and self.free.size >= options.krylov_min_dofs
        # modified Newton: the kept factor solves directly (no GMRES), on forces only
        self.modified = options.reuse_factorization and not self.krylov
        # single precision for the kept factor of modified Newton (see NewtonOptions)
        self.modified_single = options.modified_single_precision and self.modified
        self.fresh_single = False  # the last step came from a fresh single-precision factor
        if self.fact is None and factorization is not None and (self.modified or self.krylov):
            self.fact, self.bordered = self._bordered(factorization)
        if self.fact is not None and not self.krylov and self.fact.single:
            if not self.modified_single:  # a preconditioner cannot serve as a direct solver
                self.fact = self.bordered = None
        # GMRES's directions of earlier solves, carried with the kept factor from solve to solve
        self.recycled: RecycledDirections | None = None
        if self.krylov and options.krylov_recycle > 0:
            carried = None if factorization is None else factorization.recycled
            if carried is None or carried.capacity != options.krylov_recycle:
                carried = RecycledDirections(options.krylov_recycle)
            self.recycled = carried
            if self.fact is not None and self.fact.recycled is not carried:
                self.fact = replace(self.fact, recycled=carried)
        flop_ratio = options.refactor_flop_ratio
        if flop_ratio is None:
            flop_ratio = refactor_flop_ratio(options.linear_solver)
        if self.fact is not None and self.modified and flop_ratio > 0:
            cost = self.fact.cost_in_iterations(flop_ratio)
            if cost is not None and renewal_due(self.fact.served, cost):
                # aged past its worth: the first iteration refactors
                self.fact = self.bordered = None
        self.fact_iterations = 0  # iterations on the kept factor in this solve
        # the linear solver factors condensed tangents in their mixed form: ask the assembler
        # for tangents with the coupling unsummed (needleplan.fem.condensed)
        self.mixed = prefers_mixed_form(options.linear_solver)
        self.unsummed = self.mixed and bool(getattr(assembler, "condensed_tangent", False))
        self.history: list[float] = []
        # the kept factor corrected for the coupling terms changed since (None: as it is)
        self.correction: tuple[CorrectedSolve, sp.csc_matrix, Array] | None = None
        if self.fact is not None and (self.modified or self.krylov) and options.max_low_rank_terms:
            # modified Newton solves with the corrected factor; GMRES is preconditioned by it
            self.correction = self._low_rank_correction()
        # Residuals below this are round-off (forces of strain ~1e-13 in double precision).
        self.roundoff = 1e3 * np.finfo(float).eps * assembler.force_scale
        self.size = float(np.ptp(assembler.reference_nodes, axis=0).max())
        # Anderson mixing of the kept factorization's steps (None: not accelerated)
        self.mixing = (
            AndersonMixing(options.anderson_depth)
            if options.anderson_depth and self.modified
            else None
        )

    def _bordered(
        self, fact: Factorization
    ) -> tuple[Factorization | None, BorderedSolve | None]:
        """The kept factor and its bordering to this solve's constrained set, if it applies.

        Only for a factor that kept its tangent and constraints, whose low-rank terms are still
        the assembler's, with at most ``max_constraint_changes`` directions changed.
        """
        limit = self.opt.max_constraint_changes
        if not limit or fact.tangent is None or fact.constraints is None or fact.solve is None:
            return None, None
        now = getattr(self.asm, "low_rank_terms", None)
        if now is not None and (fact.terms is None or now.minus(fact.terms).rank):
            return None, None  # the springs changed too: not both corrections at once
        if self.key in fact.last_bordered:
            return fact, fact.last_bordered[self.key]
        bordered = BorderedSolve(
            fact.solve,  # type: ignore[arg-type]
            fact.tangent,
            fact.constraints,
            self.c,
            limit,
            fact.bordering,
        )
        if not bordered.ok:
            return None, None
        fact.last_bordered.clear()
        fact.last_bordered[self.key] = bordered
        return fact, bordered

    def _low_rank_correction(self) -> tuple[CorrectedSolve, sp.csc_matrix, Array] | None:
        """The kept factor's Woodbury correction for the assembler's changed low-rank terms.

        Returns the corrected solve on the free dofs and the changed terms' columns on the
        prescribed dofs (p, r) and weights (r,) (for the prescribed-column block), or None
        when nothing changed, too much did, or the correction is ill-conditioned.
        """
        assert self.fact is not None
        now = getattr(self.asm, "low_rank_terms", None)
        then = self.fact.terms
        if now is None or then is None or self.fact.solve is None:
            return None
        diff = now.minus(then)
        if diff.rank == 0 or diff.rank > self.opt.max_low_rank_terms:
            return None
        U = diff.columns if not self.rotated else (self.transformation().T @ diff.columns)
        # (3n, r) sparse: each column is nonzero on a few dozen dofs only
        free_pos, pd_pos = self._positions()
        corrected = CorrectedSolve(
            self.fact.solve,  # type: ignore[arg-type]
            restricted_rows(U, free_pos, self.free.size),
            diff.weights,
            diff.keys,
            self.fact.solved_terms,
        )
        if not corrected.ok:
            return None
        return corrected, restricted_rows(U, pd_pos, self.pd.size), diff.weights

    def _positions(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Each dof's index among the free dofs and among the prescribed ones (-1: not one)."""
        n = self.asm.n_dofs
        free_pos = np.full(n, -1, dtype=np.int64)
        free_pos[self.free] = np.arange(self.free.size)
        pd_pos = np.full(n, -1, dtype=np.int64)
        pd_pos[self.pd] = np.arange(self.pd.size)
        return free_pos, pd_pos

    def _solve_kept(self, rhs: Array) -> Array:
        """The kept factor's solve on the free dofs, corrected for changed terms if any."""
        assert self.fact is not None
        if self.correction is not None:
            return self.correction[0](rhs)
        if self.bordered is not None:
            return self.bordered(rhs)
        return self.fact.solve(rhs)  # type: ignore[operator, no-any-return]

    def _prescribed_columns(self, gap: Array) -> Array:
        """``K_fp @ gap``: the free rows' response to the prescribed increments (corrected)."""
        assert self.fact is not None
        if self.bordered is not None:
            return self.bordered.prescribed_columns(gap)
        out = self.fact.K_fp @ gap
        if self.correction is not None:
            corrected, U_p, weights = self.correction
            out = out + corrected.columns @ (weights * (U_p.T @ gap))
        return out

    def tangent(self, u: Array) -> tuple[Array, sp.csr_matrix]:
        """Internal force and tangent at u (the coupling unsummed when the solver allows)."""
        return force_and_tangent(self.asm, u, summed=not self.unsummed)

    def evaluate(self, u: Array) -> tuple[Array, sp.csr_matrix | None]:
        """Internal force and (unless only forces are needed) tangent at u."""
        if self.modified:
            return self.asm.internal_force(u), None
        return self.tangent(u)

    def refactor(self, u: Array, K: sp.csr_matrix | None, single: bool = False) -> sp.csr_matrix:
        """Factorize the reduced tangent at u; returns the tangent used (summed or not).

        ``single``: in single precision, where the solver can (a preconditioner).
        """
        if K is None:
            _, K = self.tangent(u)
        parts = condensed_parts(K) if self.mixed else None
        if parts is None:
            K = summed_matrix(K)
            K_loc = self.c.local_matrix(K) if self.rotated else K
            K_fp = K_loc[self.free][:, self.pd]
        else:  # the mixed factor needs only the parts; the prescribed columns come from them
            if self.rotated:
                parts = parts.transformed(self.transformation())
            K_loc = parts.local
            K_fp = parts.block(self.free, self.pd)
        self.fact = None  # free the old factorization before computing the next
        self.correction = self.bordered = None
        if self.mixing is not None:
            self.mixing.reset()  # the fixed-point map changes with the factor
        solve = None
        if self.free.size:
            solve = factorize_free(
                self.opt.linear_solver, K_loc, self.free, parts, single, self.patterns
            )
        keep = (
            self.opt.max_constraint_changes > 0 and (self.modified or self.krylov) and parts is None
        )
        self.fact = Factorization(
            self.key,
            solve,
            K_fp,
            getattr(self.asm, "low_rank_terms", None),
            tangent=K if keep else None,
            constraints=self.c if keep else None,
            recycled=self.recycled,
        )
        self.factorizations += 1
        self.fact_iterations = 0
        return K

    def _global_free(self, x_f: Array) -> Array:
        """The vector (3n,) in the global frame of free local components ``x_f`` (zero else)."""
        full = np.zeros(self.asm.n_dofs)
        full[self.free] = x_f
        return self.glob(full)

    def transformation(self) -> sp.csr_matrix:
        """T (3n, 3n), u_global = T u_local (built once per increment, when first needed)."""
        if self._T is None:
            self._T = self.c.transformation(self.asm.n_nodes)
            assert self._T is not None
        return self._T

    def local(self, vec: Array) -> Array:
        return self.c.to_local(vec) if self.rotated else vec

    def glob(self, vec: Array) -> Array:
        return self.c.to_global(vec) if self.rotated else vec

    def run(
        self,
        u: Array,
        v_target: Array,
        f_ext: Array,
        cache: tuple[Array, sp.csr_matrix] | None,
    ) -> tuple[Array, tuple[Array, sp.csr_matrix]]:
        opt = self.opt
        nonlinear = self.asm.material.nonlinear
        u = u.copy()
        self.fact_iterations = 0
        if self.mixing is not None:
            # New targets and loads shift the map by a constant, so its differences would
            # still hold; but they sampled the tangent at other states, and carried across
            # solves they mislead as often as they help: each solve mixes its own steps.
            self.mixing.reset()
        if cache is None:
            cache = self.evaluate(u)
        dnorm = np.inf
        r_last = np.inf  # residual before the last increment
        r0 = None
        f_ext_norm = float(np.linalg.norm(f_ext))
        reached = 1e-12 * (1.0 + float(np.abs(v_target).max(initial=0.0)))
        r_f: Array | None = None  # the free residual at u, when the line search has it
        for it in range(opt.max_iterations + 1):
            f_int, K = cache
            if r_f is None:
                r_f = self.local(f_int - f_ext)[self.free]
            rnorm = float(np.linalg.norm(r_f))
            self.history.append(rnorm)
            ref = max(float(np.linalg.norm(f_int)), f_ext_norm)
            tol = opt.rtol * ref + opt.atol + self.roundoff
            u_loc = self.local(u)
            gap = v_target - u_loc[self.pd]
            closed = float(np.abs(gap).max(initial=0.0)) <= reached
            if it > 0 and closed and rnorm <= tol:
                # size of the next increment, estimated from the last one and the residual ratio
                # (quadratic convergence makes it negligible once the residual has collapsed)
                d_next = (
                    dnorm * min(1.0, rnorm / r_last)
                    if np.isfinite(r_last) and r_last > 0
                    else dnorm
                )
                small_step = d_next <= opt.dtol * float(np.linalg.norm(u)) + 1e-9 * self.size
                if not nonlinear or small_step or rnorm <= 10 * self.roundoff:
                    if self.fact is not None:
                        self.fact.served.append(self.fact_iterations)
                    return u, cache
            if not np.isfinite(rnorm) or (r0 is not None and rnorm > 1e10 * max(r0, ref)):
                raise ConvergenceError(
                    f"Newton diverged: residual {rnorm:.3e} N at iteration {it}",
                    reason="diverged",
                )
            if it == opt.max_iterations:
                raise ConvergenceError(
                    f"Newton did not converge in {opt.max_iterations} iterations "
                    f"(residual {rnorm:.3e} N, tolerance {tol:.3e} N)",
                    reason="iteration_limit",
                )
            if closed and r0 is None:
                r0 = rnorm
            ratio = rnorm / r_last if np.isfinite(r_last) and r_last > 0 else 0.0
            if self.fresh_single and ratio > opt.reuse_max_ratio:
                self.modified_single = False  # slow on a fresh factor: double from now on
            self.fresh_single = False
            d_loc = None
            if self.krylov and self.fact is not None and not self.stale and K is not None:
                d_loc = self._krylov_step(K, r_f, gap, tol / max(rnorm, 1e-300))
            if d_loc is None:
                if (
                    self.fact is None
                    or not opt.reuse_factorization
                    or ratio > opt.reuse_max_ratio
                    or self.krylov
                ):
                    single = (self.krylov and opt.krylov_single_precision) or self.modified_single
                    cache = (f_int, self.refactor(u, K, single))
                    self.stale = False
                    assert self.fact is not None
                    self.fresh_single = self.fact.single and not self.krylov
                    if self.fact.single and self.krylov:
                        # a single-precision factor is a preconditioner: the step from GMRES
                        K = cache[1]
                        d_loc = self._krylov_step(K, r_f, gap, tol / max(rnorm, 1e-300))
                        if d_loc is None:  # not even with a fresh factor: refactor in double
                            cache = (f_int, self.refactor(u, K))
            if d_loc is None:
                assert self.fact is not None
                rhs = -r_f
                if self.pd.size and np.any(gap):  # (none: the prescribed values are reached)
                    rhs = rhs - self._prescribed_columns(gap)
                d_loc = np.zeros(self.asm.n_dofs)
                if self.free.size:
                    d_f = self._solve_kept(rhs)
                    if self.mixing is not None:
                        if closed:  # the map x -> x - K0^-1 r(x) on the free dofs
                            d_f = self.mixing.step(u_loc[self.free], d_f)
                        else:  # prescribed values still move: not that map
                            self.mixing.reset()
                    d_loc[self.free] = d_f
            d_loc[self.pd] = gap
            d = self.glob(d_loc)
            self.iterations += 1
            self.fact_iterations += 1
            if not float(np.abs(d).max(initial=0.0)) <= 1e3 * self.size:
                raise ConvergenceError(
                    f"Newton diverged: an increment of {np.abs(d).max():.3e} mm is far larger "
                    f"than the body ({self.size:.3e} mm); the tangent is (nearly) singular: "
                    "is rigid-body motion prevented by the supports?",
                    reason="diverged",
                )
            u, cache, alpha, r_f = self._line_search(u, d, f_ext, rnorm if closed else None)
            dnorm = alpha * float(np.linalg.norm(d))
            r_last = rnorm if closed else np.inf
        raise AssertionError("unreachable")  # pragma: no cover

    def _krylov_step(
        self, K: sp.csr_matrix, r_f: Array, gap: Array, relative_tol: float
    ) -> Array | None:
        """The Newton step (local dofs) for the current tangent ``K`` by preconditioned GMRES.

        The linear residual is brought below ``0.3 relative_tol`` (capped to [1e-8,
        ``krylov_forcing_max``]) of the right-hand side, so that the step ends inside the Newton
        tolerance wherever the tangent is accurate; None when GMRES does not converge in
        ``krylov_iterations``. With ``krylov_recycle`` the solve is GCRO-DR, which starts from
        the directions of earlier solves (:func:`~needleplan.fem.krylov.preconditioned_solve`).
        """
        assert self.fact is not None
        n_f = self.free.size
        if n_f == 0:
            return np.zeros(self.asm.n_dofs)
        K_times = tangent_operator(K)

        def apply(x_f: Array) -> Array:
            return self.local(K_times(self._global_free(x_f)))[self.free]

        rhs = -r_f
        if self.pd.size:
            g = np.zeros(self.asm.n_dofs)
            g[self.pd] = gap
            rhs = rhs - self.local(K_times(self.glob(g)))[self.free]
        if not float(np.linalg.norm(rhs)) > 0.0:
            return np.zeros(self.asm.n_dofs)
        # the kept factor, corrected for the springs changed since it was factored
        solve = self.fact.solve if self.correction is None else self.correction[0]
        if self.bordered is not None:  # the kept factor bordered to this constrained set
            solve = self.bordered
        eta = float(np.clip(0.3 * relative_tol, 1e-8, self.opt.krylov_forcing_max))
        out = preconditioned_solve(
            apply,
            solve,  # type: ignore[arg-type]
            rhs,
            rtol=eta,
            iterations=self.opt.krylov_iterations,
            recycled=self.recycled,
            restrict=lambda d: self.local(d)[self.free],
            extend=self._global_free,
        )
        x = out.x
        self.krylov_iterations += out.iterations
        if not np.all(np.isfinite(x)):
            return None
        true = float(np.linalg.norm(rhs - apply(x)))
        if not true <= 10.0 * eta * float(np.linalg.norm(rhs)):
            return None
        if out.iterations > self.opt.krylov_refactor_after:
            self.stale = True
        d_loc = np.zeros(self.asm.n_dofs)
        d_loc[self.free] = x
        return d_loc

    def _line_search(
        self, u: Array, d: Array, f_ext: Array, rnorm: float | None
    ) -> tuple[Array, tuple[Array, sp.csr_matrix], float, Array | None]:
        """Backtrack until every J > 0 and (when far from the solution) the residual falls.

        Returns the new state, its force (and tangent), the step length, and the free residual
        there when it was computed (None: not).
        """
        alpha = 1.0
        best: tuple[float, Array, tuple[Array, sp.csr_matrix], float, Array] | None = None
        for _ in range(self.opt.line_search_steps + 1):
            u_try = u + alpha * d
            try:
                cache = self.evaluate(u_try)
            except ElementInversionError:
                alpha *= 0.5
                continue
            if rnorm is None or rnorm <= 1e3 * (self.opt.atol + self.roundoff):
                return u_try, cache, alpha, None
            r_f = self.local(cache[0] - f_ext)[self.free]
            r_try = float(np.linalg.norm(r_f))
            if r_try <= (1 - 1e-4 * alpha) * rnorm:
                return u_try, cache, alpha, r_f
            if best is None or r_try < best[0]:
                best = (r_try, u_try, cache, alpha, r_f)
            if best is not None and alpha < 0.1:
                break
            alpha *= 0.5
        if best is not None:
            return best[1], best[2], best[3], best[4]
        raise ElementInversionError(
            "every step length along the Newton direction inverts an element (J <= 0)",
            reason="inverted",
        )


def solve_equilibrium(
    assembler: Assembler,
    constraints: NodalConstraints,
    forces: Array | None = None,
    *,
    u_start: Array | None = None,
    f_start: Array | None = None,
    options: NewtonOptions | None = None,
    initial_increment: float = 1.0,
    start_state: tuple[Array, sp.csr_matrix | None] | None = None,
    factorization: Factorization | None = None,
    patterns: PatternMemory | None = None,
    u_guess: Array | None = None,
) -> EquilibriumResult:
    """Equilibrium under prescribed components and dead loads, stepping the load as needed.

    Parameters
    ----------
    assembler : Assembler
    constraints : NodalConstraints
        Prescribed local components; their values are reached at the end of the solve.
    forces : (n, 3) N, optional
        External nodal forces (dead loads) at the end of the solve.
    u_start : (n, 3) mm, optional
        Converged start state (default: undeformed).
    f_start : (n, 3) N, optional
        External forces at the start state (default: zero).
    options : NewtonOptions, optional
    initial_increment : float
        First load increment as a fraction of the whole step.
    start_state : (internal force (3n,), tangent or None), optional
        Already assembled at ``u_start`` (saves one assembly when solves follow each other).
    factorization : Factorization, optional
        From a previous result; reused (modified Newton) if the constrained dofs are the same.
        Pass it without keeping another reference (see
        :meth:`EquilibriumResult.take_factorization`), so that it is freed before a
        refactorization computes the next.
    patterns : PatternMemory, optional
        The sparsity patterns factored so far in this simulation
        (:func:`~needleplan.fem.linsolve.factorize_free`): pass the same memory to the solves
        of one simulation, so that their factorizations share a few analyses. Default: a new
        memory for this solve.
    u_guess : (n, 3) mm, optional
        A guess of the end state (a predictor, e.g. the last step's motion repeated): Newton
        starts the whole step from it. The load path still starts at ``u_start``: if the
        guess does not converge (or inverts an element), the step starts again from
        ``u_start`` as without a guess (and only then uses ``start_state``).

    Raises
    ------
    ConvergenceError, ElementInversionError
        When even the smallest allowed increment fails; ``last_converged`` holds the
        displacement (n, 3) of the last converged state and ``load_fraction`` how far it got.
    """
    opt = options or NewtonOptions()
    n = assembler.n_nodes
    u = np.zeros(3 * n) if u_start is None else np.array(u_start, dtype=np.float64).reshape(-1)
    f_end = np.zeros(3 * n) if forces is None else np.asarray(forces, dtype=np.float64).reshape(-1)
    f0 = np.zeros(3 * n) if f_start is None else np.asarray(f_start, dtype=np.float64).reshape(-1)
    if u.size != 3 * n or f_end.size != 3 * n or f0.size != 3 * n:
        raise ValueError(f"displacements and forces must have shape ({n}, 3)")
    if not (np.all(np.isfinite(f_end)) and np.all(np.isfinite(u))):
        raise ValueError("forces and start displacements must be finite")
    if constraints.nodes.size and (constraints.nodes.min() < 0 or constraints.nodes.max() >= n):
        raise ValueError(f"constrained node indices must lie in 0..{n - 1}")
    inc = _Increment(assembler, constraints, opt, factorization, patterns)
    # the increment owns the kept factorization now: without this reference it is freed as
    # soon as the increment refactors, before the next factor is computed (two factors of a
    # large mesh need not fit at once)
    del factorization
    v_end = constraints.prescribed_values()
    v0 = inc.local(u)[inc.pd]
    t, dt = 0.0, min(max(initial_increment, 1e-6), 1.0)
    cutbacks = increments = 0
    cache = start_state
    if u_guess is not None and dt >= 1.0:
        guess = np.array(u_guess, dtype=np.float64).reshape(-1)
        if guess.size != 3 * n or not np.all(np.isfinite(guess)):
            raise ValueError(f"u_guess must be finite, of shape ({n}, 3)")
        try:
            u, cache = inc.run(guess, v_end, f_end, None)
            t = 1.0
            increments = 1
        except SolverError as exc:
            log.debug("the guess did not converge (%s): from the start state", exc)
            inc.fact = None  # it may have been factorized at a diverging iterate
    while t < 1.0:
        t_new = min(1.0, t + dt)
        if 1.0 - t_new < 1e-12:
            t_new = 1.0
        try:
            u, cache = inc.run(u, v0 + t_new * (v_end - v0), f0 + t_new * (f_end - f0), cache)
        except SolverError as exc:
            cutbacks += 1
            if cutbacks > opt.max_cutbacks:
                kind = ElementInversionError if exc.reason == "inverted" else ConvergenceError
                raise kind(
                    f"equilibrium failed at load fraction {t:.4f} after {cutbacks - 1} "
                    f"cut-backs: {exc}",
                    reason=exc.reason,
                    last_converged=u.reshape(-1, 3).copy(),
                    load_fraction=t,
                ) from exc
            log.debug("cut-back at t=%.4f: %s", t, exc)
            dt *= 0.5
            cache = None
            inc.fact = None  # it may have been factorized at a diverging iterate
            continue
        t = t_new
        increments += 1
        dt = min(2 * dt, 1.0)
    f_int, K = cache if cache is not None else inc.evaluate(u)
    r_loc = inc.local(f_int - f_end)
    react_loc = np.zeros_like(r_loc)
    react_loc[inc.pd] = r_loc[inc.pd]
    return EquilibriumResult(
        displacement=u.reshape(-1, 3),
        reaction=inc.glob(react_loc).reshape(-1, 3),
        internal_force=f_int.reshape(-1, 3),
        iterations=inc.iterations,
        increments=increments,
        cutbacks=cutbacks,
        residual_history=inc.history,
        tangent=K,
        factorizations=inc.factorizations,
        factorization=inc.fact,
        krylov_iterations=inc.krylov_iterations,
    )
