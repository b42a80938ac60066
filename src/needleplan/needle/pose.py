"""Needle geometry: insertion point, heading (yaw, pitch) and depth.

Heading convention (documented in docs/physics.md)::

    v = (sin(yaw) cos(pitch), -cos(yaw) cos(pitch), sin(pitch))

so yaw = pitch = 0 points along -y (into the tissue through the front face y = y_max), positive
yaw turns the needle toward +x and positive pitch toward +z. Angles in degrees, lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.errors import InputError

Array = NDArray[np.float64]


def direction_from_angles(yaw_deg: float, pitch_deg: float) -> Array:
    """Unit heading (3,) from yaw and pitch in degrees."""
    yaw, pitch = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    return np.array([np.sin(yaw) * np.cos(pitch), -np.cos(yaw) * np.cos(pitch), np.sin(pitch)])


def angles_from_direction(direction: ArrayLike) -> tuple[float, float]:
    """Yaw and pitch (degrees) of a heading (3,); the inverse of ``direction_from_angles``."""
    v = np.asarray(direction, dtype=np.float64)
    norm = np.linalg.norm(v)
    if not np.isfinite(norm) or norm == 0:
        raise InputError(f"needle direction must be a non-zero finite vector, got {v.tolist()}")
    v = v / norm
    pitch = np.arcsin(np.clip(v[2], -1.0, 1.0))
    yaw = np.arctan2(v[0], -v[1])
    return float(np.rad2deg(yaw)), float(np.rad2deg(pitch))


def orthonormal_frame(direction: ArrayLike) -> Array:
    """Rows (v, n1, n2) (3, 3): the unit axis and two unit normals, right-handed."""
    v = np.asarray(direction, dtype=np.float64)
    v = v / np.linalg.norm(v)
    helper = np.eye(3)[int(np.argmin(np.abs(v)))]
    n1 = np.cross(v, helper)
    n1 /= np.linalg.norm(n1)
    n2 = np.cross(v, n1)
    return np.stack([v, n1, n2])


@dataclass(frozen=True)
class Needle:
    """A rigid straight needle; diameter and length are metadata (18 gauge by default), mm."""

    diameter_mm: float = 1.27
    length_mm: float = 200.0


@dataclass(frozen=True, eq=False)
class NeedlePose:
    """Where and how deep the needle goes.

    Parameters
    ----------
    insertion_point : (3,) mm
        Point on the tissue surface where the needle enters.
    direction : (3,)
        Heading; normalized on construction.
    depth_mm : float
        Final distance from the insertion point to the tip along the heading.
    """

    insertion_point: Array
    direction: Array
    depth_mm: float

    def __post_init__(self) -> None:
        p = np.array(self.insertion_point, dtype=np.float64).reshape(-1)
        v = np.array(self.direction, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InputError(f"insertion_point must be 3 finite numbers (mm), got {p.tolist()}")
        if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
            raise InputError(f"direction must be a non-zero 3-vector, got {v.tolist()}")
        if not (np.isfinite(self.depth_mm) and self.depth_mm > 0):
            raise InputError(f"depth_mm must be > 0, got {self.depth_mm!r}")
        p.setflags(write=False)
        v = v / np.linalg.norm(v)
        v.setflags(write=False)
        object.__setattr__(self, "insertion_point", p)
        object.__setattr__(self, "direction", v)
        object.__setattr__(self, "depth_mm", float(self.depth_mm))

    def __setstate__(self, state: dict) -> None:
        """Unpickle with the arrays read-only again."""
        for key, value in state.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, key, value)

    @classmethod
    def from_angles(
        cls, insertion_point: ArrayLike, yaw_deg: float, pitch_deg: float, depth_mm: float
    ) -> NeedlePose:
        """Pose from yaw and pitch in degrees (see the module docstring for the convention)."""
        return cls(
            np.asarray(insertion_point, float), direction_from_angles(yaw_deg, pitch_deg), depth_mm
        )

    @property
    def yaw_deg(self) -> float:
        """Yaw in degrees, positive toward +x."""
        return angles_from_direction(self.direction)[0]

    @property
    def pitch_deg(self) -> float:
        """Pitch in degrees, positive toward +z."""
        return angles_from_direction(self.direction)[1]

    @property
    def tip(self) -> Array:
        """Tip position (3,) mm at full depth."""
        return self.insertion_point + self.depth_mm * self.direction

    def point_at(self, depth_mm: float | Array) -> Array:
        """Point(s) on the needle axis at the given distance(s) from the insertion point, mm."""
        d = np.asarray(depth_mm, dtype=np.float64)
        return self.insertion_point + d[..., None] * self.direction

    def distance_to_segment(self, points: ArrayLike, depth_mm: float | None = None) -> Array:
        """Distance (k,) mm from points (k, 3) to the inserted segment (insertion point to tip)."""
        x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        depth = self.depth_mm if depth_mm is None else float(depth_mm)
        s = np.clip((x - self.insertion_point) @ self.direction, 0.0, depth)
        return np.linalg.norm(x - self.point_at(s), axis=1)

    def to_dict(self) -> dict[str, object]:
        """JSON-ready description."""
        return {
            "insertion_point": self.insertion_point.tolist(),
            "direction": self.direction.tolist(),
            "yaw_deg": self.yaw_deg,
            "pitch_deg": self.pitch_deg,
            "depth_mm": self.depth_mm,
            "tip": self.tip.tolist(),
        }
