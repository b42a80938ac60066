"""Scenario files (TOML, YAML or JSON): validated pydantic models that build the simulation objects.

The Python API mirrors the files: ``Scenario.model_validate(dict)`` or ``Scenario.default()``
give the same object as ``load_scenario(path)``, and ``scenario.build()`` turns it into the
objects that :func:`needleplan.insertion.simulate_insertion` takes. Units are in the field names.
The insertion core never imports this module.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from needleplan.errors import NeedleplanError
from needleplan.fem.materials import LinearElastic, Material, NeoHookean
from needleplan.fem.newton import NewtonOptions
from needleplan.insertion import InsertionSettings, Tissue
from needleplan.mesh.tetmesh import TetMesh
from needleplan.needle.friction import StickSlipLaw
from needleplan.needle.pose import Needle, NeedlePose, direction_from_angles

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class ScenarioError(NeedleplanError, ValueError):
    """A scenario file or override is invalid; the message names the file, field and value."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# ----------------------------------------------------------------------------------- mesh
#: Named resolutions of the phantom: the fields a ``mesh.preset`` sets (over any given value).
#: "paper": the paper's resolution (Table I: 570 nodes, 2801 tets), reconstructed as the 13 mm
#: BCC phantom (653 nodes, 2480 tets; 570 nodes free with the bottom face held).
MESH_PRESETS: dict[str, dict[str, Any]] = {"paper": {"element_size_mm": 13.0}}


class PhantomMesh(_Model):
    """The built-in block with an ellipsoidal prostate (deterministic BCC mesh).

    ``preset`` names a resolution (:data:`MESH_PRESETS`); its values replace the resolution
    fields, so ``--set mesh.preset=paper`` gives the paper's resolution whatever the default.
    """

    kind: Literal["phantom"] = "phantom"
    size_mm: Vec3 = [90.0, 70.0, 60.0]
    prostate_centre_mm: Vec3 = [45.0, 25.0, 30.0]
    prostate_semi_axes_mm: Vec3 = [25.0, 22.0, 20.0]
    element_size_mm: PositiveFloat = 13.0
    snap_interface: bool = True
    preset: Literal["paper"] | None = None

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("preset") in MESH_PRESETS:
            data = {**data, **MESH_PRESETS[data["preset"]]}
        return data

    @field_validator("size_mm", "prostate_semi_axes_mm")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if any(not (x > 0 and np.isfinite(x)) for x in v):
            raise ValueError("all three values must be > 0 mm")
        return v

    def load(self, base_dir: Path | None = None) -> TetMesh:
        """Generate the mesh."""
        from needleplan.mesh.phantom import box_with_ellipsoid

        return box_with_ellipsoid(
            self.size_mm,
            self.prostate_centre_mm,
            self.prostate_semi_axes_mm,
            element_size_mm=self.element_size_mm,
            snap_interface=self.snap_interface,
        )


class FileMesh(_Model):
    """A tetrahedral mesh from any meshio format (VTU, VTK, Gmsh, XDMF, Medit, Abaqus, ...)."""

    kind: Literal["file"] = "file"
    path: str
    region_field: str | None = None
    scale_to_mm: PositiveFloat = 1.0

    def load(self, base_dir: Path | None = None) -> TetMesh:
        """Read the mesh; a relative path is taken relative to the scenario file."""
        from needleplan.mesh.io import read_mesh

        p = Path(self.path)
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        mesh = read_mesh(p, region_field=self.region_field)
        if self.scale_to_mm != 1.0:
            mesh = TetMesh(
                mesh.nodes * self.scale_to_mm,
                mesh.tets,
                mesh.regions,
                mesh.node_sets,
                mesh.region_names,
            )
        return mesh


# ----------------------------------------------------------------------------------- material
class RegionMaterial(_Model):
    """Lame parameters of one region label, MPa."""

    label: int
    lambda_MPa: PositiveFloat
    mu_MPa: PositiveFloat


class MaterialConfig(_Model):
    """Constitutive model and per-region parameters (the paper's Table I by default)."""

    model: Literal["neo-hookean", "linear"] = "neo-hookean"
    regions: dict[str, RegionMaterial] = {
        "surrounding": RegionMaterial(label=0, lambda_MPa=0.33, mu_MPa=0.0067),
        "prostate": RegionMaterial(label=1, lambda_MPa=0.98, mu_MPa=0.0201),
    }

    @field_validator("regions")
    @classmethod
    def _unique_labels(cls, v: dict[str, RegionMaterial]) -> dict[str, RegionMaterial]:
        labels = [r.label for r in v.values()]
        if len(set(labels)) != len(labels):
            raise ValueError(f"region labels must be unique, got {labels}")
        if not v:
            raise ValueError("at least one region is needed")
        return v

    def build(self, mesh: TetMesh) -> Material:
        """Per-element material for ``mesh``; every region label of the mesh needs parameters."""
        lam = np.full(mesh.n_elements, np.nan)
        mu = np.full(mesh.n_elements, np.nan)
        for region in self.regions.values():
            sel = mesh.regions == region.label
            lam[sel], mu[sel] = region.lambda_MPa, region.mu_MPa
        missing = sorted(set(mesh.regions[np.isnan(lam)].tolist()))
        if missing:
            raise ScenarioError(
                f"material.regions: the mesh has region labels {missing} with no material; "
                f"defined labels are {sorted(r.label for r in self.regions.values())}"
            )
        cls = NeoHookean if self.model == "neo-hookean" else LinearElastic
        return cls(lam=lam, mu=mu)


# ----------------------------------------------------------------------------------- supports
class PlaneSelector(_Model):
    """Nodes on a plane ``axis = value_mm`` (within ``tolerance_mm``), optionally in a box."""

    axis: Literal["x", "y", "z"]
    value_mm: float
    tolerance_mm: NonNegFloat = 1e-6
    components: list[Literal["x", "y", "z"]] = ["x", "y", "z"]


class SupportsConfig(_Model):
    """Held nodes: named node sets held in all directions, and planes (possibly rollers)."""

    fixed: list[str] = ["bottom"]
    planes: list[PlaneSelector] = []

    def build(self, mesh: TetMesh) -> tuple[np.ndarray, Any]:
        """Fixed node indices and extra (roller) constraints."""
        from needleplan.fem.constraints import NodalConstraints

        fixed = []
        for name in self.fixed:
            if name not in mesh.node_sets:
                raise ScenarioError(
                    f"supports.fixed: no node set {name!r} in the mesh; it has "
                    f"{sorted(mesh.node_sets)}"
                )
            fixed.append(mesh.node_sets[name])
        fixed_nodes = np.unique(np.concatenate(fixed)) if fixed else np.zeros(0, np.int64)
        mask = np.zeros((mesh.n_nodes, 3), dtype=bool)
        for k, plane in enumerate(self.planes):
            axis = "xyz".index(plane.axis)
            sel = mesh.nodes_on_plane(axis, plane.value_mm, plane.tolerance_mm)
            if sel.size == 0:
                raise ScenarioError(
                    f"supports.planes.{k}: no node on the plane {plane.axis} = "
                    f"{plane.value_mm} mm (tolerance {plane.tolerance_mm} mm)"
                )
            for c in plane.components:
                mask[sel, "xyz".index(c)] = True
        mask[fixed_nodes] = False
        partial = np.flatnonzero(mask.any(axis=1))
        supports = NodalConstraints.components(partial, mask[partial]) if partial.size else None
        if fixed_nodes.size == 0 and supports is None:
            raise ScenarioError("supports: nothing is held, the tissue would move rigidly")
        return fixed_nodes, supports


# ----------------------------------------------------------------------------------- needle
class NeedleConfig(_Model):
    """Needle pose: insertion point on the surface, heading (yaw, pitch), depth; size metadata."""

    insertion_point_mm: Vec3 = [45.0, 70.0, 30.0]
    yaw_deg: Annotated[float, Field(ge=-89.0, le=89.0)] = 0.0
    pitch_deg: Annotated[float, Field(ge=-89.0, le=89.0)] = 0.0
    depth_mm: PositiveFloat = 55.0
    diameter_mm: PositiveFloat = 1.27
    length_mm: PositiveFloat = 200.0

    def pose(self) -> NeedlePose:
        """The NeedlePose."""
        return NeedlePose(
            np.array(self.insertion_point_mm),
            direction_from_angles(self.yaw_deg, self.pitch_deg),
            self.depth_mm,
        )

    def needle(self) -> Needle:
        """Needle metadata."""
        return Needle(self.diameter_mm, self.length_mm)

    @model_validator(mode="after")
    def _fits(self) -> NeedleConfig:
        if self.depth_mm > self.length_mm:
            raise ValueError(
                f"depth_mm ({self.depth_mm}) exceeds the needle length_mm ({self.length_mm})"
            )
        return self


class InteractionConfig(_Model):
    """Stick-slip friction and tip forces (per unit needle length where it says N_per_mm)."""

    static_friction_N_per_mm: NonNegFloat = 0.4
    kinetic_friction_N_per_mm: NonNegFloat = 0.24
    puncture_force_N: NonNegFloat = 1.0
    cutting_force_N: NonNegFloat = 0.5

    @model_validator(mode="after")
    def _ordered(self) -> InteractionConfig:
        if self.kinetic_friction_N_per_mm > self.static_friction_N_per_mm:
            raise ValueError(
                f"kinetic_friction_N_per_mm ({self.kinetic_friction_N_per_mm}) must not exceed "
                f"static_friction_N_per_mm ({self.static_friction_N_per_mm})"
            )
        return self

    def law(self) -> StickSlipLaw:
        """The StickSlipLaw."""
        return StickSlipLaw(
            self.static_friction_N_per_mm,
            self.kinetic_friction_N_per_mm,
            self.puncture_force_N,
            self.cutting_force_N,
        )


class SimulationConfig(_Model):
    """Numerical settings."""

    step_mm: Annotated[float, Field(gt=0, le=20, allow_inf_nan=False)] = 1.0
    newton_rtol: Annotated[float, Field(gt=0, lt=1)] = 1e-6
    newton_max_iterations: Annotated[int, Field(ge=1, le=200)] = 25
    max_state_iterations: Annotated[int, Field(ge=1, le=200)] = 12
    pickup_radius_elements: PositiveFloat = 0.75
    friction_length_cap_elements: PositiveFloat = 1.0
    min_dihedral_deg: Annotated[float, Field(ge=0, lt=60)] = 5.0
    linear_solver: str = "scipy"
    modified_newton: bool = True  # reuse the factorized tangent while it converges fast

    @field_validator("linear_solver")
    @classmethod
    def _known_solver(cls, v: str) -> str:
        from needleplan.fem.linsolve import _REGISTRY

        if v not in _REGISTRY:
            raise ValueError(f"unknown linear solver {v!r}; known: {sorted(_REGISTRY)}")
        return v

    def settings(self, keep_frames: bool = False) -> InsertionSettings:
        """The InsertionSettings."""
        return InsertionSettings(
            step_mm=self.step_mm,
            newton=NewtonOptions(
                rtol=self.newton_rtol,
                dtol=1e-5,
                max_iterations=self.newton_max_iterations,
                linear_solver=self.linear_solver,
                reuse_factorization=self.modified_newton,
            ),
            max_state_iterations=self.max_state_iterations,
            pickup_radius=self.pickup_radius_elements,
            length_cap=self.friction_length_cap_elements,
            min_dihedral_deg=self.min_dihedral_deg,
            keep_frames=keep_frames,
        )


class TargetsConfig(_Model):
    """Targets in undeformed coordinates, mm, proximal first (the last one is the distal)."""

    points_mm: Annotated[list[Vec3], Field(min_length=1)] = [
        [45.0, 35.0, 30.0],
        [45.0, 25.0, 30.0],
        [45.0, 15.0, 30.0],
    ]


class OptimizerConfig(_Model):
    """The paper's iterative line-fit optimizer (section IV)."""

    tolerance_rel: Annotated[float, Field(gt=0, lt=1)] = 0.01
    max_iterations: Annotated[int, Field(ge=1, le=100)] = 10
    min_step_mm: NonNegFloat = 0.1
    min_step_deg: NonNegFloat = 0.1
    front_y_mm: float | None = None  # insertion surface y = front_y_mm (default: the mesh's max y)
    adaptive_damping: bool = True  # halve the step when it reverses (beyond the paper)


class OutputConfig(_Model):
    """What `needleplan simulate` writes besides result.json."""

    time_series: bool = True
    force_plot: bool = True


class Scenario(_Model):
    """A whole simulation: mesh, material, supports, needle, interaction, numerics, targets."""

    mesh: Annotated[PhantomMesh | FileMesh, Field(discriminator="kind")] = PhantomMesh()
    material: MaterialConfig = MaterialConfig()
    supports: SupportsConfig = SupportsConfig()
    needle: NeedleConfig = NeedleConfig()
    interaction: InteractionConfig = InteractionConfig()
    simulation: SimulationConfig = SimulationConfig()
    targets: TargetsConfig = TargetsConfig()
    optimizer: OptimizerConfig = OptimizerConfig()
    output: OutputConfig = OutputConfig()

    @classmethod
    def default(cls) -> Scenario:
        """The embedded default scenario (the paper's set 5)."""
        return cls.model_validate(default_raw())

    def build(self, base_dir: Path | None = None, keep_frames: bool = False) -> Problem:
        """Create the simulation objects (meshes a phantom or reads the mesh file)."""
        mesh = self.mesh.load(base_dir)
        fixed, supports = self.supports.build(mesh)
        tissue = Tissue(mesh, self.material.build(mesh), fixed, supports)
        return Problem(
            tissue=tissue,
            pose=self.needle.pose(),
            needle=self.needle.needle(),
            law=self.interaction.law(),
            targets=np.array(self.targets.points_mm, dtype=np.float64),
            settings=self.simulation.settings(keep_frames),
        )


@dataclass(frozen=True, eq=False)
class Problem:
    """Everything :func:`needleplan.insertion.simulate_insertion` needs (picklable)."""

    tissue: Tissue
    pose: NeedlePose
    needle: Needle
    law: StickSlipLaw
    targets: np.ndarray
    settings: InsertionSettings


# ----------------------------------------------------------------------------------- files
def _format_errors(source: str, exc: ValidationError, raw: dict[str, Any]) -> str:
    lines = [f"{source}: invalid scenario ({exc.error_count()} problem(s))"]
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if not str(p).startswith("function-after"))
        loc = loc.replace(".phantom.", ".").replace(".file.", ".")
        value = err.get("input")
        shown = repr(value) if not isinstance(value, dict) else "{...}"
        if len(shown) > 80:
            shown = shown[:77] + "..."
        lines.append(f"  {loc or '(top level)'}: {err['msg']} (got {shown})")
    return "\n".join(lines)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"needle.yaw_deg=5"`` -> (["needle", "yaw_deg"], 5.0); values are parsed as TOML."""
    if "=" not in text:
        raise ScenarioError(f"--set {text!r}: expected dotted.field=value")
    key, value = text.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ScenarioError(f"--set {text!r}: empty field name")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return path, parsed


def apply_overrides(raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``dotted.field=value`` overrides to a raw scenario dictionary (copy)."""
    out = json.loads(json.dumps(raw))
    for text in overrides:
        path, value = parse_override(text)
        node = out
        for part in path[:-1]:
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            if not isinstance(nxt, dict):
                raise ScenarioError(f"--set {text!r}: {part!r} is not a table")
            node = nxt
        node[path[-1]] = value
    return out


def read_raw(path: Path) -> dict[str, Any]:
    """Parse a TOML, YAML or JSON file into a dictionary (errors name the file)."""
    if not path.is_file():
        raise ScenarioError(f"{path}: scenario file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not a UTF-8 text file ({exc.reason})") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            raw = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml

            raw = yaml.safe_load(text) or {}
        elif suffix == ".json":
            raw = json.loads(text)
        else:
            raise ScenarioError(
                f"{path}: unknown scenario format {suffix!r} (use .toml, .yaml, .json)"
            )
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot parse: {exc}") from exc
    except Exception as exc:  # yaml errors
        if isinstance(exc, ScenarioError):
            raise
        raise ScenarioError(f"{path}: cannot parse: {exc}") from exc
    if not isinstance(raw, dict):
        raise ScenarioError(f"{path}: the top level must be a table/mapping")
    return raw


def default_raw() -> dict[str, Any]:
    """The embedded default scenario as a dictionary."""
    text = resources.files("needleplan.data").joinpath("default.toml").read_text("utf-8")
    return tomllib.loads(text)


def load_scenario(path: str | Path | None = None, overrides: list[str] | None = None) -> Scenario:
    """Read and validate a scenario file (None: the embedded default), with overrides.

    Raises
    ------
    ScenarioError
        Naming the file, the dotted field and the offending value.
    """
    source = "default scenario" if path is None else str(path)
    raw = default_raw() if path is None else read_raw(Path(path))
    raw = apply_overrides(raw, overrides or [])
    try:
        return Scenario.model_validate(raw)
    except ValidationError as exc:
        raise ScenarioError(_format_errors(source, exc, raw)) from None


def json_schema() -> dict[str, Any]:
    """JSON schema of scenario files, for editors."""
    return Scenario.model_json_schema()
