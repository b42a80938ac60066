"""The public static-solve entry point: ``solve_static(mesh, material, nodes, values, forces)``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.errors import InputError, MeshError, as_index_array
from needleplan.fem.constraints import NodalConstraints
from needleplan.fem.materials import Material
from needleplan.fem.newton import EquilibriumResult, NewtonOptions, solve_equilibrium
from needleplan.fem.nodal_volume import make_assembler
from needleplan.mesh.tetmesh import TetMesh

Array = NDArray[np.float64]


@dataclass
class StaticResult:
    """Solution of a static problem.

    Attributes
    ----------
    displacement : (n, 3) mm
    reaction : (n, 3) N, non-zero only at prescribed nodes
    stress : (m, 3, 3) MPa, element Cauchy stress
    iterations, increments, cutbacks : solver statistics
    """

    displacement: Array
    reaction: Array
    stress: Array
    iterations: int
    increments: int
    cutbacks: int
    equilibrium: EquilibriumResult


def solve_static(
    mesh: TetMesh,
    material: Material,
    dirichlet_nodes: ArrayLike,
    dirichlet_values: ArrayLike,
    forces: ArrayLike | None = None,
    *,
    constraints: NodalConstraints | None = None,
    options: NewtonOptions | None = None,
    element: str = "linear_tet",
) -> StaticResult:
    """Static equilibrium of ``mesh`` under prescribed displacements and dead nodal loads.

    Parameters
    ----------
    mesh : TetMesh
        Reference configuration, mm.
    material : Material
        ``NeoHookean`` or ``LinearElastic``; Lame parameters in MPa (scalars or per element).
    dirichlet_nodes : (k,) int
        Nodes whose three displacement components are prescribed.
    dirichlet_values : (k, 3) mm
        Their displacements.
    forces : (n, 3) N, optional
        Dead nodal loads.
    constraints : NodalConstraints, optional
        Further prescribed components (partial, in rotated frames) on other nodes.
    options : NewtonOptions, optional
    element : str
        ``"linear_tet"`` (plain P1, the paper's) or ``"nodal_volume_tet"`` (volume change
        averaged at the nodes: no volumetric locking, see :mod:`needleplan.fem.nodal_volume`).

    Returns
    -------
    StaticResult
    """
    nodes = as_index_array(dirichlet_nodes, "dirichlet_nodes").reshape(-1)
    values = np.asarray(dirichlet_values, dtype=np.float64)
    if values.shape != (nodes.size, 3):
        raise InputError(
            f"dirichlet_values must have shape ({nodes.size}, 3) to match dirichlet_nodes, "
            f"got {values.shape}"
        )
    if nodes.size and (nodes.min() < 0 or nodes.max() >= mesh.n_nodes):
        raise MeshError(f"dirichlet_nodes must lie in 0..{mesh.n_nodes - 1}")
    f = None
    if forces is not None:
        f = np.asarray(forces, dtype=np.float64)
        if f.shape != (mesh.n_nodes, 3):
            raise InputError(f"forces must have shape ({mesh.n_nodes}, 3), got {f.shape}")
    cons = NodalConstraints.fixed(nodes, values)
    if constraints is not None:
        cons = NodalConstraints.concatenate([cons, constraints])
    asm = make_assembler(mesh.nodes, mesh.tets, material, element)
    if not np.any(cons.values) and (f is None or not np.any(f)):
        # Nothing loads the body: the reference state is the solution (Newton has no scale).
        zero = np.zeros((mesh.n_nodes, 3))
        eq = EquilibriumResult(zero, zero.copy(), zero.copy(), 0, 0, 0)
    else:
        eq = solve_equilibrium(asm, cons, f, options=options)
    return StaticResult(
        displacement=eq.displacement,
        reaction=eq.reaction,
        stress=asm.cauchy_stress(eq.displacement.reshape(-1)),
        iterations=eq.iterations,
        increments=eq.increments,
        cutbacks=eq.cutbacks,
        equilibrium=eq,
    )
