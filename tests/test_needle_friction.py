"""Stick-slip state machine, friction lengths and needle pose conventions."""

import numpy as np
import pytest

from needleplan.needle import NeedlePose, NodeState, StickSlipLaw, friction_lengths
from needleplan.needle.friction import next_states
from needleplan.needle.pose import angles_from_direction, direction_from_angles, orthonormal_frame

LAW = StickSlipLaw(static_N_per_mm=0.3, kinetic_N_per_mm=0.2, puncture_N=1.0, cutting_N=0.5)


def test_stick_to_slip_exactly_at_the_threshold():
    lengths = np.full(5, 2.0)  # threshold 0.6 N
    reaction = np.array([0.59, 0.6, 0.6000001, -0.61, 2.0])
    states = np.full(5, NodeState.STUCK)
    new = next_states(states, reaction, lengths, np.ones(5), LAW, 0.5)
    assert new.tolist() == [
        NodeState.STUCK,
        NodeState.STUCK,
        NodeState.SLIP,
        NodeState.SLIP,
        NodeState.SLIP,
    ]


def test_slip_resticks_when_relative_motion_stops_or_reverses():
    states = np.full(3, NodeState.SLIP)
    new = next_states(states, np.zeros(3), np.ones(3), np.array([0.1, 0.0, -0.2]), LAW, 0.5)
    assert new.tolist() == [NodeState.SLIP, NodeState.STUCK, NodeState.STUCK]


def test_tip_node_released_above_the_tip_threshold_and_frozen_nodes_keep_state():
    states = np.array([NodeState.TIP, NodeState.TIP, NodeState.STUCK])
    new = next_states(
        states,
        np.array([0.49, 0.51, 5.0]),
        np.ones(3),
        np.ones(3),
        LAW,
        0.5,
        frozen=np.array([False, False, True]),
    )
    assert new.tolist() == [NodeState.TIP, NodeState.SLIP, NodeState.STUCK]


def test_friction_lengths_are_half_neighbour_distances_capped():
    a = np.array([10.0, 2.0, 6.0])  # unsorted on purpose; depth 12
    got = friction_lengths(a, 12.0, cap=100.0)
    # sorted 2, 6, 10 with ends 0 and 12: shares (6-0)/2, (10-2)/2, (12-6)/2
    np.testing.assert_allclose(got, [3.0, 3.0, 4.0])
    assert got.sum() == pytest.approx(10.0)
    np.testing.assert_allclose(friction_lengths(a, 12.0, cap=3.5), [3.0, 3.0, 3.5])
    assert friction_lengths(np.zeros(0), 5.0, 1.0).size == 0


def test_law_validation():
    with pytest.raises(ValueError, match="must not exceed"):
        StickSlipLaw(static_N_per_mm=0.1, kinetic_N_per_mm=0.2)
    with pytest.raises(ValueError, match="puncture_N"):
        StickSlipLaw(puncture_N=-1.0)


@pytest.mark.parametrize(
    ("yaw", "pitch", "expected"),
    [
        (0.0, 0.0, [0.0, -1.0, 0.0]),
        (90.0, 0.0, [1.0, 0.0, 0.0]),
        (0.0, 90.0, [0.0, 0.0, 1.0]),
        (30.0, 0.0, [0.5, -np.sqrt(3) / 2, 0.0]),
        (0.0, -30.0, [0.0, -np.sqrt(3) / 2, -0.5]),
    ],
)
def test_heading_convention(yaw, pitch, expected):
    np.testing.assert_allclose(direction_from_angles(yaw, pitch), expected, atol=1e-15)


def test_angles_round_trip_and_frame_is_orthonormal(rng):
    for _ in range(20):
        yaw, pitch = rng.uniform(-80, 80), rng.uniform(-80, 80)
        v = direction_from_angles(yaw, pitch)
        assert np.linalg.norm(v) == pytest.approx(1.0)
        y2, p2 = angles_from_direction(3.0 * v)
        assert (y2, p2) == pytest.approx((yaw, pitch), abs=1e-10)
        R = orthonormal_frame(v)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(R[0], v, atol=1e-15)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_pose_geometry():
    pose = NeedlePose.from_angles([45.0, 70.0, 30.0], 0.0, 0.0, 55.0)
    np.testing.assert_allclose(pose.tip, [45.0, 15.0, 30.0])
    # distances to the segment: beside, beyond the tip, behind the entry
    pts = np.array([[48.0, 40.0, 34.0], [45.0, 10.0, 30.0], [45.0, 72.0, 30.0]])
    np.testing.assert_allclose(pose.distance_to_segment(pts), [5.0, 5.0, 2.0])
    with pytest.raises(ValueError, match="depth_mm"):
        NeedlePose.from_angles([0, 0, 0], 0, 0, -1.0)
