"""Is a needle pose physically meaningful for a tissue mesh? Checked before an insertion runs.

A rigid straight needle must enter through the tissue surface, head into the tissue there
(against the outward surface normal), and its straight segment from the insertion point to the
tip must stay inside the undeformed tissue: a needle that leaves it (through the back face, or
sliding along a side face) would report punctures and forces of a needle in air. Targets must
lie inside the tissue. All checks are geometric, on the reference mesh, and vectorized.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.errors import NeedlePathError
from needleplan.mesh.locate import shared_locator
from needleplan.mesh.tetmesh import TetMesh
from needleplan.needle.pose import NeedlePose

Array = NDArray[np.float64]

#: The heading must make at least this angle with the surface at the insertion point, degrees.
MIN_ENTRY_ANGLE_DEG = 1.0
#: The insertion point may lie this fraction of the mean edge length off the surface.
SURFACE_TOLERANCE = 0.05
_SHOWN = 5


@dataclass(frozen=True)
class NeedlePath:
    """Outcome of a successful check.

    Attributes
    ----------
    entry_angle_deg : angle between the heading and the inward surface normal at the entry
    exit_depth_mm : depth at which the needle's line would leave the tissue (inf if never)
    """

    entry_angle_deg: float
    exit_depth_mm: float


def _pt(x: ArrayLike) -> str:
    return "[" + ", ".join(f"{float(c) + 0.0:.4g}" for c in np.asarray(x).reshape(-1)) + "]"


def _surface(mesh: TetMesh) -> tuple[Array, Array, Array, Array]:
    """Boundary triangles: vertices a, edges e1, e2 (k, 3) and unit outward normals (k, 3)."""
    faces = mesh.boundary_faces()
    a = mesh.nodes[faces[:, 0]]
    e1 = mesh.nodes[faces[:, 1]] - a
    e2 = mesh.nodes[faces[:, 2]] - a
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return a, e1, e2, n


def _faces_at(point: Array, a: Array, e1: Array, e2: Array, n: Array, tol: float):
    """Boolean mask (k,) of the boundary triangles within ``tol`` mm of ``point``."""
    d = point - a
    plane = np.einsum("ki,ki->k", d, n)
    q = d - plane[:, None] * n  # projection into the plane, relative to a
    g11 = np.einsum("ki,ki->k", e1, e1)
    g12 = np.einsum("ki,ki->k", e1, e2)
    g22 = np.einsum("ki,ki->k", e2, e2)
    r1 = np.einsum("ki,ki->k", q, e1)
    r2 = np.einsum("ki,ki->k", q, e2)
    det = g11 * g22 - g12**2
    s = (g22 * r1 - g12 * r2) / det
    t = (g11 * r2 - g12 * r1) / det
    # a barycentric margin equivalent to ``tol`` mm along the triangle's edges
    margin = tol / np.sqrt(np.maximum(g11, g22))
    inside = (s >= -margin) & (t >= -margin) & (s + t <= 1 + margin)
    return inside & (np.abs(plane) <= tol)


def _ray_hits(origin: Array, v: Array, a: Array, e1: Array, e2: Array) -> Array:
    """Parameters t (k,) where the ray ``origin + t v`` crosses each triangle (inf: misses)."""
    pvec = np.cross(v, e2)
    det = np.einsum("ki,ki->k", e1, pvec)
    ok = np.abs(det) > 1e-14 * np.einsum("ki,ki->k", e1, e1)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = origin - a
    u = np.einsum("ki,ki->k", tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    w = (qvec @ v) * inv
    t = np.einsum("ki,ki->k", e2, qvec) * inv
    eps = 1e-9
    hit = ok & (u >= -eps) & (w >= -eps) & (u + w <= 1 + eps)
    return np.where(hit, t, np.inf)


def check_targets_inside(mesh: TetMesh, targets: ArrayLike) -> None:
    """Raise :class:`NeedlePathError` (``field="targets"``) if a target lies outside the tissue.

    Targets are numbered from 1, as in the outputs.
    """
    p = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        return
    _, _, inside = shared_locator(mesh).locate_nearest(p, tol=1e-9)
    bad = np.flatnonzero(~inside)
    if bad.size:
        shown = "; ".join(f"target {i + 1} at {_pt(p[i])} mm" for i in bad[:_SHOWN])
        more = f"; and {bad.size - _SHOWN} more" if bad.size > _SHOWN else ""
        lo, hi = mesh.bounding_box()
        raise NeedlePathError(
            f"{bad.size} of {p.shape[0]} targets lie outside the tissue: {shown}{more} "
            f"(the tissue spans {_pt(lo)} to {_pt(hi)} mm)",
            field="targets",
        )


def check_needle_path(
    mesh: TetMesh,
    pose: NeedlePose,
    *,
    min_entry_angle_deg: float = MIN_ENTRY_ANGLE_DEG,
    surface_tolerance: float = SURFACE_TOLERANCE,
) -> NeedlePath:
    """Check that a straight needle at ``pose`` enters and stays inside the undeformed tissue.

    Parameters
    ----------
    mesh : TetMesh, the reference configuration (mm)
    pose : NeedlePose
    min_entry_angle_deg : smallest angle between the heading and the surface at the entry
    surface_tolerance : how far the insertion point may be off the surface, in mean edge lengths

    Returns
    -------
    NeedlePath

    Raises
    ------
    NeedlePathError
        ``field="insertion_point"`` if the point is not on the tissue surface, ``"heading"`` if
        the needle does not point into the tissue there (the message gives the angle with the
        inward surface normal), ``"depth"`` if the segment from the insertion point to the tip
        leaves the tissue (the message gives the depth where it leaves).
    """
    p = np.asarray(pose.insertion_point, dtype=np.float64)
    v = np.asarray(pose.direction, dtype=np.float64)
    h = float(np.mean(mesh.edge_lengths()))
    tol = surface_tolerance * h
    a, e1, e2, n = _surface(mesh)
    at = _faces_at(p, a, e1, e2, n, tol)
    if not at.any():
        bnodes = mesh.boundary_nodes()
        dist = float(np.linalg.norm(mesh.nodes[bnodes] - p, axis=1).min())
        _, _, inside = shared_locator(mesh).locate_nearest(p[None], tol=1e-9)
        where = "inside the tissue" if inside[0] else "outside the tissue"
        raise NeedlePathError(
            f"the insertion point {_pt(p)} mm is not on the tissue surface: it lies {where}, "
            f"{dist:.3g} mm from the nearest surface node (allowed: {tol:.3g} mm off the "
            f"surface)",
            field="insertion_point",
        )
    cosines = n[at] @ v  # > 0: heading outward through that face
    worst = float(cosines.max())
    angle = float(np.degrees(np.arccos(np.clip(-worst, -1.0, 1.0))))
    if worst > -np.sin(np.radians(min_entry_angle_deg)):
        kind = "points out of the tissue" if worst > 1e-12 else "runs along the surface"
        raise NeedlePathError(
            f"the heading {_pt(v)} {kind} at the insertion point {_pt(p)} mm: it makes "
            f"{angle:.1f} deg with the inward surface normal there (outward normal "
            f"{_pt(n[at][int(np.argmax(cosines))])}); it must point into the tissue, less than "
            f"{90 - min_entry_angle_deg:g} deg from the inward normal",
            field="heading",
        )
    depth = float(pose.depth_mm)
    t = _ray_hits(p, v, a[~at], e1[~at], e2[~at])
    t = t[t > tol]
    exit_depth = float(t.min()) if t.size else np.inf
    # Independent check: points along the segment must lie in elements (catches rays that slip
    # between triangles through an edge, and non-manifold surfaces).
    k = max(2, int(np.ceil(depth / (0.25 * h))) + 1)
    s = np.linspace(min(0.5 * h, depth), depth, min(k, 20_000))
    _, _, inside = shared_locator(mesh).locate_nearest(p + s[:, None] * v, tol=1e-9)
    if not inside.all():
        exit_depth = min(exit_depth, float(s[int(np.argmin(inside))]))
    if exit_depth <= depth * (1 + 1e-12):
        where = p + exit_depth * v
        raise NeedlePathError(
            f"the needle would leave the tissue at depth {exit_depth:.2f} mm (at {_pt(where)} mm), "
            f"before its tip reaches depth_mm = {depth:g}: the straight segment from the "
            f"insertion point to the tip must stay inside the undeformed tissue",
            field="depth",
        )
    return NeedlePath(entry_angle_deg=angle, exit_depth_mm=exit_depth)


def depth_inside(mesh: TetMesh, pose: NeedlePose, margin_mm: float = 2.0) -> float:
    """The deepest tip depth (mm) along ``pose``'s line that stays ``margin_mm`` inside the tissue.

    [choice] Optimizers whose depth update would push the tip out of the tissue (a deep distal
    target dragged far by friction) stop the needle here instead.
    """
    probe = NeedlePose(pose.insertion_point, pose.direction, 1e-3)
    return max(float(check_needle_path(mesh, probe).exit_depth_mm) - margin_mm, 1e-3)
