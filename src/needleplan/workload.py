"""Work bounds: what a scenario implies (nodes, elements, steps, targets, memory), checked first.

Every scenario is checked for the work it implies before anything big is built, so that a typo
(``element_size_mm = 0.034``, ``step_mm = 1e-9``) is refused in well under a second with a
message naming the fields and the limit, instead of exhausting the machine. The phantom's node
and element counts follow in closed form from its size and element size; a mesh file is counted
after reading (its file size is checked before). The caps are the fields of the scenario's
``limits`` section (:class:`Limits`); a user with a bigger machine raises them there
(``--set limits.max_nodes=5000000``).

Memory model (calibrated: peak resident memory of whole insertions, uniform phantoms of 1 000
to 20 000 nodes and one of 50 669, both models, both solvers; ``benchmarks/
bench_insertion_memory.py``): ``base + e m + c N^(4/3)`` bytes for m elements and N = 3n
displacement unknowns, with ``c`` and ``e`` by the linear solver the scenario resolves to and
the element (:data:`MEMORY_MODEL`), ``base`` by what is installed (:data:`BASE_BYTES`), then a
25 % margin. ``N^(4/3)`` is how the fill of a nested dissection factorization of a 3D mesh
grows; the fit is within 5 % of every measured peak. Kept frames for the time series add
``56 n + 72 m`` bytes per step.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from needleplan.errors import WorkLimitError

#: Caps (defaults of the scenario's ``limits`` section).
MAX_NODES = 1_000_000
MAX_ELEMENTS = 6_000_000
MAX_STEPS = 20_000
MAX_TARGETS = 10_000
#: Default memory cap: this fraction of the machine's memory.
MEMORY_FRACTION = 0.8

_BASE_BYTES = 150e6  # libraries (building a mesh)
_MESH_BYTES_PER_NODE = 200.0
_MESH_BYTES_PER_ELEMENT = 300.0
#: Graded axes with at most this many cells (bound) are counted exactly by building them.
_EXACT_AXIS_CELLS = 100_000


def machine_memory_bytes() -> float:
    """Physical memory of this machine (or the container's memory limit, if lower), bytes."""
    total = 8e9
    try:
        total = float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        pass
    for cg in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(cg).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and 0 < float(text) < total:
            total = float(text)
    return total


@dataclass(frozen=True)
class Limits:
    """Caps on the work one run may imply.

    Attributes
    ----------
    max_nodes, max_elements : mesh size
    max_steps : needle steps of one insertion (depth / step)
    max_targets : number of targets
    max_memory_GB : estimated peak memory of one run, GB (None: 80 % of the machine's)
    """

    max_nodes: int = MAX_NODES
    max_elements: int = MAX_ELEMENTS
    max_steps: int = MAX_STEPS
    max_targets: int = MAX_TARGETS
    max_memory_GB: float | None = None

    def memory_bytes(self) -> float:
        """The memory cap in bytes."""
        if self.max_memory_GB is not None:
            return self.max_memory_GB * 1e9
        return MEMORY_FRACTION * machine_memory_bytes()

    def memory_text(self) -> str:
        """The memory cap, said with where it comes from."""
        if self.max_memory_GB is not None:
            return f"limits.max_memory_GB = {self.max_memory_GB:g}"
        return (
            f"limits.max_memory_GB (default {self.memory_bytes() / 1e9:.1f}, "
            f"{MEMORY_FRACTION:.0%} of this machine's {machine_memory_bytes() / 1e9:.1f} GB)"
        )


def _cells(length: float, h: float) -> float:
    return max(1.0, float(round(length / h))) if h > 0 and math.isfinite(length / h) else math.inf


def _graded_cells(length: float, h: float, band: tuple[float, float, float] | None) -> float:
    """Cells along a phantom axis with an optional fine band (lo, hi, h_f).

    Exact (the 1D axis is built) unless the closed-form upper bound is over
    ``_EXACT_AXIS_CELLS``, when that bound is returned.
    """
    if band is None:
        return _cells(length, h)
    lo, hi, hf = band
    inner = max(0.0, min(length, hi) - max(0.0, lo))
    fine = 2 * _cells(0.5 * inner, hf) if inner > 0 else 1.0
    if not (math.isfinite(fine) and h > 0 and hf > 0 and math.isfinite(h / hf)):
        return math.inf
    bound = fine + 2 * (math.ceil(math.log(max(h / hf, 1.0)) / math.log(1.4)) + _cells(length, h))
    if bound + 2 > _EXACT_AXIS_CELLS:
        return bound + 2
    from needleplan.mesh.phantom import graded_axis  # cheap 1D construction, exact count

    return float(graded_axis(length, h, band).size - 1)


def phantom_counts(
    size_mm: list[float],
    element_size_mm: float,
    *,
    refinement: float = 1.0,
    band: tuple[float, float, float, float, float] | None = None,
    axial_element_size_mm: float | None = None,
) -> tuple[float, float]:
    """Node and element counts (as floats, possibly inf) of the BCC phantom, in closed form.

    With ``refinement``, a ``band`` (x_c, z_c, half width, element size; mm) and an axial
    element size, graded axes are counted exactly (upper bounds for absurdly fine ones).

    ``n_a = max(1, round(L_a / h))`` cells per axis; nodes: cell corners, cell centres and
    boundary-face centres ``(nx+1)(ny+1)(nz+1) + nx ny nz + 2 (nx ny + ny nz + nz nx)``;
    elements: 4 per cell face, ``4 (3 nx ny nz + nx ny + ny nz + nz nx)``. Floats, so that
    absurd sizes give huge numbers (or inf) instead of overflowing.
    """
    h = float(element_size_mm) / refinement
    h_axial = min(float(axial_element_size_mm or element_size_mm), float(element_size_mm))
    h_axial /= refinement
    if band is None:
        bx = bz = None
    else:  # (x_c, z_c, half width, band element size): graded axes in x and z
        xc, zc, w, hb = band
        hb = min(hb, float(element_size_mm)) / refinement  # as the phantom: never coarser
        bx, bz = (xc - w, xc + w, hb), (zc - w, zc + w, hb)
    nx = _graded_cells(float(size_mm[0]), h, bx)
    ny = _cells(float(size_mm[1]), h_axial)
    nz = _graded_cells(float(size_mm[2]), h, bz)
    cells = nx * ny * nz
    faces2 = nx * ny + ny * nz + nz * nx
    nodes = (nx + 1) * (ny + 1) * (nz + 1) + cells + 2 * faces2
    elements = 4 * (3 * cells + faces2)
    return nodes, elements


def step_count(depth_mm: float, step_mm: float) -> float:
    """Number of needle steps to ``depth_mm`` (as :func:`needleplan.insertion.depth_schedule`)."""
    ratio = depth_mm / step_mm if step_mm > 0 else math.inf
    return max(1.0, math.ceil(ratio - 1e-9)) if math.isfinite(ratio) else math.inf


#: Calibrated peak-memory model of one insertion (module docstring): for (solver, element),
#: (bytes per element, bytes per unknown^(4/3)), fitted on whole insertions
#: (``benchmarks/results/bench_insertion_memory.md``). The nodal-volume tet couples two rings
#: of neighbours: more fill and a larger tangent per element.
MEMORY_MODEL: dict[tuple[str, str], tuple[float, float]] = {
    ("pardiso", "linear_tet"): (0.0, 376.0),
    ("scipy", "linear_tet"): (0.0, 681.0),
    ("pardiso", "nodal_volume_tet"): (6972.0, 297.0),
    ("scipy", "nodal_volume_tet"): (8650.0, 1760.0),
}
#: Resident memory before any mesh (bytes): Python and the plain install's libraries, plus
#: numba's compiler where it is installed, plus MKL for Pardiso (the fits' constant terms:
#: 205-216 MB with numba and SuperLU, 227-246 MB with Pardiso; about 120 MB plain).
BASE_BYTES = {"plain": 120e6, "numba": 100e6, "pardiso": 25e6}
#: Margin on the fitted model (a safe estimate, not a prediction).
MEMORY_MARGIN = 1.25


def base_memory_bytes(model_solver: str = "scipy") -> float:
    """Resident memory (bytes) of a run before its mesh (:data:`BASE_BYTES`).

    ``model_solver``: the memory model's solver, ``"pardiso"`` or ``"scipy"``
    (:func:`memory_model_solver`).
    """
    import importlib.util

    total = BASE_BYTES["plain"]
    if importlib.util.find_spec("numba") is not None:
        total += BASE_BYTES["numba"]
    if model_solver == "pardiso":
        total += BASE_BYTES["pardiso"]
    return total


def memory_model_solver(linear_solver: str) -> str:
    """Whose memory model applies to the linear solver named ``linear_solver``.

    ``"pardiso"``, and ``"auto"`` where pypardiso is installed, follow Pardiso's; every other
    name (``"scipy"``, solvers a user registered) SuperLU's, the larger.
    """
    if linear_solver == "pardiso":
        return "pardiso"
    if linear_solver == "auto":
        import importlib.util

        return "pardiso" if importlib.util.find_spec("pypardiso") is not None else "scipy"
    return "scipy"


def estimate_memory_bytes(
    n_nodes: float,
    n_elements: float,
    steps: float = 0.0,
    keep_frames: bool = False,
    element: str = "linear_tet",
    solver: str = "scipy",
) -> float:
    """Estimated peak memory (bytes) of one insertion (see the module docstring).

    Parameters
    ----------
    n_nodes, n_elements : mesh size (floats allowed, inf for overflowing estimates)
    steps : needle steps (with ``keep_frames``: frames kept for the time series)
    element : ``"linear_tet"`` or ``"nodal_volume_tet"`` (others: the larger model)
    solver : linear solver name (:func:`memory_model_solver`)
    """
    family = memory_model_solver(solver)
    larger = MEMORY_MODEL[family, "nodal_volume_tet"]
    per_element, fill = MEMORY_MODEL.get((family, element), larger)
    base = base_memory_bytes(family)
    total = MEMORY_MARGIN * (base + per_element * n_elements + fill * (3.0 * n_nodes) ** (4 / 3))
    if keep_frames:
        total += (steps + 1) * (56.0 * n_nodes + 72.0 * n_elements)
    return total


def estimate_mesh_bytes(n_nodes: float, n_elements: float) -> float:
    """Estimated peak memory (bytes) of building (and checking) a mesh alone."""
    return _BASE_BYTES + _MESH_BYTES_PER_NODE * n_nodes + _MESH_BYTES_PER_ELEMENT * n_elements


def _pardiso_hint(
    need_with_pardiso: float, solver: str, limits: Limits, kind: str = "mesh"
) -> str:
    """The advice to use Pardiso, when it would make the run fit the memory cap (else "").

    Given when the scenario's solver follows SuperLU's memory model.
    """
    if memory_model_solver(solver) == "pardiso" or need_with_pardiso > limits.memory_bytes():
        return ""
    how = (
        "pip install 'needleplan[fast]'"
        if solver == "auto"
        else "pip install 'needleplan[fast]' and simulation.linear_solver = \"auto\""
    )
    return f", use Pardiso ({how}: about {_gb(need_with_pardiso)} GB for this {kind})"


def _n(x: float) -> str:
    if not math.isfinite(x) or x >= 1e15:
        return "more than 10^15"
    return f"{x:,.0f}".replace(",", " ")


def _gb(x: float) -> str:
    if not math.isfinite(x) or x >= 1e18:
        return "more than 10^9"
    return f"{x / 1e9:,.1f}".replace(",", " ")


def check_mesh_counts(
    n_nodes: float,
    n_elements: float,
    limits: Limits,
    source: str,
    *,
    solve: bool = True,
    element: str = "linear_tet",
    solver: str = "scipy",
) -> None:
    """Refuse a mesh of more nodes or elements than the limits, or one that will not fit memory.

    Parameters
    ----------
    n_nodes, n_elements : counts (floats allowed, inf for overflowing estimates)
    limits : Limits
    source : what determines the counts, e.g. ``"mesh.element_size_mm = 0.3 (mesh.size_mm ...)"``
    solve : also check the memory of an insertion (not only of building the mesh)
    element, solver : the scenario's element and linear solver (the memory model's)
    """
    fields = ("mesh",)
    if n_nodes > limits.max_nodes:
        raise WorkLimitError(
            f"{source} gives {_n(n_nodes)} nodes, more than limits.max_nodes = "
            f"{_n(limits.max_nodes)}; use a coarser mesh, or raise limits.max_nodes",
            fields=fields,
            limit="max_nodes",
        )
    if n_elements > limits.max_elements:
        raise WorkLimitError(
            f"{source} gives {_n(n_elements)} elements, more than limits.max_elements = "
            f"{_n(limits.max_elements)}; use a coarser mesh, or raise limits.max_elements",
            fields=fields,
            limit="max_elements",
        )
    if solve:
        need = estimate_memory_bytes(n_nodes, n_elements, element=element, solver=solver)
    else:
        need = estimate_mesh_bytes(n_nodes, n_elements)
    if need > limits.memory_bytes():
        hint = ""
        if solve:
            alt = estimate_memory_bytes(n_nodes, n_elements, element=element, solver="pardiso")
            hint = _pardiso_hint(alt, solver, limits)
        raise WorkLimitError(
            f"{source} gives {_n(n_nodes)} nodes and {_n(n_elements)} elements; "
            f"{'simulating on' if solve else 'building'} this mesh needs about {_gb(need)} GB "
            f"of memory, more than {limits.memory_text()}; use a coarser mesh{hint}, or raise "
            f"limits.max_memory_GB",
            fields=fields,
            limit="max_memory_GB",
        )


def check_run(
    n_nodes: float,
    n_elements: float,
    depth_mm: float,
    step_mm: float,
    n_targets: int,
    limits: Limits,
    *,
    keep_frames: bool = False,
    element: str = "linear_tet",
    solver: str = "scipy",
) -> None:
    """Refuse an insertion with too many steps or targets, or one whose frames do not fit."""
    steps = step_count(depth_mm, step_mm)
    if steps > limits.max_steps:
        raise WorkLimitError(
            f"needle.depth_mm = {depth_mm:g} with simulation.step_mm = {step_mm:g} gives "
            f"{_n(steps)} needle steps, more than limits.max_steps = {_n(limits.max_steps)}; "
            f"use a larger step, or raise limits.max_steps",
            fields=("needle.depth_mm", "simulation.step_mm"),
            limit="max_steps",
        )
    if n_targets > limits.max_targets:
        raise WorkLimitError(
            f"targets.points_mm has {_n(n_targets)} targets, more than limits.max_targets = "
            f"{_n(limits.max_targets)}; raise limits.max_targets if you need them",
            fields=("targets.points_mm",),
            limit="max_targets",
        )
    need = estimate_memory_bytes(n_nodes, n_elements, steps, keep_frames, element, solver)
    if need > limits.memory_bytes():
        frames = " and keeping every step for the time series" if keep_frames else ""
        alt = estimate_memory_bytes(n_nodes, n_elements, steps, keep_frames, element, "pardiso")
        raise WorkLimitError(
            f"{_n(steps)} needle steps (needle.depth_mm = {depth_mm:g}, simulation.step_mm = "
            f"{step_mm:g}) on {_n(n_nodes)} nodes{frames} need about {_gb(need)} GB of memory, "
            f"more than {limits.memory_text()}; use a larger step, a coarser mesh"
            f"{', output.time_series = false' if keep_frames else ''}"
            f"{_pardiso_hint(alt, solver, limits, 'run')}, or raise limits.max_memory_GB",
            fields=("needle.depth_mm", "simulation.step_mm", "mesh"),
            limit="max_memory_GB",
        )


def check_file_size(path: Path, limits: Limits) -> None:
    """Refuse a mesh file whose size alone exceeds half the memory cap."""
    try:
        size = path.stat().st_size
    except OSError:
        return  # the reader reports a missing file
    if size > 0.5 * limits.memory_bytes():
        raise WorkLimitError(
            f"mesh.path: {path} is {_gb(size)} GB, too large to read within "
            f"{limits.memory_text()}; raise limits.max_memory_GB",
            fields=("mesh.path",),
            limit="max_memory_GB",
        )
