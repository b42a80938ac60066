"""Stick-slip needle-tissue friction (DiMaio and Salcudean), as a pure state machine.

Every tissue node on the needle is in one state:

* ``TIP``   carried by the tip (three displacement conditions) until its axial reaction exceeds
  the puncture force (first, surface node) or the cutting force; then it becomes ``SLIP``.
* ``STUCK`` moves with the needle (three conditions) until ``|axial reaction|`` exceeds the static
  threshold ``static_N_per_mm * length``; then ``SLIP``.
* ``SLIP``  stays on the needle line (two conditions) and feels the axial kinetic friction
  ``kinetic_N_per_mm * length`` in the direction of the needle's motion relative to it; it
  re-sticks when that relative motion stops or reverses.

``length`` is the node's share of needle length: half the distance to its neighbours along the
needle, capped (see :func:`friction_lengths`), so that the law does not depend on the mesh.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from needleplan.errors import InputError

Array = NDArray[np.float64]


class NodeState(IntEnum):
    """Interaction state of a tissue node."""

    FREE = 0
    STUCK = 1
    SLIP = 2
    TIP = 3


@dataclass(frozen=True)
class StickSlipLaw:
    """Parameters of the needle-tissue interaction.

    Attributes
    ----------
    static_N_per_mm : static (stick) threshold per unit needle length, N/mm
    kinetic_N_per_mm : kinetic friction per unit needle length, N/mm (<= static)
    puncture_N : axial force at which the tip punctures the front surface, N
    cutting_N : axial force at which the tip cuts past a tissue node inside, N
    """

    static_N_per_mm: float = 0.4
    kinetic_N_per_mm: float = 0.24
    puncture_N: float = 1.0
    cutting_N: float = 0.5

    def __post_init__(self) -> None:
        for name in ("static_N_per_mm", "kinetic_N_per_mm", "puncture_N", "cutting_N"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.kinetic_N_per_mm > self.static_N_per_mm:
            raise InputError(
                f"kinetic_N_per_mm ({self.kinetic_N_per_mm}) must not exceed "
                f"static_N_per_mm ({self.static_N_per_mm})"
            )


def friction_lengths(axial: Array, depth: float, cap: float) -> Array:
    """Share of needle length (k,) mm of shaft nodes at axial positions ``axial`` (k,) mm.

    Half the distance to the neighbours along the needle; the entry point (0) and the tip
    (``depth``) close the ends. Each share is capped at ``cap`` mm (about one element), so a lone
    node cannot own a long stretch of the shaft.
    """
    a = np.asarray(axial, dtype=np.float64)
    if a.size == 0:
        return np.zeros(0)
    order = np.argsort(a, kind="stable")
    s = np.clip(a[order], 0.0, max(depth, 0.0))
    ends = np.concatenate([[0.0], s, [max(depth, s[-1])]])
    share = 0.5 * (ends[2:] - ends[:-2])
    out = np.empty_like(share)
    out[order] = np.minimum(share, cap)
    return out


def next_states(
    states: NDArray[np.int64],
    axial_reaction: Array,
    lengths: Array,
    relative_slip: Array,
    law: StickSlipLaw,
    tip_threshold: float,
    *,
    frozen: NDArray[np.bool_] | None = None,
) -> NDArray[np.int64]:
    """One update of the stick-slip states (k,) of the needle nodes.

    Parameters
    ----------
    states : (k,) NodeState values
    axial_reaction : (k,) N, the needle's force on each node along the needle axis (meaningful
        for STUCK and TIP nodes)
    lengths : (k,) mm, each node's share of needle length
    relative_slip : (k,) mm, the needle's axial advance relative to each node over the step
        (meaningful for SLIP nodes; <= 0 means the relative motion stopped or reversed)
    law : StickSlipLaw
    tip_threshold : N, the force that releases the TIP node (puncture or cutting force)
    frozen : (k,) bool, optional
        Nodes that may not change state (for example those that started slipping in this step,
        to avoid chattering within one step).
    """
    s = np.asarray(states, dtype=np.int64).copy()
    r = np.asarray(axial_reaction, dtype=np.float64)
    new = s.copy()
    stuck = s == NodeState.STUCK
    new[stuck & (np.abs(r) > law.static_N_per_mm * lengths)] = NodeState.SLIP
    new[(s == NodeState.SLIP) & (relative_slip <= 0.0)] = NodeState.STUCK
    new[(s == NodeState.TIP) & (r > tip_threshold)] = NodeState.SLIP
    if frozen is not None:
        new[frozen] = s[frozen]
    return new
