"""Mesh adaptation of the paper (Fig. 3): relocate the node nearest the tip onto the tip.

The relocation happens in the reference mesh: the tip's deformed position is mapped back through
the element that contains it, the chosen node's reference coordinates are set to that point and
its current position to the tip, so the deformation field barely changes and no external force
is applied. Hyperelasticity has no history, so no field transfer is needed. A candidate is
accepted only if every incident element stays positive and of acceptable shape, in both the
reference and the deformed configuration; otherwise the next candidate is tried.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needleplan.mesh.locate import PointLocator
from needleplan.mesh.quality import min_dihedral_angle
from needleplan.mesh.tetmesh import signed_volumes

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Relocation:
    """An accepted relocation: ``node`` moves to ``reference_position`` (3,) mm."""

    node: int
    reference_position: Array
    distance_mm: float
    min_dihedral_deg: float


def incident_elements(offsets: NDArray[np.int64], elements: NDArray[np.int64], node: int):
    """Elements touching ``node`` from a node-to-element CSR incidence."""
    return elements[offsets[node] : offsets[node + 1]]


def nearest_within(
    points: Array, centre: Array, k: int, radius: float
) -> tuple[Array, NDArray[np.int64]]:
    """Distances (c,) mm and indices (c,) of the at most k ``points`` (n, 3) nearest ``centre``.

    Only points within ``radius`` mm count; nearest first, ties by index.
    """
    d = np.sqrt(((points - centre) ** 2).sum(axis=1))
    near = np.flatnonzero(d <= radius)
    order = np.lexsort((near, d[near]))[:k]
    return d[near[order]], near[order]


def relocate_to_point(
    reference_nodes: Array,
    displacement: Array,
    tets: NDArray[np.int64],
    incidence: tuple[NDArray[np.int64], NDArray[np.int64]],
    point: Array,
    eligible: NDArray[np.bool_],
    radius: float,
    *,
    min_dihedral_deg: float = 5.0,
    max_candidates: int = 16,
    locator: PointLocator | None = None,
    seed: int | None = None,
) -> Relocation | None:
    """Choose a node to relocate onto the deformed ``point`` (3,) mm, or None.

    Parameters
    ----------
    reference_nodes, displacement : (n, 3) mm
    tets : (m, 4)
    incidence : node-to-element CSR (offsets (n+1,), elements)
    point : (3,) mm, the tip in the deformed configuration
    eligible : (n,) bool, nodes that may move (not fixed, not on the needle)
    radius : mm, search radius around the point in the deformed configuration
    min_dihedral_deg : smallest dihedral angle allowed in any incident element
    locator : a :class:`PointLocator` of ``reference_nodes`` and ``tets`` (built when not given;
        callers keep one while the reference nodes do not move): the point is found through it
        (:meth:`PointLocator.locate_displaced`)
    seed : a reference element near the point's reference position (the last tip's, say): the
        look-up walks from it instead of searching (the same element, or on a shared face its
        neighbour: the same point)

    The candidates are the ``max_candidates`` nodes nearest the point in the deformed mesh
    within ``radius``, nearest first (ties by node number): found by comparing distances to
    every node, which costs less than building a k-d tree of them at every step.
    """
    x = reference_nodes + displacement
    if locator is None:
        locator = PointLocator(reference_nodes, tets)
    seeds = None if seed is None else np.array([seed])
    elem, bary, inside = locator.locate_displaced(
        displacement, point[None, :], tol=1e-9, seeds=seeds
    )
    if not inside[0]:
        return None
    ref_point = bary[0] @ reference_nodes[tets[elem[0]]]
    dist, cand = nearest_within(x, point, max_candidates, radius)
    keep = eligible[cand]
    offsets, elements = incidence
    for node, dist_c in zip(cand[keep], dist[keep], strict=True):
        inc = incident_elements(offsets, elements, int(node))
        X_try = reference_nodes[tets[inc]].copy()
        x_try = x[tets[inc]].copy()
        local = tets[inc] == node
        X_try[local] = ref_point
        x_try[local] = point
        flat = np.arange(inc.size * 4).reshape(-1, 4)
        vol_ref = signed_volumes(X_try.reshape(-1, 3), flat)
        vol_def = signed_volumes(x_try.reshape(-1, 3), flat)
        if np.any(vol_ref <= 0) or np.any(vol_def <= 0):
            continue
        q_ref = min_dihedral_angle(X_try.reshape(-1, 3), flat).min()
        q_def = min_dihedral_angle(x_try.reshape(-1, 3), flat).min()
        if min(q_ref, q_def) < min_dihedral_deg:
            continue
        return Relocation(int(node), ref_point, float(dist_c), float(min(q_ref, q_def)))
    return None
