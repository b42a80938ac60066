"""Results output: ParaView time series (VTU + PVD), PNG figures and JSON files.

All files are written atomically (temporary file beside the target, then :func:`os.replace`).
"""

from needleplan.output.figures import (
    plot_error_history,
    plot_force_depth,
    plot_iterations_3d,
    plot_iterations_projections,
    plot_target_grid,
)
from needleplan.output.jsonio import read_json, to_jsonable, write_json
from needleplan.output.timeseries import Frame, TimeSeriesWriter, read_pvd, write_pvd

__all__ = [
    "Frame",
    "TimeSeriesWriter",
    "plot_error_history",
    "plot_force_depth",
    "plot_iterations_3d",
    "plot_iterations_projections",
    "plot_target_grid",
    "read_json",
    "read_pvd",
    "to_jsonable",
    "write_json",
    "write_pvd",
]
