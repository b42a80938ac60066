"""The rigid needle: pose, stick-slip friction states, mesh adaptation, tracked targets."""

from needleplan.needle.friction import NodeState, StickSlipLaw, friction_lengths
from needleplan.needle.pose import Needle, NeedlePose, angles_from_direction, direction_from_angles

__all__ = [
    "Needle",
    "NeedlePose",
    "NodeState",
    "StickSlipLaw",
    "angles_from_direction",
    "direction_from_angles",
    "friction_lengths",
]
