"""needleplan: needle insertion simulation and planning in non-linear soft tissue.

Units everywhere: millimetres (mm), newtons (N), megapascals (MPa = N/mm^2).

The names below are imported on first use (``import needleplan`` itself loads no numpy).
"""

from typing import TYPE_CHECKING

from needleplan._lazy import lazy_exports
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

if TYPE_CHECKING:
    from needleplan.api import plan, simulate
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

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "plan": "needleplan.api",
        "simulate": "needleplan.api",
        "LinearElastic": "needleplan.fem.materials",
        "NeoHookean": "needleplan.fem.materials",
        "NewtonOptions": "needleplan.fem.newton",
        "NodalConstraints": "needleplan.fem.constraints",
        "StaticResult": "needleplan.fem.static",
        "solve_static": "needleplan.fem.static",
        "TetMesh": "needleplan.mesh.tetmesh",
    },
    submodules=(
        "api",
        "errors",
        "experiments",
        "fem",
        "insertion",
        "mesh",
        "needle",
        "output",
        "planning",
        "scenario",
    ),
)
