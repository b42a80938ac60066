"""Finite-element core: materials, assembly, constraints, linear solvers, Newton, static solve.

Knows meshes, never needles.

Names are imported on first use.
"""

from typing import TYPE_CHECKING

from needleplan._lazy import lazy_exports

if TYPE_CHECKING:
    from needleplan.fem.assembly import Assembler, shape_gradients
    from needleplan.fem.constraints import NodalConstraints
    from needleplan.fem.linsolve import (
        LinearSolver,
        PatternMemory,
        ScipySolver,
        available_linear_solvers,
        factorize,
        get_linear_solver,
        register_linear_solver,
    )
    from needleplan.fem.materials import (
        LinearElastic,
        Material,
        NeoHookean,
        lame_from_young_poisson,
        table1_preset,
        young_poisson_from_lame,
    )
    from needleplan.fem.newton import EquilibriumResult, NewtonOptions, solve_equilibrium
    from needleplan.fem.pardiso import PardisoSolver
    from needleplan.fem.static import StaticResult, solve_static

__all__ = [
    "Assembler",
    "EquilibriumResult",
    "LinearSolver",
    "LinearElastic",
    "Material",
    "NeoHookean",
    "NewtonOptions",
    "NodalConstraints",
    "PardisoSolver",
    "PatternMemory",
    "ScipySolver",
    "StaticResult",
    "available_linear_solvers",
    "factorize",
    "get_linear_solver",
    "lame_from_young_poisson",
    "register_linear_solver",
    "shape_gradients",
    "solve_equilibrium",
    "solve_static",
    "table1_preset",
    "young_poisson_from_lame",
]

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "Assembler": "needleplan.fem.assembly",
        "shape_gradients": "needleplan.fem.assembly",
        "NodalConstraints": "needleplan.fem.constraints",
        "LinearSolver": "needleplan.fem.linsolve",
        "ScipySolver": "needleplan.fem.linsolve",
        "PatternMemory": "needleplan.fem.linsolve",
        "PardisoSolver": "needleplan.fem.pardiso",
        "get_linear_solver": "needleplan.fem.linsolve",
        "available_linear_solvers": "needleplan.fem.linsolve",
        "factorize": "needleplan.fem.linsolve",
        "register_linear_solver": "needleplan.fem.linsolve",
        "LinearElastic": "needleplan.fem.materials",
        "Material": "needleplan.fem.materials",
        "NeoHookean": "needleplan.fem.materials",
        "lame_from_young_poisson": "needleplan.fem.materials",
        "table1_preset": "needleplan.fem.materials",
        "young_poisson_from_lame": "needleplan.fem.materials",
        "EquilibriumResult": "needleplan.fem.newton",
        "NewtonOptions": "needleplan.fem.newton",
        "solve_equilibrium": "needleplan.fem.newton",
        "StaticResult": "needleplan.fem.static",
        "solve_static": "needleplan.fem.static",
    },
)
