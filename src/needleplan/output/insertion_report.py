"""Files of one simulated insertion: result.json, a ParaView time series and a force plot.

``result.json`` fields (units in the names):

- ``targets_initial``, ``targets_final``: lists of [x, y, z] mm (undeformed / after insertion)
- ``target_errors_mm``: distance of each displaced target to the needle segment
- ``error_mm``: their sum (the paper's error)
- ``needle``: ``insertion_point`` [mm], ``direction`` (unit), ``yaw_deg``, ``pitch_deg``,
  ``depth_mm``, ``tip`` [mm], ``diameter_mm``, ``length_mm``
- ``puncture_depth_mm``: tip depth at which the front surface was punctured
- ``max_force_N``: largest axial needle force
- ``steps``: one entry per needle step with ``depth_mm`` (tip depth), ``axial_force_N`` (force of
  the needle on the tissue along the needle axis), ``n_stuck``, ``n_slipping``, ``tip_node``,
  ``newton_iterations``, ``state_iterations`` (solve/state-update passes), ``relocated_node``
  and ``relocation_min_dihedral_deg`` (smallest dihedral angle of the elements around it)
- ``mesh``: ``n_nodes``, ``n_elements``; ``wall_time_s``; ``scenario`` (the validated input);
  ``needleplan_version``
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from needleplan.insertion import InsertionResult
from needleplan.mesh.tetmesh import TetMesh
from needleplan.needle.pose import Needle
from needleplan.output.figures import plot_force_depth
from needleplan.output.jsonio import write_json
from needleplan.output.timeseries import Frame, TimeSeriesWriter


def result_dict(
    result: InsertionResult,
    needle: Needle | None = None,
    mesh: TetMesh | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON-ready summary of an insertion (see the module docstring for the fields)."""
    from needleplan import __version__

    needle_info: dict[str, Any] = result.pose.to_dict()
    if needle is not None:
        needle_info.update(diameter_mm=needle.diameter_mm, length_mm=needle.length_mm)
    out: dict[str, Any] = {
        "needleplan_version": __version__,
        "targets_initial": result.targets_initial.tolist(),
        "targets_final": result.targets_final.tolist(),
        "target_errors_mm": result.target_errors_mm.tolist(),
        "error_mm": result.error_mm,
        "needle": needle_info,
        "puncture_depth_mm": result.puncture_depth_mm,
        "max_force_N": result.max_force_N,
        "newton_iterations": result.newton_iterations,
        "steps": [
            {
                "depth_mm": s.depth_mm,
                "axial_force_N": s.axial_force_N,
                "n_stuck": s.n_stuck,
                "n_slipping": s.n_slipping,
                "tip_node": s.tip_node,
                "newton_iterations": s.newton_iterations,
                "state_iterations": s.state_iterations,
                "relocated_node": s.relocated_node,
                "relocation_min_dihedral_deg": s.relocation_min_dihedral_deg,
            }
            for s in result.steps
        ],
    }
    if mesh is not None:
        out["mesh"] = {"n_nodes": mesh.n_nodes, "n_elements": mesh.n_elements}
    out.update(extra or {})
    return out


def _von_mises(stress: np.ndarray) -> np.ndarray:
    dev = stress - np.trace(stress, axis1=1, axis2=2)[:, None, None] * np.eye(3) / 3.0
    return np.sqrt(1.5 * np.einsum("mij,mij->m", dev, dev))


def write_time_series(result: InsertionResult, mesh: TetMesh, directory: Path) -> Path:
    """One VTU per step (deformed mesh with fields) and the needle polyline, plus PVD indexes."""
    if not result.frames:
        raise ValueError("the result has no frames: run with InsertionSettings(keep_frames=True)")
    with TimeSeriesWriter(directory, name="insertion") as writer:
        for fr in result.frames:
            entry = result.pose.insertion_point
            tip = fr.tip if fr.depth_mm > 0 else entry
            writer.add(
                Frame(
                    time=fr.depth_mm,
                    points=fr.reference_nodes + fr.displacement,
                    cells=mesh.tets,
                    point_data={
                        "displacement_mm": fr.displacement,
                        "reference_position_mm": fr.reference_nodes,
                        "node_state": fr.node_state.astype(np.int32),
                    },
                    cell_data={
                        "region": mesh.regions.astype(np.int32),
                        "cauchy_stress_MPa": fr.stress,
                        "von_mises_MPa": _von_mises(fr.stress),
                    },
                    lines=np.array([entry, tip]),
                )
            )
        return writer.pvd_path


def write_insertion_outputs(
    result: InsertionResult,
    directory: Path,
    *,
    mesh: TetMesh,
    needle: Needle | None = None,
    time_series: bool = True,
    force_plot: bool = True,
    extra: dict[str, Any] | None = None,
) -> list[Path]:
    """Write result.json, the time series and force_depth.png into ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = [write_json(directory / "result.json", result_dict(result, needle, mesh, extra))]
    if time_series and result.frames:
        written.append(write_time_series(result, mesh, directory))
    if force_plot:
        depth = [0.0] + [s.depth_mm for s in result.steps]
        force = [0.0] + [s.axial_force_N for s in result.steps]
        events = {}
        if result.puncture_depth_mm is not None:
            events["puncture"] = result.puncture_depth_mm
        written.append(
            plot_force_depth(
                depth,
                force,
                directory / "force_depth.png",
                title="Needle insertion force",
                annotations=events,
            )
        )
    return written
