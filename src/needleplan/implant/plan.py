"""Implant plan files: a tissue scenario, a template and the needles with their seeds.

A plan file (TOML, YAML or JSON; validated like scenario files, same ``--set`` overrides, with
list indices: ``--set needles.0.hole_mm=[40,30]``) holds:

- ``prescription_Gy`` (default 145 Gy, I-125 monotherapy);
- ``scenario``: the tissue scenario as a table (its fields laid over the embedded default
  scenario), or the path of a scenario file (relative to the plan file); default the embedded
  scenario;
- ``template``: the guide grid on the front face (``spacing_mm`` 5, ``origin_xz_mm`` [0, 0],
  ``front_y_mm``: default the scenario's ``optimizer.front_y_mm``, else the phantom's front face
  y = size_mm[1]); needles run along -y through its holes;
- ``seeds``: the default seed model (``"6711"``), air-kerma strength (U) and TG-43 formalism;
- ``dose``: grid spacing (1 mm) of the dose grid over the tissue block;
- ``structures``: ``prostate`` (default: the phantom's ellipsoid), optional ``urethra`` and
  ``rectum`` cylinders along y;
- ``needles``: each with ``hole_mm`` = (x, z) on the template, and its seeds either as
  ``seed_depths_mm`` (distances from the front face along the hole's line) or as ``seeds_mm``
  (explicit points, undeformed coordinates), optional ``seed_model`` and
  ``air_kerma_strength_U``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, ValidationError, field_validator, model_validator

from needleplan.dosimetry.structures import CylinderY, Ellipsoid
from needleplan.dosimetry.tg43 import SEED_MODELS
from needleplan.scenario import (
    FiniteFloat,
    NonNegFloat,
    PositiveFloat,
    Scenario,
    ScenarioError,
    Vec3,
    _format_errors,
    _Model,
    default_raw,
    parse_override,
    read_raw,
    reset_resolution,
)

Vec2 = Annotated[list[FiniteFloat], Field(min_length=2, max_length=2)]


class PlanError(ScenarioError):
    """An implant plan file or override is invalid (names the file, the field and the value)."""


class TemplateConfig(_Model):
    """The template on the front face: holes at origin + spacing * (i, j) in (x, z), mm."""

    spacing_mm: PositiveFloat = 5.0
    origin_xz_mm: Vec2 = [0.0, 0.0]
    front_y_mm: FiniteFloat | None = None
    tolerance_mm: NonNegFloat = 1e-6


class SeedConfig(_Model):
    """Default seed: TG-43 model, air-kerma strength (U) and formalism."""

    model: str = "6711"
    air_kerma_strength_U: PositiveFloat = 0.5
    formalism: Literal["line", "point"] = "line"

    @field_validator("model")
    @classmethod
    def _known(cls, v: str) -> str:
        if v not in SEED_MODELS:
            raise ValueError(f"unknown seed model {v!r}; known: {sorted(SEED_MODELS)}")
        return v


class DoseConfig(_Model):
    """The dose grid: voxels of ``grid_mm`` tiling the tissue block."""

    grid_mm: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = 1.0


class EllipsoidConfig(_Model):
    """An axis-aligned ellipsoid, mm."""

    centre_mm: Vec3
    semi_axes_mm: Vec3

    @field_validator("semi_axes_mm")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if any(x <= 0 for x in v):
            raise ValueError("semi-axes must be > 0 mm")
        return v


class CylinderConfig(_Model):
    """A cylinder along y through (x, z) = ``centre_xz_mm``; ``y_range_mm`` default: all y."""

    centre_xz_mm: Vec2
    radius_mm: PositiveFloat
    y_range_mm: Vec2 | None = None


class StructuresConfig(_Model):
    """Structures for the DVH: prostate (default the phantom's), optional urethra and rectum."""

    prostate: EllipsoidConfig | None = None
    urethra: CylinderConfig | None = None
    rectum: CylinderConfig | None = None


class NeedleSeeds(_Model):
    """One needle: its template hole (x, z) mm and its seeds."""

    hole_mm: Vec2
    seed_depths_mm: list[PositiveFloat] | None = None
    seeds_mm: list[Vec3] | None = None
    seed_model: str | None = None
    air_kerma_strength_U: PositiveFloat | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> NeedleSeeds:
        if (self.seed_depths_mm is None) == (self.seeds_mm is None):
            raise ValueError("give exactly one of seed_depths_mm and seeds_mm")
        n = len(self.seed_depths_mm or self.seeds_mm or [])
        if n < 2:
            raise ValueError(f"a needle needs at least 2 seeds (the line fit), got {n}")
        if self.seed_model is not None and self.seed_model not in SEED_MODELS:
            raise ValueError(
                f"unknown seed model {self.seed_model!r}; known: {sorted(SEED_MODELS)}"
            )
        return self


class ImplantPlan(_Model):
    """A whole implant: tissue scenario, template, seeds, structures and needles."""

    prescription_Gy: PositiveFloat = 145.0
    scenario: Scenario = Field(default_factory=Scenario.default)
    template: TemplateConfig = TemplateConfig()
    seeds: SeedConfig = SeedConfig()
    dose: DoseConfig = DoseConfig()
    structures: StructuresConfig = StructuresConfig()
    needles: Annotated[list[NeedleSeeds], Field(min_length=1)]

    @model_validator(mode="after")
    def _geometry(self) -> ImplantPlan:
        t = self.template
        problems = []
        for k, n in enumerate(self.needles):
            ij = (np.asarray(n.hole_mm) - np.asarray(t.origin_xz_mm)) / t.spacing_mm
            if np.any(np.abs(ij - np.round(ij)) * t.spacing_mm > max(t.tolerance_mm, 1e-9)):
                problems.append(
                    f"needles.{k}.hole_mm: {n.hole_mm} is not a template hole (grid "
                    f"{t.spacing_mm} mm from {t.origin_xz_mm})"
                )
        if self.scenario.mesh.kind == "phantom":
            size = np.asarray(self.scenario.mesh.size_mm)
            for k, n in enumerate(self.needles):
                x, z = n.hole_mm
                if not (0 < x < size[0] and 0 < z < size[2]):
                    problems.append(
                        f"needles.{k}.hole_mm: {n.hole_mm} is outside the front face "
                        f"(0 < x < {size[0]:g}, 0 < z < {size[2]:g} mm)"
                    )
            for k in range(len(self.needles)):
                seeds = self.planned_seeds(k)
                bad = np.flatnonzero(np.any((seeds <= 0) | (seeds >= size), axis=1))
                if bad.size:
                    problems.append(
                        f"needles.{k}: seed {int(bad[0])} at {seeds[bad[0]].tolist()} mm is "
                        f"outside the tissue block (0, {size.tolist()}) mm"
                    )
        elif self.structures.prostate is None:
            problems.append("structures.prostate: required when the mesh is not the phantom")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    # -------------------------------------------------------------------- derived geometry
    @property
    def front_y_mm(self) -> float:
        """Y of the front face (the template plane)."""
        if self.template.front_y_mm is not None:
            return float(self.template.front_y_mm)
        if self.scenario.optimizer.front_y_mm is not None:
            return float(self.scenario.optimizer.front_y_mm)
        if self.scenario.mesh.kind == "phantom":
            return float(self.scenario.mesh.size_mm[1])
        raise ValueError("template.front_y_mm is required when the mesh is not the phantom")

    def hole_point(self, k: int) -> np.ndarray:
        """Entry point (3,) mm of needle k on the front face."""
        x, z = self.needles[k].hole_mm
        return np.array([x, self.front_y_mm, z])

    def planned_seeds(self, k: int) -> np.ndarray:
        """Planned seed positions (s, 3) mm of needle k, undeformed coordinates."""
        n = self.needles[k]
        if n.seeds_mm is not None:
            return np.asarray(n.seeds_mm, dtype=np.float64)
        d = np.asarray(n.seed_depths_mm, dtype=np.float64)
        return self.hole_point(k) + d[:, None] * np.array([0.0, -1.0, 0.0])

    def strength_U(self, k: int) -> float:
        """Air-kerma strength (U) of needle k's seeds."""
        s = self.needles[k].air_kerma_strength_U
        return float(self.seeds.air_kerma_strength_U if s is None else s)

    def seed_model_name(self, k: int) -> str:
        """Seed model of needle k."""
        return self.needles[k].seed_model or self.seeds.model

    def structures_built(self) -> dict[str, Any]:
        """Prostate, urethra and rectum objects (None where absent), clipped to the block."""
        s = self.structures
        lo = hi = None
        if self.scenario.mesh.kind == "phantom":
            lo, hi = (0.0, 0.0, 0.0), tuple(self.scenario.mesh.size_mm)
        if s.prostate is not None:
            prostate = Ellipsoid(tuple(s.prostate.centre_mm), tuple(s.prostate.semi_axes_mm))
        else:
            m = self.scenario.mesh
            prostate = Ellipsoid(tuple(m.prostate_centre_mm), tuple(m.prostate_semi_axes_mm))

        def cyl(c: CylinderConfig | None) -> CylinderY | None:
            if c is None:
                return None
            yr = tuple(c.y_range_mm) if c.y_range_mm is not None else (-np.inf, np.inf)
            return CylinderY(tuple(c.centre_xz_mm), c.radius_mm, yr, lo, hi)

        return {"prostate": prostate, "urethra": cyl(s.urethra), "rectum": cyl(s.rectum)}


# ----------------------------------------------------------------------------------- files
def apply_plan_overrides(raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """``dotted.field=value`` overrides; numeric parts index lists (``needles.0.hole_mm``)."""
    out = json.loads(json.dumps(raw))
    for text in overrides:
        path, value = parse_override(text)
        node: Any = out
        for depth, part in enumerate(path):
            last = depth == len(path) - 1
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise PlanError(
                        f"--set {text!r}: {part!r} is not an index of a list of {len(node)}"
                    )
                key: Any = int(part)
            elif isinstance(node, dict):
                key = part
                if not last and node.get(key) is None:
                    node[key] = {}
            else:
                raise PlanError(f"--set {text!r}: {path[depth - 1]!r} is not a table")
            if last:
                if isinstance(node, dict):
                    reset_resolution(node, path)
                node[key] = value
            else:
                node = node[key]
    return out


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` laid over ``base`` table by table (a copy)."""
    out = json.loads(json.dumps(base))
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_plan(path: str | Path, overrides: list[str] | None = None) -> ImplantPlan:
    """Read and validate an implant plan file with overrides.

    Raises
    ------
    PlanError
        Naming the file, the dotted field and the offending value.
    """
    p = Path(path)
    raw = read_raw(p)
    sc = raw.get("scenario")
    if isinstance(sc, str):
        sp = Path(sc)
        raw["scenario"] = read_raw(sp if sp.is_absolute() else p.parent / sp)
    elif isinstance(sc, dict):
        raw["scenario"] = _merged(default_raw(), sc)
    elif sc is None:
        raw["scenario"] = default_raw()
    raw = apply_plan_overrides(raw, overrides or [])
    try:
        plan = ImplantPlan.model_validate(raw)
    except ValidationError as exc:
        text = _format_errors(str(p), exc, raw).replace("invalid scenario", "invalid implant plan")
        raise PlanError(text) from None
    return plan


def plan_json_schema() -> dict[str, Any]:
    """JSON schema of implant plan files, for editors."""
    return ImplantPlan.model_json_schema()
