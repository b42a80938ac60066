"""needleplan: needle insertion simulation and planning in non-linear soft tissue.

Units everywhere: millimetres (mm), newtons (N), megapascals (MPa = N/mm^2).
"""

from needleplan.api import plan, simulate
from needleplan.errors import (
    ConvergenceError,
    ElementInversionError,
    InputError,
    InsertionError,
    MeshError,
    MeshFileError,
    NeedlePathError,
    NeedleplanError,
    OutputError,
    PointOutsideMeshError,
    ScenarioError,
    SolverError,
    WorkLimitError,
)
from needleplan.fem import (
    LinearElastic,
    NeoHookean,
    NewtonOptions,
    NodalConstraints,
    StaticResult,
    solve_static,
)
from needleplan.mesh.tetmesh import TetMesh

__version__ = "0.1.0"

__all__ = [
    "ConvergenceError",
    "ElementInversionError",
    "InputError",
    "InsertionError",
    "MeshError",
    "MeshFileError",
    "NeedleplanError",
    "NeedlePathError",
    "OutputError",
    "PointOutsideMeshError",
    "ScenarioError",
    "SolverError",
    "WorkLimitError",
    "LinearElastic",
    "NeoHookean",
    "NewtonOptions",
    "NodalConstraints",
    "StaticResult",
    "TetMesh",
    "plan",
    "simulate",
    "solve_static",
    "__version__",
]
