"""VTK XML image data (.vti) for regular grids (dose grids), readable by ParaView.

Point data at the voxel centres: ``Origin`` is the first centre, ``Spacing`` the voxel size
(mm). Arrays are written as base64-encoded binary with a UInt64 byte-count header, x varying
fastest (VTK's order). Written atomically.
"""

from __future__ import annotations

import base64
import os
from collections.abc import Mapping
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
from numpy.typing import NDArray

from needleplan.output.atomic import atomic_path

_TYPES = {
    np.dtype(np.float32): "Float32",
    np.dtype(np.float64): "Float64",
    np.dtype(np.uint8): "UInt8",
    np.dtype(np.int32): "Int32",
}


def _encode(a: NDArray) -> str:
    raw = np.ascontiguousarray(a.ravel(order="F")).astype(a.dtype.newbyteorder("<")).tobytes()
    return base64.b64encode(np.uint64(len(raw)).astype("<u8").tobytes() + raw).decode("ascii")


def write_vti(
    path: str | os.PathLike[str],
    origin_mm: tuple[float, float, float],
    spacing_mm: float,
    arrays: Mapping[str, NDArray],
) -> Path:
    """Write point arrays of shape (nx, ny, nz) (index order x, y, z) as a .vti file.

    Booleans are stored as UInt8; other dtypes must be float32/64, uint8 or int32.
    """
    if not arrays:
        raise ValueError("write_vti needs at least one array")
    shapes = {tuple(a.shape) for a in arrays.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 3:
        raise ValueError(f"all arrays must share one 3D shape, got {sorted(shapes)}")
    nx, ny, nz = next(iter(shapes))
    o = " ".join(repr(float(v)) for v in origin_mm)
    s = repr(float(spacing_mm))
    parts = [
        '<?xml version="1.0"?>',
        '<VTKFile type="ImageData" version="1.0" byte_order="LittleEndian" header_type="UInt64">',
        f'<ImageData WholeExtent="0 {nx - 1} 0 {ny - 1} 0 {nz - 1}" Origin="{o}" '
        f'Spacing="{s} {s} {s}">',
        f'<Piece Extent="0 {nx - 1} 0 {ny - 1} 0 {nz - 1}">',
        "<PointData>",
    ]
    for name, arr in arrays.items():
        a = np.asarray(arr)
        if a.dtype == np.bool_:
            a = a.astype(np.uint8)
        if a.dtype not in _TYPES:
            raise ValueError(f"array {name!r}: unsupported dtype {a.dtype}")
        parts.append(
            f'<DataArray type="{_TYPES[a.dtype]}" Name={quoteattr(name)} format="binary">'
            f"{_encode(a)}</DataArray>"
        )
    parts += ["</PointData>", "</Piece>", "</ImageData>", "</VTKFile>", ""]
    target = Path(path)
    with atomic_path(target) as tmp:
        tmp.write_text("\n".join(parts), encoding="ascii")
    return target


def read_vti(path: str | os.PathLike[str]) -> dict[str, object]:
    """Read a file written by :func:`write_vti`: origin, spacing and arrays (x, y, z order)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(path).getroot()
    img = root.find("ImageData")
    ext = [int(v) for v in img.get("WholeExtent").split()]
    shape = (ext[1] + 1, ext[3] + 1, ext[5] + 1)
    inv = {v: k for k, v in _TYPES.items()}
    arrays = {}
    for da in img.iter("DataArray"):
        raw = base64.b64decode(da.text.strip())
        n = int(np.frombuffer(raw[:8], "<u8")[0])
        dt = inv[da.get("type")].newbyteorder("<")
        arrays[da.get("Name")] = np.frombuffer(raw[8 : 8 + n], dt).reshape(shape, order="F")
    return {
        "origin_mm": tuple(float(v) for v in img.get("Origin").split()),
        "spacing_mm": float(img.get("Spacing").split()[0]),
        "arrays": arrays,
    }
