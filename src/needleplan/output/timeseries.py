"""ParaView time series: one compressed binary VTU file per frame plus a PVD index.

A series named ``insertion`` in directory ``DIR`` consists of

- ``DIR/insertion_0000.vtu``, ``DIR/insertion_0001.vtu``, ...: the (deformed) tet mesh of each
  frame with its point and cell fields (zlib-compressed binary, written with meshio);
- ``DIR/insertion.pvd``: the index, one ``<DataSet timestep=... file=...>`` per frame;
- ``DIR/insertion_needle_0000.vtu``, ... and ``DIR/insertion_needle.pvd``: the needle polyline
  of the frames that have one.

Every file is written atomically (into a temporary file beside the target, then moved into
place with :func:`os.replace`), and a frame is fully validated before anything is written, so a
rejected or failed frame leaves no new file behind. The PVD indexes are rewritten after each
frame (so an interrupted run still opens in ParaView) and on :meth:`TimeSeriesWriter.close`.

Fields of shape (n, 3, 3) or (m, 3, 3) are stored as 9-component arrays (row-major), which
ParaView shows as tensors. Boolean fields are stored as ``UInt8``, floating fields as
``Float64``.

ParaView orders the datasets of a PVD by ``timestep``; the writer therefore requires strictly
increasing frame times by default (with needle tip depth as time, a retraction or re-insertion
would otherwise be replayed in depth order, not in the order it happened).

Units: mm for coordinates; field values are stored as given.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import meshio
import numpy as np
from numpy.typing import ArrayLike, NDArray

from needleplan.output.atomic import atomic_path, remove_quietly, temporary_path_beside

logger = logging.getLogger(__name__)

__all__ = ["Frame", "TimeSeriesWriter", "read_pvd", "write_pvd"]


@dataclass
class Frame:
    """One step of a time series.

    Attributes
    ----------
    time : float
        Time value of the frame in the PVD index (for needle insertion: tip depth, mm).
    points : array_like, shape (n, 3)
        Current (deformed) node coordinates, mm.
    cells : array_like of int, shape (m, 4)
        Node indices of the linear tets (0-based).
    point_data : dict of str to array_like
        Node fields, each (n,), (n, k) or (n, 3, 3).
    cell_data : dict of str to array_like
        Element fields, each (m,), (m, k) or (m, 3, 3) (tensors are written as 9 components).
    lines : array_like, shape (p, 3), optional
        Needle polyline, p >= 2 points from the insertion point to the tip, mm. Written to the
        needle VTU of this frame as p - 1 ``line`` cells joining consecutive points.
    line_point_data : dict of str to array_like, optional
        Fields on the polyline points, each (p,), (p, k) or (p, 3, 3). Requires ``lines``.
    """

    time: float
    points: ArrayLike
    cells: ArrayLike
    point_data: dict[str, ArrayLike] = field(default_factory=dict)
    cell_data: dict[str, ArrayLike] = field(default_factory=dict)
    lines: ArrayLike | None = None
    line_point_data: dict[str, ArrayLike] | None = None


# ---------------------------------------------------------------------------------------- PVD
def write_pvd(
    path: str | os.PathLike[str], entries: Iterable[tuple[float, str | os.PathLike[str]]]
) -> Path:
    """Write a ParaView PVD collection index atomically.

    Parameters
    ----------
    path : str or path-like
        Target ``.pvd`` file. Its parent directory is created if missing.
    entries : iterable of (float, str or path-like)
        ``(time, filename)`` pairs in the order they are listed; filenames are written as
        given (normally relative to the directory of the PVD, which is how ParaView resolves
        them) with ``/`` as separator.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    ValueError
        If a time is not a finite number or a filename is empty.
    """
    target = Path(path)
    rows: list[tuple[str, str]] = []
    for i, (time, fname) in enumerate(entries):
        try:
            t = float(time)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"PVD entry {i}: time {time!r} is not a number") from exc
        if not math.isfinite(t):
            raise ValueError(f"PVD entry {i}: time must be finite, got {t}")
        name = Path(fname).as_posix() if isinstance(fname, os.PathLike) else str(fname)
        if not name or name == ".":
            raise ValueError(f"PVD entry {i}: empty file name")
        rows.append((repr(t), name.replace(os.sep, "/")))

    root = ET.Element(
        "VTKFile",
        type="Collection",
        version="0.1",
        byte_order="LittleEndian" if sys.byteorder == "little" else "BigEndian",
    )
    coll = ET.SubElement(root, "Collection")
    for t_str, name in rows:
        ET.SubElement(coll, "DataSet", timestep=t_str, group="", part="0", file=name)
    ET.indent(root, space="  ")
    data = ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"

    with atomic_path(target) as tmp:
        tmp.write_bytes(data)
    return target


def read_pvd(path: str | os.PathLike[str]) -> list[tuple[float, str]]:
    """Read the ``(time, filename)`` entries of a PVD collection index.

    Parameters
    ----------
    path : str or path-like
        The ``.pvd`` file.

    Returns
    -------
    list of (float, str)
        Entries in file order; filenames as written (relative to the PVD's directory).

    Raises
    ------
    ValueError
        If the file is not a VTK collection or an entry lacks ``timestep`` or ``file``.
    """
    p = Path(path)
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"{p}: not a valid XML file: {exc}") from exc
    if root.tag != "VTKFile" or root.get("type") != "Collection":
        raise ValueError(f"{p}: not a VTK Collection (PVD) file")
    out: list[tuple[float, str]] = []
    for i, ds in enumerate(root.iter("DataSet")):
        t, f = ds.get("timestep"), ds.get("file")
        if t is None or f is None:
            raise ValueError(f"{p}: DataSet {i} lacks the 'timestep' or 'file' attribute")
        try:
            out.append((float(t), f))
        except ValueError as exc:
            raise ValueError(f"{p}: DataSet {i} has a non-numeric timestep {t!r}") from exc
    return out


# --------------------------------------------------------------------------------- validation
def _coords(values: ArrayLike, what: str) -> NDArray[np.float64]:
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be numeric coordinates: {exc}") from exc
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{what} must have shape (n, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
        raise ValueError(f"{what} contain non-finite coordinates at rows {bad[:8].tolist()}")
    return np.ascontiguousarray(a)


def _cells(values: ArrayLike, n_points: int) -> NDArray[np.int64]:
    a = np.asarray(values)
    if a.ndim != 2 or a.shape[1] != 4:
        raise ValueError(f"cells must have shape (m, 4), got {a.shape}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        if not np.issubdtype(a.dtype, np.floating) or not np.all(np.mod(a, 1) == 0):
            raise ValueError(f"cells must hold integer node indices, got dtype {a.dtype}")
    a = a.astype(np.int64)
    if a.size and (a.min() < 0 or a.max() >= n_points):
        raise ValueError(
            f"cells reference node indices in [{a.min()}, {a.max()}], "
            f"outside [0, {n_points - 1}] for {n_points} points"
        )
    return np.ascontiguousarray(a)


def _field(name: object, values: ArrayLike, n: int, what: str) -> tuple[str, NDArray[Any]]:
    """Check one field: length n, shape (n,), (n, k) or (n, 3, 3); return a VTU-ready array."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"{what} field names must be non-empty strings, got {name!r}")
    a = np.asarray(values)
    label = f"{what} field {name!r}"
    if a.dtype == np.bool_:
        a = a.astype(np.uint8)
    elif np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    elif np.issubdtype(a.dtype, np.integer):
        if a.dtype.itemsize > 8:  # pragma: no cover - no such numpy integer type today
            a = a.astype(np.int64)
    else:
        raise ValueError(f"{label} must be boolean, integer or real, got dtype {a.dtype}")
    if a.ndim == 0 or a.shape[0] != n:
        got = "a scalar" if a.ndim == 0 else f"{a.shape[0]} rows (shape {a.shape})"
        raise ValueError(f"{label} must have one value per entry ({n}), got {got}")
    if a.ndim == 3 and a.shape[1:] == (3, 3):
        a = a.reshape(n, 9)
    elif a.ndim == 2 and a.shape[1] == 1:
        a = a.reshape(n)
    elif a.ndim > 2 or (a.ndim == 2 and a.shape[1] == 0):
        raise ValueError(f"{label} must have shape (n,), (n, k) or (n, 3, 3), got {a.shape}")
    return name, np.ascontiguousarray(a)


def _fields(data: Mapping[str, ArrayLike] | None, n: int, what: str) -> dict[str, NDArray[Any]]:
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ValueError(f"{what} must be a mapping of field name to array")
    return dict(_field(k, v, n, what) for k, v in data.items())


def _frame_meshes(frame: Frame) -> tuple[float, meshio.Mesh, meshio.Mesh | None]:
    """Validate a frame and build the meshio meshes of the tets and of the needle."""
    try:
        time = float(frame.time)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"frame time {frame.time!r} is not a number") from exc
    if not math.isfinite(time):
        raise ValueError(f"frame time must be finite, got {time}")
    points = _coords(frame.points, "points")
    cells = _cells(frame.cells, len(points))
    pdata = _fields(frame.point_data, len(points), "point_data")
    cdata = _fields(frame.cell_data, len(cells), "cell_data")
    mesh = meshio.Mesh(
        points,
        [("tetra", cells)],
        point_data=pdata,
        cell_data={k: [v] for k, v in cdata.items()},
    )
    needle: meshio.Mesh | None = None
    if frame.lines is None:
        if frame.line_point_data:
            raise ValueError("line_point_data given without lines (the needle polyline)")
    else:
        lp = _coords(frame.lines, "lines (needle polyline)")
        if len(lp) < 2:
            raise ValueError(f"lines (needle polyline) needs at least 2 points, got {len(lp)}")
        lpd = _fields(frame.line_point_data, len(lp), "line_point_data")
        seg = np.column_stack([np.arange(len(lp) - 1), np.arange(1, len(lp))]).astype(np.int64)
        needle = meshio.Mesh(lp, [("line", seg)], point_data=lpd)
    return time, mesh, needle


# ------------------------------------------------------------------------------------- writer
class TimeSeriesWriter:
    """Write a ParaView time series: one zlib-compressed VTU per frame plus a PVD index.

    Parameters
    ----------
    directory : str or path-like
        Output directory, created if missing.
    name : str, default ``"insertion"``
        Base name of the files: ``<name>_0000.vtu``, ..., ``<name>.pvd`` and, for frames with a
        needle polyline, ``<name>_needle_0000.vtu``, ..., ``<name>_needle.pvd``.
    require_increasing_time : bool, default True
        Reject a frame whose time is not strictly greater than that of the previous frame
        (ParaView sorts the datasets of a PVD by time, so such a series would not replay in
        the order written). Set False to allow repeated or decreasing times.

    Notes
    -----
    Frames are numbered by the order of :meth:`add`; the needle files share the number of
    their frame, so frames without a needle leave gaps in the needle numbering. Files of the
    same names from an earlier run are overwritten; surplus ones are left in place but are not
    listed in the new PVD. Use as a context manager, or call :meth:`close` at the end.

    Examples
    --------
    >>> with TimeSeriesWriter("out") as w:  # doctest: +SKIP
    ...     w.add(Frame(time=0.0, points=nodes, cells=tets, point_data={"u": u}))
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        name: str = "insertion",
        *,
        require_increasing_time: bool = True,
    ) -> None:
        if not isinstance(name, str) or not name or "/" in name or os.sep in name:
            raise ValueError(f"name must be a non-empty file name without separators: {name!r}")
        self.directory = Path(directory)
        self.name = name
        self.require_increasing_time = require_increasing_time
        self._entries: list[tuple[float, str]] = []
        self._needle_entries: list[tuple[float, str]] = []
        self._closed = False
        self.directory.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------------ properties
    @property
    def pvd_path(self) -> Path:
        """Path of the PVD index of the tet mesh frames."""
        return self.directory / f"{self.name}.pvd"

    @property
    def needle_pvd_path(self) -> Path:
        """Path of the PVD index of the needle polylines."""
        return self.directory / f"{self.name}_needle.pvd"

    @property
    def entries(self) -> list[tuple[float, str]]:
        """``(time, filename)`` of the frames written so far (a copy)."""
        return list(self._entries)

    @property
    def needle_entries(self) -> list[tuple[float, str]]:
        """``(time, filename)`` of the needle polylines written so far (a copy)."""
        return list(self._needle_entries)

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has been called."""
        return self._closed

    def __len__(self) -> int:
        return len(self._entries)

    # ---------------------------------------------------------------------------- writing
    def add(self, frame: Frame) -> Path:
        """Validate and write one frame, then rewrite the PVD index (or indexes).

        Parameters
        ----------
        frame : Frame
            The frame to append.

        Returns
        -------
        pathlib.Path
            Path of the tet mesh VTU written.

        Raises
        ------
        ValueError
            If the frame is invalid (the message names the offending field) or its time does
            not increase; nothing is written then.
        RuntimeError
            If the writer is closed.
        OSError
            If writing fails; no new or half-written file is left behind.
        """
        if self._closed:
            raise RuntimeError(f"time series {self.pvd_path} is closed")
        time, mesh, needle = _frame_meshes(frame)
        index = len(self._entries)
        if self.require_increasing_time and self._entries and time <= self._entries[-1][0]:
            raise ValueError(
                f"frame {index}: time {time!r} does not increase (previous frame has time "
                f"{self._entries[-1][0]!r}); use a monotonic time such as the cumulative needle "
                "travel, or pass require_increasing_time=False"
            )

        fname = f"{self.name}_{index:04d}.vtu"
        targets: list[tuple[meshio.Mesh, Path]] = [(mesh, self.directory / fname)]
        nname = f"{self.name}_needle_{index:04d}.vtu"
        if needle is not None:
            targets.append((needle, self.directory / nname))

        # Write everything to temporary files first; move into place only when all succeeded.
        tmps: list[Path] = []
        try:
            for m, target in targets:
                tmp = temporary_path_beside(target)
                tmps.append(tmp)
                meshio.write(tmp, m, file_format="vtu", binary=True, compression="zlib")
            for tmp, (_, target) in zip(tmps, targets, strict=True):
                os.replace(tmp, target)
        except BaseException:
            for tmp in tmps:
                remove_quietly(tmp)
            raise

        self._entries.append((time, fname))
        if needle is not None:
            self._needle_entries.append((time, nname))
        self._write_indexes()
        logger.debug("wrote frame %d (time %g) to %s", index, time, targets[0][1])
        return targets[0][1]

    def _write_indexes(self) -> None:
        write_pvd(self.pvd_path, self._entries)
        if self._needle_entries:
            write_pvd(self.needle_pvd_path, self._needle_entries)

    def close(self) -> None:
        """Rewrite the PVD index (or indexes) and close the writer; calling again is a no-op.

        A series without frames gets an empty PVD index.
        """
        if self._closed:
            return
        self._write_indexes()
        self._closed = True
        logger.info(
            "time series %s: %d frames (%d with needle)",
            self.pvd_path,
            len(self._entries),
            len(self._needle_entries),
        )

    def __enter__(self) -> TimeSeriesWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
