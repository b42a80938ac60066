"""Insert, then withdraw the needle, releasing seeds at the retracting tip (embedded needle).

Brachytherapy needles drop their seeds on the way out: the needle is withdrawn in quasi-static
steps (friction reverses: the stations re-stick, then slip the other way), and each seed is
released when the retracting tip reaches the seed's planned depth along the needle. A released
seed is a material point: the tissue that was at the tip at that moment. After full withdrawal
no needle and no load remain, and a hyperelastic tissue without history returns to its reference
configuration, so the seed's final (rested) position is that material point's reference
position. Needles inserted and withdrawn one after another are therefore independent.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.embedded import EmbeddedInsertion
from needleplan.errors import InsertionError
from needleplan.insertion import (
    InsertionResult,
    InsertionSettings,
    StepRecord,
    Tissue,
    depth_schedule,
    result_of,
)
from needleplan.mesh.locate import PointLocator
from needleplan.needle.friction import StickSlipLaw
from needleplan.needle.pose import NeedlePose

Array = NDArray[np.float64]


@dataclass
class WithdrawalResult:
    """Insertion to full depth, withdrawal, and the released seeds.

    Attributes
    ----------
    insertion : InsertionResult of the insertion to ``pose.depth_mm``
    withdrawal_steps : per-step records of the withdrawal (depth decreasing)
    release_depths_mm : (s,) the seeds' depths along the needle, mm
    seeds_released_mm : (s, 3) where each seed was dropped (deformed tissue at the tip), mm
    seeds_landed_mm : (s, 3) each seed's rest position after withdrawal (its material point's
        reference position), mm
    """

    insertion: InsertionResult
    withdrawal_steps: list[StepRecord]
    release_depths_mm: Array
    seeds_released_mm: Array
    seeds_landed_mm: Array


def simulate_withdrawal(
    tissue: Tissue,
    pose: NeedlePose,
    law: StickSlipLaw,
    release_depths_mm: ArrayLike,
    targets: ArrayLike | None = None,
    settings: InsertionSettings | None = None,
    progress: Callable[[StepRecord], None] | None = None,
) -> WithdrawalResult:
    """Insert to ``pose.depth_mm``, then withdraw to the surface releasing seeds.

    Parameters
    ----------
    tissue, pose, law : as :func:`needleplan.insertion.simulate_insertion`
    release_depths_mm : (s,) mm, depths along the needle at which seeds drop (0 < d <= depth)
    targets : (k, 3) mm, optional material points to follow during the insertion
    settings : InsertionSettings with ``interaction = "embedded"``
    progress : called with every step record (insertion, then withdrawal)

    Raises
    ------
    InsertionError
        For a release depth outside (0, depth] or the nodal interaction model.
    """
    st = settings or InsertionSettings()
    if st.interaction != "embedded":
        raise InsertionError("withdrawal needs the embedded needle (interaction.model = embedded)")
    given = np.asarray(release_depths_mm, dtype=np.float64).reshape(-1)
    by_depth = np.argsort(-given, kind="stable")  # deepest first: the order the tip meets them
    depths = given[by_depth]
    if depths.size and (depths[-1] <= 0 or depths[0] > pose.depth_mm + 1e-9):
        raise InsertionError(
            f"seed release depths must lie in (0, {pose.depth_mm:g}] mm, got {depths.tolist()}"
        )
    pts = np.zeros((0, 3)) if targets is None else np.asarray(targets, dtype=np.float64)
    run = EmbeddedInsertion(tissue, pose, law, pts, st)
    targets_initial = run.targets.positions(run.X + run.u, run.tets)
    reference_initial = run.targets.reference.copy()
    run.enter()
    steps: list[StepRecord] = []
    previous = 0.0
    for depth in depth_schedule(pose.depth_mm, st.step_mm):
        steps.append(run.step(float(depth), float(depth - previous)))
        previous = float(depth)
        if progress is not None:
            progress(steps[-1])
    insertion = result_of(run, pose, targets_initial, reference_initial, steps)
    released = np.zeros((depths.size, 3))
    landed = np.zeros((depths.size, 3))
    pending = list(range(depths.size))  # deepest first
    back: list[StepRecord] = []
    schedule = pose.depth_mm - depth_schedule(pose.depth_mm, st.step_mm)
    for depth in schedule:
        while pending and depths[pending[0]] >= depth - 1e-9:
            # the tip reaches the seed's depth: drop it where the tissue is at the tip now
            j = pending.pop(0)
            released[j], landed[j] = _release(run, float(depths[j]))
        if depth <= 0.0:
            break
        back.append(run.step(float(depth), float(depth - previous)))
        previous = float(depth)
        if progress is not None:
            progress(back[-1])
    for j in pending:  # seeds at the last depths reached
        released[j], landed[j] = _release(run, float(depths[j]))
    released_given, landed_given = np.empty_like(released), np.empty_like(landed)
    released_given[by_depth], landed_given[by_depth] = released, landed
    return WithdrawalResult(
        insertion=insertion,
        withdrawal_steps=back,
        release_depths_mm=given,
        seeds_released_mm=released_given,
        seeds_landed_mm=landed_given,
    )


def _release(run: EmbeddedInsertion, depth: float) -> tuple[Array, Array]:
    """The deformed point at the tip's ``depth`` and its reference (rest) position, mm."""
    point = run.p + depth * run.v
    x = run.X + run.u
    elem, bary, inside = PointLocator(x, run.tets, lazy=True).locate_nearest(
        point[None, :], tol=1e-9
    )
    if not inside[0]:
        raise InsertionError(f"a seed at depth {depth:.2f} mm would be released outside the tissue")
    rest = bary[0] @ run.X[run.tets[elem[0]]]
    return point, rest
