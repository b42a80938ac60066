"""Results output: ParaView time series (VTU + PVD), PNG figures and JSON files.

All files are written atomically (temporary file beside the target, then :func:`os.replace`).

Names are imported on first use.
"""

from typing import TYPE_CHECKING

from needleplan._lazy import lazy_exports

if TYPE_CHECKING:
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

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "plot_error_history": "needleplan.output.figures",
        "plot_force_depth": "needleplan.output.figures",
        "plot_iterations_3d": "needleplan.output.figures",
        "plot_iterations_projections": "needleplan.output.figures",
        "plot_target_grid": "needleplan.output.figures",
        "read_json": "needleplan.output.jsonio",
        "to_jsonable": "needleplan.output.jsonio",
        "write_json": "needleplan.output.jsonio",
        "Frame": "needleplan.output.timeseries",
        "TimeSeriesWriter": "needleplan.output.timeseries",
        "read_pvd": "needleplan.output.timeseries",
        "write_pvd": "needleplan.output.timeseries",
    },
)
