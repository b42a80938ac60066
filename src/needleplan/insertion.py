"""Quasi-static insertion of a rigid needle into a tissue model, with stick-slip friction.

``simulate_insertion(tissue, pose, law, targets, settings)`` is a pure function of its inputs:
deterministic, quiet (logging only), picklable arguments and result, so that plans and
uncertainty studies can run it as independent tasks.

The loop, per needle step (tip depth d -> d + step):

1. stuck nodes advance with the needle; the tip node (if any) follows the tip;
2. if the tip carries no node, mesh adaptation relocates the nearest eligible node onto it;
3. solve equilibrium (Newton) with the current stick-slip states, update the states from the
   reactions and the relative slip, and re-solve until no state changes (bounded);
4. record the needle force, the states and the target positions.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.errors import InsertionError, MeshError, SolverError, as_index_array
from needleplan.fem.constraints import NodalConstraints
from needleplan.fem.linsolve import PatternMemory
from needleplan.fem.materials import Material
from needleplan.fem.newton import NewtonOptions, solve_equilibrium
from needleplan.fem.nodal_volume import ELEMENTS, make_assembler
from needleplan.mesh.locate import PointLocator, shared_locator
from needleplan.mesh.tetmesh import TetMesh
from needleplan.needle.adapt import incident_elements, relocate_to_point
from needleplan.needle.friction import NodeState, StickSlipLaw, friction_lengths, next_states
from needleplan.needle.pose import NeedlePose, orthonormal_frame
from needleplan.needle.targets import MaterialPoints

Array = NDArray[np.float64]
log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Tissue:
    """A tissue model: mesh, per-element material, supports.

    Attributes
    ----------
    mesh : TetMesh, reference configuration (mm)
    material : Material with scalar or per-element (m,) Lame parameters (MPa)
    fixed_nodes : (k,) int, nodes held in all three directions
    supports : NodalConstraints, optional further supports (rollers, partial faces)
    element : ``"nodal_volume_tet"`` (volume change averaged at the nodes, no volumetric
        locking) or ``"linear_tet"`` (plain P1, the paper's); see
        :mod:`needleplan.fem.nodal_volume`
    stabilization : share of the element-wise volumetric energy in the nodal-volume element
        (None: :data:`needleplan.fem.nodal_volume.STABILIZATION`; ignored by linear tets)
    """

    mesh: TetMesh
    material: Material
    fixed_nodes: NDArray[np.int64]
    supports: NodalConstraints | None = None
    element: str = "linear_tet"
    stabilization: float | None = None

    def __post_init__(self) -> None:
        fixed = np.unique(as_index_array(self.fixed_nodes, "fixed_nodes").reshape(-1))
        if fixed.size and (fixed[0] < 0 or fixed[-1] >= self.mesh.n_nodes):
            raise MeshError(f"fixed_nodes must lie in 0..{self.mesh.n_nodes - 1}")
        object.__setattr__(self, "fixed_nodes", fixed)
        self.material.parameters(self.mesh.n_elements)  # checks per-element lengths
        if self.element not in ELEMENTS:
            raise ValueError(f"unknown element {self.element!r}; known: {sorted(ELEMENTS)}")

    def support_constraints(self) -> NodalConstraints:
        """All supports as one constraint set."""
        parts = [NodalConstraints.fixed(self.fixed_nodes)]
        if self.supports is not None:
            parts.append(self.supports)
        return NodalConstraints.concatenate(parts)

    def held_nodes(self) -> NDArray[np.int64]:
        """Nodes with at least one supported component."""
        return self.support_constraints().nodes


#: Radius of the default needle, mm (18 gauge, 1.27 mm diameter): the default ball over which an
#: embedded needle holds the tissue in its normal directions.
NEEDLE_RADIUS_MM = 0.635


@dataclass(frozen=True)
class InsertionSettings:
    """Numerical settings of the insertion.

    Attributes
    ----------
    step_mm : needle advance per quasi-static step, mm
    newton : equilibrium solver options
    max_state_iterations : solve / state-update passes per step before giving up on a fixed point
    pickup_radius : search radius of mesh adaptation, in mean edge lengths
    length_cap : cap of a node's share of needle length, in mean edge lengths
    min_dihedral_deg : quality guard of mesh adaptation
    keep_frames : keep every step's full state (for ParaView output)
    interaction : ``"embedded"`` (contact stations on the cut, independent of the mesh, see
        :mod:`needleplan.embedded`) or ``"nodal"`` (the paper's: mesh nodes on the needle, the
        node nearest the tip relocated onto it)
    contact_radius_mm : radius of the mollified tissue point of an embedded contact: the
        ball over which the axial coupling, the friction and the cutting force act, mm
    normal_contact_radius_mm : radius over which the needle holds the tissue in its normal
        directions, mm: by default an 18 G needle's radius; None: ``contact_radius_mm`` (the
        single-ball model); see :mod:`needleplan.embedded`
    station_spacing_mm : distance between embedded contact stations along the needle, mm
    contact_stiffness_N_per_mm2 : penalty stiffness of the embedded contact per mm of needle
    predictor : embedded needle: start each step's Newton iterations from the last step's
        motion repeated (the load path still starts at the converged state, and a guess that
        fails falls back to it); False: from the converged state. The nodal model always
        starts from the converged state (its mesh adaptation moves nodes between steps)
    """

    step_mm: float = 1.0
    newton: NewtonOptions = field(
        default_factory=lambda: NewtonOptions(
            rtol=1e-6,
            dtol=1e-5,
            reuse_factorization=True,
            anderson_depth=5,
            modified_single_precision=True,
            max_low_rank_terms=64,
            max_constraint_changes=48,
            refactor_flop_ratio=None,
        )
    )
    max_state_iterations: int = 12
    pickup_radius: float = 0.75
    length_cap: float = 1.0
    min_dihedral_deg: float = 5.0
    keep_frames: bool = False
    interaction: str = "embedded"
    contact_radius_mm: float = 5.0
    normal_contact_radius_mm: float | None = NEEDLE_RADIUS_MM
    station_spacing_mm: float = 0.5
    contact_stiffness_N_per_mm2: float = 2.0
    predictor: bool = True

    def __post_init__(self) -> None:
        if self.interaction not in ("embedded", "nodal"):
            raise ValueError(f"interaction must be 'embedded' or 'nodal', got {self.interaction!r}")
        for name in ("contact_radius_mm", "station_spacing_mm", "contact_stiffness_N_per_mm2"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value!r}")
        r_n = self.normal_contact_radius_mm
        if r_n is not None and not (np.isfinite(r_n) and r_n > 0):
            raise ValueError(f"normal_contact_radius_mm must be > 0, got {r_n!r}")
        if not (np.isfinite(self.step_mm) and self.step_mm > 0):
            raise ValueError(f"step_mm must be > 0, got {self.step_mm!r}")
        if self.max_state_iterations < 1:
            raise ValueError("max_state_iterations must be >= 1")
        if not (self.pickup_radius > 0 and self.length_cap > 0):
            raise ValueError("pickup_radius and length_cap must be > 0")


@dataclass
class StepRecord:
    """What happened in one needle step.

    ``axial_force_N`` is the force along the needle axis that the needle exerts on the tissue
    (the insertion force, N); ``needle_force_N`` (3,) the whole force vector of the needle on the
    tissue, ``support_force_N`` (3,) that of the supports (they balance: no other load acts).
    ``targets`` (k, 3) mm are the target positions after the step. ``tip_force_N`` is the axial
    force of the tip on the tissue (puncture, indentation or cutting), N. ``embedded_length_mm``
    is the needle length inside the tissue: from the (dragged) tissue entry point to the tip, mm.
    """

    depth_mm: float
    axial_force_N: float
    needle_force_N: Array
    support_force_N: Array
    n_stuck: int
    n_slipping: int
    tip_node: int | None
    newton_iterations: int
    state_iterations: int
    state_limit_hit: bool
    relocated_node: int | None
    relocation_min_dihedral_deg: float | None
    targets: Array
    tip_force_N: float = 0.0
    embedded_length_mm: float = 0.0


@dataclass
class StepState:
    """Full state after one step (kept when ``InsertionSettings.keep_frames``)."""

    depth_mm: float
    reference_nodes: Array
    displacement: Array
    node_state: NDArray[np.int64]
    stress: Array
    tip: Array


@dataclass
class InsertionResult:
    """Outcome of one simulated insertion.

    Attributes
    ----------
    pose : the needle pose
    targets_initial, targets_final : (k, 3) mm
    target_errors_mm : (k,) distance of each displaced target to the needle segment
    error_mm : sum of ``target_errors_mm`` (the paper's error)
    steps : per-step records
    reference_nodes, displacement : (n, 3) mm, final state (reference after adaptation)
    node_state : (n,) NodeState of every node at the end
    puncture_depth_mm : tip depth at which the front surface was punctured (None if never)
    frames : per-step states when requested
    target_reference_drift_mm : (k,) how far each target's reference (material) position moved
        during the insertion (mesh adaptation of the nodal model; zero for the embedded one)
    cut_reference_mm : (c, 3) reference (material) positions of the embedded needle's contact
        stations, the tissue the tip cut through, in birth order ((0, 3) for the nodal model)
    """

    pose: NeedlePose
    targets_initial: Array
    targets_final: Array
    target_errors_mm: Array
    error_mm: float
    steps: list[StepRecord]
    reference_nodes: Array
    displacement: Array
    node_state: NDArray[np.int64]
    puncture_depth_mm: float | None
    frames: list[StepState] = field(default_factory=list)
    target_reference_drift_mm: Array = field(default_factory=lambda: np.zeros(0))
    cut_reference_mm: Array = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def max_force_N(self) -> float:
        """Largest axial needle force over the insertion, N."""
        return max((s.axial_force_N for s in self.steps), default=0.0)

    @property
    def newton_iterations(self) -> int:
        """Total Newton iterations (linear solves)."""
        return sum(s.newton_iterations for s in self.steps)


def depth_schedule(depth_mm: float, step_mm: float) -> Array:
    """Tip depths (s,) mm of the steps: multiples of ``step_mm`` ending exactly at the depth."""
    n = max(1, int(np.ceil(depth_mm / step_mm - 1e-9)))
    return np.linspace(depth_mm / n, depth_mm, n) if n > 1 else np.array([depth_mm])


class RunState:
    """What every needle model's run holds (internal).

    The tissue's state, the needle's line, the supports and the targets (material points
    located in the reference mesh).
    """

    def __init__(
        self,
        tissue: Tissue,
        pose: NeedlePose,
        law: StickSlipLaw,
        targets: ArrayLike,
        settings: InsertionSettings,
    ) -> None:
        self.tissue, self.pose, self.law, self.settings = tissue, pose, law, settings
        mesh = tissue.mesh
        self.tets = mesh.tets
        self.X = mesh.nodes.copy()
        self.n = mesh.n_nodes
        self.u = np.zeros((self.n, 3))
        self.f = np.zeros((self.n, 3))  # dead loads of the last converged state
        # from the mesh's own (read-only) nodes: what depends on them alone is computed once
        # per mesh (the assembler keeps its own copy of the reference coordinates)
        self.asm = make_assembler(
            mesh.nodes, self.tets, tissue.material, tissue.element, tissue.stabilization
        )
        self.p = pose.insertion_point
        self.v = pose.direction
        self.supports = tissue.support_constraints()
        self.targets = MaterialPoints(targets)
        self.targets.locate(mesh.nodes, self.tets, shared_locator(mesh))
        self.punctured = False
        self.puncture_depth: float | None = None
        self.factorization: Any = None  # reduced tangent factorization, reused between solves
        self.patterns = PatternMemory()  # this run's sparsity patterns (a few analyses per run)
        # stored from the first factorization on: entries that vanish in the reference state
        # (dropped by sparse sums) then do not make the second one analyse a new pattern
        self.patterns.seed(self.asm.tangent_pattern())
        # and every dof but the supports' may be free: a needle node released later (or one
        # free at first and prescribed later) keeps the factored block's size
        may_be_free = np.ones(3 * self.n, dtype=bool)
        may_be_free[self.supports.prescribed_dofs()] = False
        self.patterns.expect_free(may_be_free)

    def take_factorization(self) -> Any:
        """The kept factorization, handed over to the next solve.

        The solve frees it when it refactors, before computing the next one, so two factors of
        a large mesh need not fit in memory at once.
        """
        fact, self.factorization = self.factorization, None
        return fact


class _Insertion(RunState):
    """Mutable state of one insertion run of the paper's nodal model (internal)."""

    def __init__(
        self,
        tissue: Tissue,
        pose: NeedlePose,
        law: StickSlipLaw,
        targets: ArrayLike,
        settings: InsertionSettings,
    ) -> None:
        super().__init__(tissue, pose, law, targets, settings)
        mesh = tissue.mesh
        self.R = orthonormal_frame(pose.direction)
        self.h = float(np.mean(mesh.edge_lengths()))
        self.cap = settings.length_cap * self.h
        self.state = np.zeros(self.n, dtype=np.int64)
        self.axial = np.zeros(self.n)  # needle coordinate of STUCK/TIP nodes, mm
        self.incidence = mesh.element_neighbours_of_nodes()
        held = np.zeros(self.n, dtype=bool)
        held[self.supports.nodes] = True
        self.held = held
        boundary = np.zeros(self.n, dtype=bool)
        boundary[mesh.boundary_nodes()] = True
        self.boundary = boundary
        self.cache: tuple[Array, Any] | None = None  # (f_int, tangent) assembled at self.u
        self.last_quality: float | None = None  # min dihedral angle around the last relocation
        self.reference_locator: PointLocator | None = None  # of X (moved with its nodes)
        # a reference element next to the last node relocated onto the tip: where the tip's
        # next look-up walks from (None: searched for)
        self.tip_seed: int | None = None

    # ------------------------------------------------------------------ helpers
    def needle_nodes(self) -> NDArray[np.int64]:
        return np.flatnonzero(self.state != NodeState.FREE)

    def tip_node(self) -> int | None:
        idx = np.flatnonzero(self.state == NodeState.TIP)
        return int(idx[0]) if idx.size else None

    def axial_positions(self, nodes: NDArray[np.int64], u: Array) -> Array:
        return (self.X[nodes] + u[nodes] - self.p) @ self.v

    def relocate(self, point: Array, eligible: NDArray[np.bool_], radius: float) -> int | None:
        self.last_quality = None
        if self.reference_locator is None:
            self.reference_locator = PointLocator(self.X.copy(), self.tets)
        reloc = relocate_to_point(
            self.X,
            self.u,
            self.tets,
            self.incidence,
            point,
            eligible,
            radius,
            min_dihedral_deg=self.settings.min_dihedral_deg,
            locator=self.reference_locator,
            seed=self.tip_seed,
        )
        if reloc is None:
            return None
        k = reloc.node
        around = incident_elements(*self.incidence, k)  # the moved node's elements
        self.tip_seed = int(around[0])
        self.reference_locator.move_nodes([k], reloc.reference_position[None, :])
        self.last_quality = reloc.min_dihedral_deg
        current = self.targets.positions(self.X + self.u, self.tets)
        self.X[k] = reloc.reference_position
        self.u[k] = point - reloc.reference_position
        self.asm.set_reference(self.X, around)
        self.cache = None
        # Targets keep their current positions: they are re-located in the deformed mesh, and
        # their reference coordinates follow from the same barycentric coordinates.
        self.targets.follow(current, self.X, self.X + self.u, self.tets)
        log.debug("relocated node %d by %.3f mm onto %s", k, reloc.distance_mm, point)
        return k

    def constraints_and_forces(self, depth: float) -> tuple[NodalConstraints, Array]:
        nodes = self.needle_nodes()
        st = self.state[nodes]
        frames = np.broadcast_to(self.R, (nodes.size, 3, 3))
        mask = np.ones((nodes.size, 3), dtype=bool)
        slip = st == NodeState.SLIP
        mask[slip, 0] = False
        target = self.p + self.axial[nodes, None] * self.v  # on-axis targets of stuck/tip nodes
        target[slip] = self.p  # only the normal components of slipping nodes are used
        values = np.einsum("ij,kj->ki", self.R, target - self.X[nodes])
        forces = np.zeros((self.n, 3))
        if np.any(slip):
            lengths = friction_lengths(self.axial_positions(nodes, self.u), depth, self.cap)
            forces[nodes[slip]] = (self.law.kinetic_N_per_mm * lengths[slip])[:, None] * self.v
        # the supports' and the needle's in one set (only the needle's part validated)
        return self.supports.joined(nodes, frames, mask, values), forces

    # ------------------------------------------------------------------ phases
    def enter(self) -> None:
        eligible = self.boundary & ~self.held
        node = self.relocate(self.p.copy(), eligible, 1.5 * self.h)
        if node is None:
            raise InsertionError(
                f"the needle cannot enter at the insertion point {self.p.tolist()} mm: no "
                f"surface node within {1.5 * self.h:.2f} mm of it can be moved onto it (the "
                f"point is off the tissue surface, the nodes there are held by the supports, or "
                f"moving one would make an element's dihedral angle smaller than the "
                f"mesh-quality guard min_dihedral_deg = {self.settings.min_dihedral_deg} deg)"
            )
        self.state[node] = NodeState.TIP
        self.axial[node] = 0.0

    def step(self, depth: float, delta: float) -> StepRecord:
        st = self.settings
        tip = self.p + depth * self.v
        self.axial[self.state == NodeState.STUCK] += delta
        relocated = None
        self.last_quality = None
        if self.tip_node() is None and self.punctured:
            eligible = (self.state == NodeState.FREE) & ~self.held & ~self.boundary
            relocated = self.relocate(tip, eligible, st.pickup_radius * self.h)
            if relocated is not None:
                self.state[relocated] = NodeState.TIP
        tip_node = self.tip_node()
        if tip_node is not None:
            self.axial[tip_node] = depth
        start_axial = self.axial_positions(np.arange(self.n), self.u)
        frozen = np.zeros(self.n, dtype=bool)
        newton_its = 0
        limit_hit = True
        passes = 0
        reaction = np.zeros((self.n, 3))
        for passes in range(1, st.max_state_iterations + 1):  # noqa: B007
            cons, forces = self.constraints_and_forces(depth)
            eq = solve_equilibrium(
                self.asm,
                cons,
                forces,
                u_start=self.u,
                f_start=self.f,
                options=st.newton,
                start_state=self.cache,
                factorization=self.take_factorization(),
                patterns=self.patterns,
            )
            self.cache = (eq.internal_force.reshape(-1), eq.tangent)
            self.factorization = eq.take_factorization()
            newton_its += eq.iterations
            self.u, self.f, reaction = eq.displacement.copy(), forces, eq.reaction
            nodes = self.needle_nodes()
            axial_now = self.axial_positions(nodes, self.u)
            rel_slip = delta - (axial_now - start_axial[nodes])
            lengths = friction_lengths(axial_now, depth, self.cap)
            threshold = self.law.cutting_N if self.punctured else self.law.puncture_N
            new = next_states(
                self.state[nodes],
                reaction[nodes] @ self.v,
                lengths,
                rel_slip,
                self.law,
                threshold,
                frozen=frozen[nodes],
            )
            changed = new != self.state[nodes]
            if not changed.any():
                limit_hit = False
                break
            if passes == st.max_state_iterations:
                break  # keep the states that the last solve used, so the step stays consistent
            for k, old, nw in zip(
                nodes[changed], self.state[nodes][changed], new[changed], strict=True
            ):
                if nw == NodeState.SLIP:
                    frozen[k] = True
                if old == NodeState.TIP and not self.punctured:
                    self.punctured = True
                    self.puncture_depth = depth
                if nw == NodeState.STUCK:
                    self.axial[k] = self.axial_positions(np.array([k]), self.u)[0]
            self.state[nodes] = new
        if limit_hit:
            log.warning(
                "stick-slip states still changing after %d passes at depth %.2f mm; "
                "the step keeps the states of its last solve",
                st.max_state_iterations,
                depth,
            )
        nodes = self.needle_nodes()
        total = reaction[nodes].sum(axis=0) + self.f[nodes].sum(axis=0)
        tip = self.tip_node()
        return StepRecord(
            depth_mm=float(depth),
            axial_force_N=float(total @ self.v),
            needle_force_N=total,
            support_force_N=reaction[self.supports.nodes].sum(axis=0),
            n_stuck=int(np.sum(self.state == NodeState.STUCK)),
            n_slipping=int(np.sum(self.state == NodeState.SLIP)),
            tip_node=self.tip_node(),
            newton_iterations=newton_its,
            state_iterations=passes,
            state_limit_hit=limit_hit,
            relocated_node=relocated,
            relocation_min_dihedral_deg=self.last_quality if relocated is not None else None,
            targets=self.targets.positions(self.X + self.u, self.tets),
            tip_force_N=float(reaction[tip] @ self.v) if tip is not None else 0.0,
            embedded_length_mm=float(depth - min(0.0, self.axial_positions(nodes, self.u).min()))
            if self.punctured and nodes.size
            else 0.0,
        )

    def frame(self, depth: float) -> StepState:
        return StepState(
            depth_mm=float(depth),
            reference_nodes=self.X.copy(),
            displacement=self.u.copy(),
            node_state=self.state.copy(),
            stress=self.asm.cauchy_stress(self.u.reshape(-1)),
            tip=self.p + depth * self.v,
        )


def simulate_insertion(
    tissue: Tissue,
    pose: NeedlePose,
    law: StickSlipLaw,
    targets: ArrayLike,
    settings: InsertionSettings | None = None,
    progress: Callable[[StepRecord], None] | None = None,
) -> InsertionResult:
    """Insert the needle quasi-statically from the surface to ``pose.depth_mm``.

    Parameters
    ----------
    tissue : Tissue
    pose : NeedlePose, insertion point on the tissue surface, heading, final depth
    law : StickSlipLaw
    targets : (k, 3) mm, material points in undeformed coordinates (inside the tissue)
    settings : InsertionSettings, optional
    progress : callable, optional, called with each StepRecord (the CLI draws a bar with it)

    Returns
    -------
    InsertionResult

    Raises
    ------
    InsertionError
        If no surface node can take the needle at the insertion point.
    SolverError
        If equilibrium fails at some step; the message names the depth.
    ValueError
        If a target lies outside the tissue.
    """
    st = settings or InsertionSettings()
    if st.interaction == "embedded":
        from needleplan.embedded import EmbeddedInsertion

        run: Any = EmbeddedInsertion(tissue, pose, law, targets, st)
    else:
        run = _Insertion(tissue, pose, law, targets, st)
    targets_initial = run.targets.positions(run.X + run.u, run.tets)
    reference_initial = run.targets.reference.copy()
    run.enter()
    steps: list[StepRecord] = []
    frames: list[StepState] = [run.frame(0.0)] if st.keep_frames else []
    previous = 0.0
    for k, depth in enumerate(depth_schedule(pose.depth_mm, st.step_mm)):
        try:
            record = run.step(float(depth), float(depth - previous))
        except SolverError as exc:
            raise type(exc)(
                f"at tip depth {depth:.2f} mm (step {k + 1}): {exc}",
                reason=exc.reason,
                last_converged=exc.last_converged,
                load_fraction=exc.load_fraction,
            ) from exc
        previous = float(depth)
        steps.append(record)
        if st.keep_frames:
            frames.append(run.frame(float(depth)))
        if progress is not None:
            progress(record)
    return result_of(run, pose, targets_initial, reference_initial, steps, frames)


def result_of(
    run: Any,
    pose: NeedlePose,
    targets_initial: Array,
    reference_initial: Array,
    steps: list[StepRecord],
    frames: list[StepState] | None = None,
) -> InsertionResult:
    """The InsertionResult of a run's current state (nodal or embedded)."""
    final = run.targets.positions(run.X + run.u, run.tets)
    errors = pose.distance_to_segment(final) if len(final) else np.zeros(0)
    states = run.node_states() if hasattr(run, "node_states") else run.state.copy()
    return InsertionResult(
        pose=pose,
        targets_initial=targets_initial,
        targets_final=final,
        target_errors_mm=errors,
        error_mm=float(errors.sum()),
        steps=steps,
        reference_nodes=run.X.copy(),
        displacement=run.u.copy(),
        node_state=states,
        puncture_depth_mm=run.puncture_depth,
        frames=frames or [],
        target_reference_drift_mm=np.linalg.norm(run.targets.reference - reference_initial, axis=1),
        cut_reference_mm=np.array(getattr(run, "centres", np.zeros((0, 3))), dtype=np.float64),
    )


def __getattr__(name: str) -> Any:
    """``simulate_withdrawal`` lives in :mod:`needleplan.withdrawal` (which imports this module)."""
    if name == "simulate_withdrawal":
        from needleplan.withdrawal import simulate_withdrawal

        return simulate_withdrawal
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
