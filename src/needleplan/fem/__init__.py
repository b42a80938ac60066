"""Finite-element core: materials, assembly, constraints, linear solvers, Newton, static solve.

Knows meshes, never needles.
"""

from needleplan.fem.assembly import Assembler, shape_gradients
from needleplan.fem.constraints import NodalConstraints
from needleplan.fem.linsolve import available_linear_solvers, factorize, register_linear_solver
from needleplan.fem.materials import (
    LinearElastic,
    Material,
    NeoHookean,
    lame_from_young_poisson,
    table1_preset,
    young_poisson_from_lame,
)
from needleplan.fem.newton import EquilibriumResult, NewtonOptions, solve_equilibrium
from needleplan.fem.static import StaticResult, solve_static

__all__ = [
    "Assembler",
    "EquilibriumResult",
    "LinearElastic",
    "Material",
    "NeoHookean",
    "NewtonOptions",
    "NodalConstraints",
    "StaticResult",
    "available_linear_solvers",
    "factorize",
    "lame_from_young_poisson",
    "register_linear_solver",
    "shape_gradients",
    "solve_equilibrium",
    "solve_static",
    "table1_preset",
    "young_poisson_from_lame",
]
