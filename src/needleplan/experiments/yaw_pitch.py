"""Which axes do the paper's yaw and pitch turn about? A consistency check of Tables II and III.

The paper defines its heading by "pitch and yaw angles" between a global frame Oxyz and a
needle frame (Fig. 2) but never says about which axes they turn. Our convention
(:func:`needleplan.needle.pose.direction_from_angles`) reads yaw as a turn in the horizontal
x-y plane and pitch as the elevation toward z. This module checks the readings against the
paper's own numbers for set 5:

- Table III: the optimum enters at (43.1, 70, 25.9) mm with (yaw, pitch) = (7.84, -2.97) deg
  and depth 59.0 mm; the targets are (45, y, 30) mm at y = 15, 25, 35;
- Table II: the first-iteration error (needle along the undeformed target line) is 7.5 mm, and
  the last-iteration error 0.8 mm.

The estimate. At the converged plan the displaced targets lie (within the 0.8 mm last error) on
the planned line, the distal one at the tip (eq. 14). If the tissue moves the targets about as
much in the first insertion as in the last (the two needles are a few mm and degrees apart),
the first-iteration displaced targets are near the same points, so the first-iteration error is
about the sum of the distances from these points to the first needle segment (from (45, 70, 30)
to the distal target at depth 55 mm). The points: the planned tip for the distal target, and
where the planned line crosses each other target's own plane y = y_i (their axial motion does
not matter much: the two lines are nearly parallel). :func:`implied_first_error` computes this;
on a pose-independent (rigid-shift) tissue model it is exact (tested), on our own nine
reproduced sets it comes out 1.0-1.5 times the simulated first error (``python -m
needleplan.experiments.yaw_pitch docs/reproduction/reproduce.json``).

Result: read our way, the paper's Table III line implies a first error of about 24 mm, 3.3 times
its Table II value; read with yaw as a turn in the vertical y-z plane (toward +z) and pitch as a
turn in the horizontal x-y plane (toward -x for positive pitch), it implies 8.2 mm, within 10 %
of 7.5 mm. Of the eight sign and axis readings only that one is consistent.

Run ``python -m needleplan.experiments.yaw_pitch [reproduce.json]`` for the table.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.needle.pose import NeedlePose

Array = NDArray[np.float64]

#: [paper] Table III (set 5) and Table II (set 5 first-iteration error).
PAPER_SET5 = {
    "targets_mm": [[45.0, 15.0, 30.0], [45.0, 25.0, 30.0], [45.0, 35.0, 30.0]],
    "insertion_point_mm": [43.1, 70.0, 25.9],
    "yaw_deg": 7.84,
    "pitch_deg": -2.97,
    "depth_mm": 59.0,
    "first_error_mm": 7.5,
    "last_error_mm": 0.8,
}


@dataclass(frozen=True)
class Reading:
    """One reading of (yaw, pitch): which plane each angle turns in, and toward which side.

    ``yaw_plane`` is ``"x-y"`` (horizontal, yaw toward ``yaw_sign`` x) or ``"y-z"`` (vertical,
    yaw toward ``yaw_sign`` z); pitch turns in the other plane toward ``pitch_sign`` of the
    remaining axis. Zero angles give -y (into the tissue from the front face y = 70).
    """

    yaw_plane: str
    yaw_sign: int
    pitch_sign: int

    @property
    def name(self) -> str:
        """Short description, e.g. ``yaw x-y (+x), pitch (+z)``."""
        ya, pa = ("x", "z") if self.yaw_plane == "x-y" else ("z", "x")
        s = {1: "+", -1: "-"}
        return (
            f"yaw in {self.yaw_plane} toward {s[self.yaw_sign]}{ya}, "
            f"pitch toward {s[self.pitch_sign]}{pa}"
        )

    def direction(self, yaw_deg: float, pitch_deg: float) -> Array:
        """Unit needle direction (3,) for (yaw, pitch) in degrees under this reading."""
        y, p = np.radians(yaw_deg), np.radians(pitch_deg)
        if self.yaw_plane == "x-y":
            v = [
                self.yaw_sign * np.sin(y) * np.cos(p),
                -np.cos(y) * np.cos(p),
                self.pitch_sign * np.sin(p),
            ]
        elif self.yaw_plane == "y-z":
            v = [
                self.pitch_sign * np.sin(p) * np.cos(y),
                -np.cos(y) * np.cos(p),
                self.yaw_sign * np.sin(y),
            ]
        else:
            raise ValueError(f"yaw_plane must be 'x-y' or 'y-z', got {self.yaw_plane!r}")
        return np.asarray(v, dtype=np.float64)

    def angles(self, direction: ArrayLike) -> tuple[float, float]:
        """(yaw, pitch) in degrees of a direction (3,) into the tissue under this reading."""
        v = np.asarray(direction, dtype=np.float64)
        v = v / np.linalg.norm(v)
        if self.yaw_plane == "x-y":
            yaw = np.arctan2(self.yaw_sign * v[0], -v[1])
            pitch = np.arcsin(np.clip(self.pitch_sign * v[2], -1.0, 1.0))
        else:
            yaw = np.arcsin(np.clip(self.yaw_sign * v[2], -1.0, 1.0))
            pitch = np.arctan2(self.pitch_sign * v[0], -v[1])
        return float(np.degrees(yaw)), float(np.degrees(pitch))


#: Our convention (``direction_from_angles``): yaw toward +x in x-y, pitch toward +z.
OURS = Reading("x-y", 1, 1)
#: The one reading consistent with the paper's Tables II and III (:func:`check_readings`):
#: yaw turns in the vertical y-z plane toward +z, pitch in the x-y plane toward -x.
PAPER_READING = Reading("y-z", 1, -1)
#: The eight readings: two planes for yaw, two signs each for yaw and pitch.
READINGS: tuple[Reading, ...] = tuple(
    Reading(plane, ys, ps) for plane in ("x-y", "y-z") for ys in (1, -1) for ps in (1, -1)
)


def implied_first_error(
    insertion_point: ArrayLike,
    direction: ArrayLike,
    depth_mm: float,
    targets: ArrayLike,
    first_pose: NeedlePose,
) -> float:
    """First-iteration error (mm) implied by a converged plan (module docstring).

    Parameters
    ----------
    insertion_point : (3,) mm, the plan's entry
    direction : (3,) the plan's unit direction
    depth_mm : the plan's depth
    targets : (k, 3) mm, undeformed targets, the distal one last
    first_pose : the first (un-optimized) needle

    Returns
    -------
    float
        Sum over targets of the distance (mm) from the plan's tip (distal target) or the
        plan's line at the target's plane y = y_i (the others) to the first needle segment.
    """
    p = np.asarray(insertion_point, dtype=np.float64)
    v = np.asarray(direction, dtype=np.float64)
    v = v / np.linalg.norm(v)
    t = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    if abs(v[1]) < 1e-9:
        raise ValueError("the plan's line is parallel to the target planes y = const")
    along = (t[:-1, 1] - p[1]) / v[1]
    points = np.vstack([p + along[:, None] * v, p + depth_mm * v])
    return float(first_pose.distance_to_segment(points).sum())


def paper_first_pose(targets: ArrayLike, front_y_mm: float = 70.0) -> NeedlePose:
    """Step 1 for targets on a line parallel to y: along -y from the front face to the distal."""
    t = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    entry = np.array([t[-1, 0], front_y_mm, t[-1, 2]])
    return NeedlePose(entry, np.array([0.0, -1.0, 0.0]), front_y_mm - float(t[:, 1].min()))


def check_readings(paper: dict[str, object] | None = None) -> list[dict[str, object]]:
    """The paper's set-5 first error implied by Table III under each of :data:`READINGS`.

    Returns one row per reading: ``reading`` (its name), ``ours`` (whether it is our
    convention), ``direction``, ``implied_first_error_mm``, ``ratio`` (implied / the paper's
    Table II value). The targets are taken distal last (the paper lists them y = 15 first).
    """
    d = PAPER_SET5 if paper is None else paper
    targets = np.asarray(d["targets_mm"], dtype=np.float64)
    targets = targets[np.argsort(-targets[:, 1])]  # proximal (y = 35) first, distal last
    first = paper_first_pose(targets)
    rows = []
    for r in READINGS:
        v = r.direction(float(d["yaw_deg"]), float(d["pitch_deg"]))
        e = implied_first_error(d["insertion_point_mm"], v, float(d["depth_mm"]), targets, first)
        rows.append(
            {
                "reading": r.name,
                "ours": r == OURS,
                "direction": v.tolist(),
                "implied_first_error_mm": e,
                "ratio": e / float(d["first_error_mm"]),
            }
        )
    return rows


def check_own_sets(reproduce: dict[str, object]) -> list[dict[str, float]]:
    """The estimate on our own reproduced sets (our convention, known): implied vs simulated.

    ``reproduce`` is the content of ``reproduce.json``; returns per set ``set``,
    ``first_error_mm`` (simulated), ``implied_first_error_mm`` and their ``ratio``.
    """
    from needleplan.needle.pose import direction_from_angles

    rows = []
    for s in reproduce["sets"]:  # type: ignore[union-attr]
        first = s["history"][0]
        pose = NeedlePose(
            np.asarray(first["insertion_point"]),
            np.asarray(first["direction"]),
            first["depth_mm"],
        )
        v = direction_from_angles(s["yaw_deg"], s["pitch_deg"])
        e = implied_first_error(s["insertion_point"], v, s["depth_mm"], s["targets"], pose)
        rows.append(
            {
                "set": s["set"],
                "first_error_mm": s["first_error_mm"],
                "implied_first_error_mm": e,
                "ratio": e / s["first_error_mm"],
            }
        )
    return rows


def markdown(reproduce: dict[str, object] | None = None) -> str:
    """The check as a markdown report (the readings table, and our own sets if given)."""
    lines = [
        "# Which axes do the paper's yaw and pitch turn about?",
        "",
        "The paper's set-5 optimum (Table III: entry (43.1, 70, 25.9) mm, yaw 7.84 deg, pitch "
        "-2.97 deg, depth 59.0 mm) implies a first-iteration error (needle along the undeformed "
        "target line) under each reading of the angles; Table II gives 7.5 mm. Method: "
        "`needleplan.experiments.yaw_pitch` (module docstring).",
        "",
        "| reading | direction | implied first error mm | / paper's 7.5 mm |",
        "|---|---|---|---|",
    ]
    for r in check_readings():
        tag = " (ours)" if r["ours"] else ""
        v = ", ".join(f"{c + 0.0:.3f}" for c in r["direction"])  # type: ignore[union-attr]
        lines.append(
            f"| {r['reading']}{tag} | ({v}) "
            f"| {r['implied_first_error_mm']:.1f} | {r['ratio']:.2f} |"
        )
    if reproduce is not None and reproduce.get("sets"):
        lines += [
            "",
            "The same estimate on our own reproduced sets, where the convention is known "
            "(our plan's line against our simulated first error):",
            "",
            "| Set | simulated first error mm | implied mm | ratio |",
            "|---|---|---|---|",
        ]
        for r in check_own_sets(reproduce):
            lines.append(
                f"| {r['set']} | {r['first_error_mm']:.2f} | {r['implied_first_error_mm']:.2f} "
                f"| {r['ratio']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:  # pragma: no cover - thin script wrapper
    """Print the check; an optional argument names a reproduce.json for the own-sets table."""
    args = sys.argv[1:] if argv is None else argv
    data = json.loads(Path(args[0]).read_text(encoding="utf-8")) if args else None
    print(markdown(data), end="")


if __name__ == "__main__":  # pragma: no cover
    main()
