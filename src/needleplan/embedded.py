"""The embedded needle: stick-slip contact that does not depend on where mesh nodes lie.

The paper couples the needle to mesh nodes (one node relocated onto the tip, shaft nodes stuck or
slipping); on a coarse mesh only a handful of nodes ever touch the needle and every answer
changes with the mesh. Here the needle touches the tissue through **contact stations**, material
points of the cut placed every ``station_spacing_mm`` along the needle as the tip passes them:

* a station is the mollified position (:mod:`needleplan.fem.mollifier`) of the tissue around
  the point where the tip cut through, fixed in the reference configuration for the rest of the
  insertion (the mesh is never modified, so targets and stations never drift). Its axial
  component is the mean over a ball of ``contact_radius_mm`` (the zone the needle drags: the
  axial holding, the friction and the cutting force act there), its normal components the mean
  over a ball of ``normal_contact_radius_mm`` (by default the needle's own radius): the needle
  holds the tissue it cut through on its line. With one ball for both, the ball's mean stays on
  the needle while its core, the cut itself, drifts off it once the mesh resolves the ball
  (4 mm at 2.5 mm cells, docs/convergence.md);
* a ``STUCK`` station moves with the needle: a penalty spring (``contact_stiffness_N_per_mm2``
  times the spacing) holds its three components at its anchor on the needle, until the axial
  force exceeds the static threshold times the station's share of the embedded length;
* a ``SLIP`` station stays on the needle line (the two normal components held) and feels the
  kinetic friction times its share, along the needle's motion relative to it; it re-sticks when
  that motion stops or reverses;
* the shares tile the embedded length exactly (from the tissue's entry point to the tip), so the
  total friction with every station slipping is the kinetic friction per mm times the embedded
  length, whatever the mesh;
* before puncture the tip indents the surface (the entry station is held at the tip) until the
  axial force exceeds the puncture force; from then on the cutting force acts at the tip at every
  step, on the mollified tissue there.

The state machine is :func:`needleplan.needle.friction.next_states`, the same as for nodes.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from needleplan._lazy import numba_kernel
from needleplan.fem.augmented import AugmentedAssembler
from needleplan.fem.compressed import csc_from_arrays, index_dtype, transposed
from needleplan.fem.lowrank import LowRankTerms, select_columns
from needleplan.fem.memo import LastEvaluation
from needleplan.fem.mollifier import (
    ball_support_pattern,
    mollified_weights,
    mollified_weights_for_radii,
    stacked_rows,
)
from needleplan.fem.newton import solve_equilibrium
from needleplan.insertion import (
    InsertionError,
    InsertionSettings,
    RunState,
    StepRecord,
    StepState,
    Tissue,
)
from needleplan.mesh.locate import shared_locator
from needleplan.needle.friction import NodeState, StickSlipLaw, next_states
from needleplan.needle.pose import NeedlePose

Array = NDArray[np.float64]
log = logging.getLogger(__name__)


def contact_lengths(axial: Array, tip: float) -> Array:
    """Shares (k,) mm of the embedded length of stations at axial positions ``axial`` (k,) mm.

    The stations split the needle between them at the midpoints; the first (the entry, the
    smallest axial position) owns from itself, the last up to the tip; a station pushed ahead of
    the tip owns nothing. The shares sum to ``tip - min(axial)``, the embedded length, exactly.
    """
    a = np.asarray(axial, dtype=np.float64)
    if a.size == 0:
        return np.zeros(0)
    order = np.argsort(a, kind="stable")
    s = a[order]
    mids = 0.5 * (s[1:] + s[:-1])
    lo = np.minimum(np.concatenate([[s[0]], mids]), tip)
    hi = np.minimum(np.concatenate([mids, [max(tip, s[-1])]]), tip)
    out = np.empty_like(s)
    out[order] = hi - lo
    return out


def _canonical(weights: sp.spmatrix) -> sp.csr_matrix:
    """``weights`` as CSR with each row's columns ascending and unique."""
    w = weights if weights.format == "csr" else sp.csr_matrix(weights)
    if not w.has_canonical_format:
        w = w.copy()
        w.sum_duplicates()
    return w


class EmbeddedInsertion(RunState):
    """Mutable state of one embedded-needle insertion (internal to :mod:`needleplan.insertion`)."""

    def __init__(
        self,
        tissue: Tissue,
        pose: NeedlePose,
        law: StickSlipLaw,
        targets: ArrayLike,
        settings: InsertionSettings,
    ) -> None:
        super().__init__(tissue, pose, law, targets, settings)
        # the passes of a step start where the last one converged: reuse that assembly
        self.asm = LastEvaluation(self.asm)
        self.u_prev = np.zeros((self.n, 3))  # displacement one step earlier (predictor)
        self.Q = np.eye(3) - np.outer(self.v, self.v)
        # an orthonormal basis (3, 2) of the needle's normal plane: Q = sum of its outer products
        self.normal_basis = np.linalg.svd(self.v[None, :])[2][1:].T
        self.radius = settings.contact_radius_mm
        r_n = settings.normal_contact_radius_mm
        self.normal_radius = self.radius if r_n is None else r_n
        self.P_axial = np.outer(self.v, self.v)
        self.spacing = settings.station_spacing_mm
        self.k_station = settings.contact_stiffness_N_per_mm2 * self.spacing
        # the mesh's own locator (shared by every simulation on it: X is never moved here)
        self.reference_locator = shared_locator(tissue.mesh)
        # stations
        self.W = sp.csr_matrix((0, self.n))  # axial weights (ball of the contact radius)
        self.Wn = self.W  # normal weights (ball of the normal radius; W itself if the same)
        self.centres = np.zeros((0, 3))  # reference centres of the stations, mm
        self.state = np.zeros(0, dtype=np.int64)
        self.anchor = np.zeros(0)  # needle coordinate of STUCK/TIP stations, mm
        self.direction = np.zeros(0)  # +1 / -1: the needle's slip relative to a SLIP station
        self.born = 0  # number of shaft stations born (birth positions j * spacing, j >= 1)
        self.last_element: int | None = None  # reference element of the last point mapped
        # The springs' vectors, fixed at each station's birth: column 3 j is w_j (x) v (axial,
        # contact ball), columns 3 j + 1, 3 j + 2 are wn_j (x) q (normal ball, q the normal
        # basis); and their reference values (k, 3): v . W_j X, q . Wn_j X.
        self.spring_columns = sp.csc_matrix((3 * self.n, 0))
        self.spring_reference = np.zeros((0, 3))
        self.cut_weights: sp.csr_matrix | None = None
        seed = self.path_coupling()
        if seed is not None:
            self.patterns.seed(seed)

    def path_coupling(self) -> sp.csr_matrix | None:
        """Pattern (3n, 3n) of the springs of stations on the straight reference path.

        Stations are born where the tip cuts through, mapped back to the reference
        configuration: near the straight path from the insertion point to the final depth (the
        tissue the needle reaches moves little across it). Seeding the run's patterns with
        their couplings (:meth:`~needleplan.fem.linsolve.PatternMemory.seed`) spares most of
        the analyses a growing coupling costs. None when the path leaves the tissue (the
        insertion refuses it when it enters).
        """
        s = np.arange(0.0, self.pose.depth_mm + 0.25 * self.spacing, 0.5 * self.spacing)
        centres = self.p + s[:, None] * self.v
        # the larger ball's support holds the smaller's (almost always: what it misses, the
        # patterns still grow into)
        radius = max(self.radius, self.normal_radius)
        B = ball_support_pattern(self.reference_locator, centres, radius, self.n)
        if np.any(np.diff(B.indptr) == 0):
            return None
        nodes = (B.T @ B).tocsr()
        return sp.kron(nodes, np.ones((3, 3)), format="csr")

    # ------------------------------------------------------------------ helpers
    def mean_positions(self, u: Array) -> Array:
        """Mollified current positions (k, 3) mm of the stations.

        The axial component is the mean over the contact radius, the normal components the
        mean over the normal radius.
        """
        x = self.X + u
        return (self.W @ x) @ self.P_axial + (self.Wn @ x) @ self.Q

    def axial(self, x: Array) -> Array:
        """Needle coordinates (k,) mm of points x (k, 3)."""
        return (x - self.p) @ self.v

    def _reference_points(
        self, points: Array, skip_outside: bool = False, u: Array | None = None
    ) -> tuple[Array, Array, NDArray[np.int64]]:
        """Map positions (p, 3) in the configuration ``u`` (default: current) to the reference.

        Returns the reference points of those inside the deformed tissue, the inside mask and
        their elements. The look-ups start at the element of the last point mapped (the needle
        moves on along its line: the next points are a few elements away).
        A point outside by less than the contact radius counts as inside, at the nearest point
        of its closest element: the dimple the needle pulls into the surface around the entry
        is deeper on the needle line than the stations' mean (which the needle holds), so on a
        fine mesh the tip can lie just outside the resolved surface while it is physically in
        the cut. Farther out, an InsertionError is raised unless ``skip_outside``.
        """
        u = self.u if u is None else u
        x = self.X + u
        seeds = None if self.last_element is None else np.full(len(points), self.last_element)
        elem, bary, inside = self.reference_locator.locate_displaced(
            u, points, tol=1e-9, seeds=seeds
        )
        if not inside.all():
            out = np.flatnonzero(~inside)
            clamped = np.clip(bary[out], 0.0, None)
            clamped /= clamped.sum(axis=1, keepdims=True)
            near = np.einsum("pa,pai->pi", clamped, x[self.tets[elem[out]]])
            close = np.linalg.norm(near - points[out], axis=1) <= self.radius
            bary[out[close]] = clamped[close]
            inside[out[close]] = True
        if not inside.all() and not skip_outside:
            k = int(np.flatnonzero(~inside)[0])
            depth = float(self.axial(points[k]))
            raise InsertionError(
                f"the needle tip leaves the tissue at depth {depth:.2f} mm (point "
                f"{np.round(points[k], 3).tolist()} mm is outside the deformed tissue)"
            )
        ref = np.einsum("pa,pai->pi", bary[inside], self.X[self.tets[elem[inside]]])
        if inside.any():
            self.last_element = int(elem[inside][-1])
        return ref, inside, elem[inside]

    def _add_stations(
        self,
        reference_points: Array,
        state: int,
        anchors: Array,
        elements: NDArray[np.int64] | None = None,
    ) -> None:
        """Stations at reference points (k, 3) mm (in ``elements`` (k,), if known)."""
        loc = self.reference_locator
        if self.normal_radius == self.radius:
            W_new = mollified_weights(loc, reference_points, self.radius, self.n, elements)
            Wn_new = W_new
            self.W = stacked_rows(self.W, W_new)
            self.Wn = self.W  # one ball: the same weights
        else:
            W_new, Wn_new = mollified_weights_for_radii(
                loc, reference_points, (self.radius, self.normal_radius), self.n, elements
            )
            self.W = stacked_rows(self.W, W_new)
            self.Wn = stacked_rows(self.Wn, Wn_new)
        self._add_spring_columns(W_new, Wn_new)
        self.centres = np.concatenate([self.centres, reference_points])
        self.state = np.concatenate([self.state, np.full(len(anchors), state, dtype=np.int64)])
        self.anchor = np.concatenate([self.anchor, anchors])
        self.direction = np.concatenate([self.direction, np.ones(len(anchors))])

    def _add_spring_columns(self, W_new: sp.csr_matrix, Wn_new: sp.csr_matrix) -> None:
        """Append the spring columns and reference values of stations with weights (k, n).

        Column ``3 j + q`` holds ``w_j (x) e_q`` (the axial vector for q = 0, the normal basis
        for 1, 2) with its rows in ascending order; the columns are appended to the CSC arrays
        directly (no COO conversion, no ``hstack``). Built with ``mollifier.summed_csr`` and
        appended with ``lowrank.select_columns`` instead, the same arrays cost twice as long
        (1.0 against 0.5 ms per call, measured): the weights have no duplicates to sum.
        """
        k = W_new.shape[0]
        W = _canonical(W_new)  # ascending nodes in each row
        Wn = W if Wn_new is W_new else _canonical(Wn_new)
        vectors = np.stack([self.v, self.normal_basis[:, 0], self.normal_basis[:, 1]])
        kernel = numba_kernel("needleplan.fem._numba_compressed", "outer_columns")
        if kernel is not None:  # the same arrays in one compiled pass
            counts, new_rows, new_vals = kernel(
                W.indptr, W.indices, W.data, Wn.indptr, Wn.indices, Wn.data,
                np.array([0, 1, 1]), vectors,
            )
        else:
            rows, cols, vals = [], [], []
            for q, (w, vector) in enumerate(((W, vectors[0]), (Wn, vectors[1]), (Wn, vectors[2]))):
                station = np.repeat(np.arange(k), np.diff(w.indptr))
                value = w.data[:, None] * vector[None, :]  # (nnz, 3): w_a times the vector
                keep = value != 0.0
                rows.append((3 * w.indices[:, None].astype(np.int64) + np.arange(3))[keep])
                cols.append(np.broadcast_to((3 * station + q)[:, None], keep.shape)[keep])
                vals.append(value[keep])
            col = np.concatenate(cols)
            order = np.argsort(col, kind="stable")  # by column, each column's rows ascending
            counts = np.bincount(col, minlength=3 * k)
            new_rows, new_vals = np.concatenate(rows)[order], np.concatenate(vals)[order]
        old = self.spring_columns
        indptr = np.concatenate([old.indptr, old.nnz + np.cumsum(counts)])
        indices = np.concatenate([old.indices, new_rows])
        shape = (3 * self.n, old.shape[1] + 3 * k)
        dtype = index_dtype(*shape, indices.size)
        self.spring_columns = csc_from_arrays(
            np.concatenate([old.data, new_vals]), indices.astype(dtype), indptr.astype(dtype), shape
        )
        reference = np.column_stack(
            [(W_new @ self.X) @ self.v, (Wn_new @ self.X) @ self.normal_basis]
        )
        self.spring_reference = np.concatenate([self.spring_reference, reference])

    def _tissue_at_tip(self, depth: float) -> sp.csr_matrix:
        """Mollifier weights (1, n) of the tissue where the tip is now (the cutting force's)."""
        tip_ref, _, elements = self._reference_points((self.p + depth * self.v)[None, :])
        return mollified_weights(self.reference_locator, tip_ref, self.radius, self.n, elements)

    def check_path(self) -> None:
        """Refuse a needle whose straight path leaves the undeformed tissue before its depth."""
        s = np.arange(self.spacing, self.pose.depth_mm + 1e-9, self.spacing)
        if s.size == 0:
            return
        _, _, inside = self.reference_locator.locate_nearest(self.p + s[:, None] * self.v, tol=1e-9)
        if not inside.all():
            first = float(s[int(np.argmin(inside))])
            raise InsertionError(
                f"the needle path leaves the tissue at depth {first:.1f} mm (of "
                f"{self.pose.depth_mm:g} mm): the tip would end outside the tissue; check the "
                "insertion point, heading and depth"
            )

    def enter(self) -> None:
        """The entry station: the tissue at the insertion point, held at the tip (indentation)."""
        self.check_path()
        try:
            self._add_stations(self.p[None, :], NodeState.TIP, np.zeros(1))
        except ValueError as exc:
            raise InsertionError(
                f"the insertion point {self.p.tolist()} mm is not on the tissue: {exc}"
            ) from exc

    def coupling(self, depth: float, shares: Array) -> tuple[Array, Array, LowRankTerms]:
        """Offset b (3n,) N, dead loads (n, 3) N and the springs as named rank-one terms.

        The springs' matrix is ``A = k sum_j (w_j (x) v)(w_j (x) v)^T`` over held stations
        (axial ball) plus ``k sum_j sum_q (wn_j (x) q)(wn_j (x) q)^T`` over held and slipping
        stations (normal ball, q the normal basis): ``A = terms.matrix()``, the terms keyed
        ``3 j`` (axial) and ``3 j + 1``, ``3 j + 2`` (normal) for station j, whose vectors never
        change once it is born (:attr:`spring_columns`). Each spring pulls its component of
        the station's mean position to the needle: ``b = k sum c (c . goal - c . X)`` over the
        same terms, so ``1/2 u^T A u - b^T u = k/2 sum (c^T (X + u) - c . goal)^2 + const``.
        """
        held3 = (self.state == NodeState.STUCK) | (self.state == NodeState.TIP)
        slip = self.state == NodeState.SLIP
        forces = np.zeros((self.n, 3))
        anchor = np.where(self.state == NodeState.TIP, depth, self.anchor)
        goal = self.p + anchor[:, None] * self.v  # (k, 3)
        on = np.column_stack([held3, held3 | slip, held3 | slip])  # (k, 3) by key 3 j + q
        keys = np.flatnonzero(on.ravel())
        gap = np.column_stack([goal @ self.v, goal @ self.normal_basis]) - self.spring_reference
        columns = select_columns((self.spring_columns, keys))
        weights = np.full(keys.size, self.k_station)
        b = columns @ (weights * gap.ravel()[keys])
        if slip.any():
            # friction (k,) N on the slipping stations, zero on the others (one product with
            # the whole W^T instead of a row selection)
            fr = np.where(slip, self.law.kinetic_N_per_mm * shares * self.direction, 0.0)
            forces += transposed(self.W) @ (fr[:, None] * self.v[None, :])
        if self.punctured and self.cut_weights is not None and self.law.cutting_N > 0:
            forces += transposed(self.cut_weights) @ (self.law.cutting_N * self.v[None, :])
        return np.asarray(b), np.asarray(forces), LowRankTerms(keys, columns, weights)

    def shares(self, u: Array, depth: float, xbar: Array | None = None) -> Array:
        """Shares (k,) mm of the embedded length of the stations on the needle (0 off it).

        ``xbar``: the stations' mean positions at ``u`` (:meth:`mean_positions`), if known.
        """
        out = np.zeros(self.state.size)
        on = self.state != NodeState.FREE
        xbar = self.mean_positions(u) if xbar is None else xbar
        out[on] = contact_lengths(self.axial(xbar)[on], depth)
        return out

    def station_forces(self, u: Array, depth: float, xbar: Array | None = None) -> Array:
        """Force (k, 3) N of the needle's springs on each station (zero for none).

        ``xbar``: the stations' mean positions at ``u`` (:meth:`mean_positions`), if known.
        """
        xbar = self.mean_positions(u) if xbar is None else xbar
        anchor = np.where(self.state == NodeState.TIP, depth, self.anchor)
        goal = self.p + anchor[:, None] * self.v
        gap = xbar - goal
        held3 = (self.state == NodeState.STUCK) | (self.state == NodeState.TIP)
        gap = np.where(held3[:, None], gap, gap @ self.Q.T)
        gap[self.state == NodeState.FREE] = 0.0
        return -self.k_station * gap

    # ------------------------------------------------------------------ one step
    def step(self, depth: float, delta: float) -> StepRecord:
        """Advance the tip to ``depth`` (by ``delta``) mm and reach equilibrium and states."""
        st = self.settings
        withdrawing = delta < 0
        # the predicted end-of-step configuration: the last step's motion repeated
        predicted = 2.0 * self.u - self.u_prev
        if withdrawing:
            # the tip retracts: no cutting, and stations it passes leave the needle
            self.cut_weights = None
            gone = (self.state != NodeState.FREE) & (
                self.axial(self.mean_positions(self.u)) >= depth
            )
            self.state[gone] = NodeState.FREE
        elif self.punctured:
            # stations born where the tip cuts through in this step, located in the predicted
            # end-of-step configuration (the last step's motion extrapolated)
            j_end = int(np.floor(depth / self.spacing + 1e-9))
            if j_end > self.born:
                s = self.spacing * np.arange(self.born + 1, j_end + 1)
                pts = self.p + s[:, None] * self.v
                ref, inside, elements = self._reference_points(pts, skip_outside=True, u=predicted)
                if ref.shape[0]:
                    self._add_stations(ref, NodeState.SLIP, s[inside], elements)
                self.born = j_end
            self.cut_weights = self._tissue_at_tip(depth)
        self.anchor[self.state == NodeState.STUCK] += delta
        self.u_prev = self.u.copy()
        start_axial = self.axial(self.mean_positions(self.u))
        frozen = np.zeros(self.state.size, dtype=bool)
        newton_its = 0
        limit_hit = True
        passes = 0
        reaction = np.zeros((self.n, 3))
        forces = np.zeros((self.n, 3))
        shares_used = self.shares(predicted, depth)  # first taken in the predicted configuration
        previous: tuple[Array, Array] | None = None  # (shares used, shares found) last pass
        for passes in range(1, st.max_state_iterations + 1):  # noqa: B007
            b, forces, terms = self.coupling(depth, shares_used)
            asm = AugmentedAssembler(self.asm, None, b, terms)
            eq = solve_equilibrium(
                asm,
                self.supports,
                forces,
                u_start=self.u,
                f_start=self.f,
                options=st.newton,
                factorization=self.take_factorization(),
                patterns=self.patterns,
                # the first pass starts Newton from the predicted state (the last step's
                # motion repeated), later passes from the last pass's converged state
                u_guess=predicted if passes == 1 and st.predictor else None,
            )
            self.factorization = eq.take_factorization()
            newton_its += eq.iterations
            self.f = forces
            self.u, reaction = eq.displacement.copy(), eq.reaction
            xbar = self.mean_positions(self.u)
            axial_now = self.axial(xbar)
            shares = self.shares(self.u, depth, xbar)
            rel_slip = delta - (axial_now - start_axial)
            spring = self.station_forces(self.u, depth, xbar)
            threshold = self.law.cutting_N if self.punctured else self.law.puncture_N
            # only the shares of stations that carry friction matter (the tip station's does not)
            rub = (self.state == NodeState.SLIP) | (self.state == NodeState.STUCK)
            inconsistent = abs(shares[rub].sum() - shares_used[rub].sum()) > 0.02 * max(
                shares[rub].sum(), 1.0
            )
            active = self.state != NodeState.FREE
            new = self.state.copy()
            new[active] = next_states(
                self.state[active],
                (spring @ self.v)[active],
                shares[active],
                (rel_slip * self.direction)[active],  # <= 0: the relative motion stopped
                self.law,
                threshold,
                frozen=frozen[active],
            )
            changed = new != self.state
            log.debug(
                "depth %.2f pass %d: %d state changes, shares %.4f -> %.4f mm",
                depth,
                passes,
                int(changed.sum()),
                shares_used[rub].sum(),
                shares[rub].sum(),
            )
            # The friction loads use the shares of the start of each pass: a fixed point
            # shares = g(shares), through the entry surface, which the friction pulls in. Its
            # slope is negative after puncture (about -0.7: plain iteration oscillates for
            # many passes), so the update is relaxed by the secant slope of the last two passes.
            if changed.any() or previous is None:
                relaxed = shares
            else:
                dx, dg = shares_used - previous[0], shares - previous[1]
                slope = float(dg @ dx) / float(dx @ dx) if float(dx @ dx) > 0 else 0.0
                relaxed = shares_used + (shares - shares_used) / (1.0 - min(slope, 0.5))
            previous = None if changed.any() else (shares_used, shares)
            shares_used = relaxed
            if not changed.any() and not inconsistent:
                limit_hit = False
                break
            if passes == st.max_state_iterations:
                break
            frozen |= changed & (new == NodeState.SLIP)
            if np.any(changed & (self.state == NodeState.TIP)) and not self.punctured:
                self.punctured = True
                self.puncture_depth = depth
                # the cut starts where the indented surface is now
                entry = float(axial_now[self.state == NodeState.TIP].min())
                self.born = max(self.born, int(np.floor(entry / self.spacing + 1e-9)))
                self.cut_weights = self._tissue_at_tip(depth)
            restick = changed & (new == NodeState.STUCK)
            self.anchor[restick] = axial_now[restick]
            slips = changed & (new == NodeState.SLIP)
            # a station slips the way the needle pulls it
            pull = np.sign(spring @ self.v)
            self.direction[slips] = np.where(pull[slips] != 0, pull[slips], 1.0)
            self.state = new
        if limit_hit:
            log.warning(
                "stick-slip states still changing after %d passes at depth %.2f mm; "
                "the step keeps the states of its last solve",
                st.max_state_iterations,
                depth,
            )
        # the last pass's springs and positions: it left the states, anchors and u as they were
        axial_end = axial_now
        if self.punctured:
            tip_force = self.law.cutting_N if self.cut_weights is not None else 0.0
            if withdrawing:
                tip_force = 0.0
        else:
            tip_force = float(spring[self.state == NodeState.TIP].sum(axis=0) @ self.v)
        # whole force of the needle on the tissue: springs, friction and cutting loads
        total = spring.sum(axis=0) + forces.sum(axis=0)
        return StepRecord(
            depth_mm=float(depth),
            axial_force_N=float(total @ self.v),
            needle_force_N=total,
            support_force_N=reaction[self.supports.nodes].sum(axis=0),
            n_stuck=int(np.sum(self.state == NodeState.STUCK)),
            n_slipping=int(np.sum(self.state == NodeState.SLIP)),
            tip_node=None,
            newton_iterations=newton_its,
            state_iterations=passes,
            state_limit_hit=limit_hit,
            relocated_node=None,
            relocation_min_dihedral_deg=None,
            targets=self.targets.positions(self.X + self.u, self.tets),
            tip_force_N=float(tip_force),
            embedded_length_mm=float(depth - axial_end[self.state != NodeState.FREE].min())
            if self.punctured and np.any(self.state != NodeState.FREE)
            else 0.0,
        )

    def node_states(self) -> NDArray[np.int64]:
        """Per-node display state: the strongest station state among the stations using it."""
        out = np.zeros(self.n, dtype=np.int64)
        W = self.W.tocoo()
        used = W.data > 1e-3
        np.maximum.at(out, W.col[used], self.state[W.row[used]])
        return out

    def frame(self, depth: float) -> StepState:
        """The full state after a step (for ParaView output)."""
        return StepState(
            depth_mm=float(depth),
            reference_nodes=self.X.copy(),
            displacement=self.u.copy(),
            node_state=self.node_states(),
            stress=self.asm.cauchy_stress(self.u.reshape(-1)),
            tip=self.p + depth * self.v,
        )
