"""JSON results files: conversion of numpy, dataclasses and paths, atomic writing.

The files are strict JSON (RFC 8259): non-finite floats (NaN, +inf, -inf) become ``null``, as in
JavaScript's ``JSON.stringify``, because JSON has no representation for them.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import logging
import math
import os
from collections.abc import Mapping
from pathlib import Path, PurePath
from typing import Any

import numpy as np

from needleplan.output.atomic import atomic_path

logger = logging.getLogger(__name__)

__all__ = ["read_json", "to_jsonable", "write_json"]


def _float(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _key(k: object, where: str) -> str:
    if isinstance(k, str):
        return k
    if isinstance(k, np.generic):
        k = k.item()
    if isinstance(k, bool) or k is None:
        return json.dumps(k)  # "true", "false", "null", as the json module does
    if isinstance(k, int | float):
        return repr(k) if isinstance(k, float) else str(k)
    if isinstance(k, PurePath):
        return str(k)
    if isinstance(k, enum.Enum):
        return _key(k.value, where)
    raise TypeError(f"{where}: dictionary key {k!r} of type {type(k).__name__} is not a string")


def _convert(obj: Any, where: str) -> Any:
    if obj is None or isinstance(obj, str | bool):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return _float(float(obj))
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            if obj.dtype.kind == "U" or obj.dtype == object:
                return [_convert(v, f"{where}[{i}]") for i, v in enumerate(obj.tolist())]
            raise TypeError(f"{where}: numpy array of dtype {obj.dtype} is not JSON-serialisable")
        if obj.dtype.kind == "f" and not np.all(np.isfinite(obj)):
            return _nan_to_none(obj.tolist())
        return obj.tolist()
    if isinstance(obj, np.generic):
        if isinstance(obj, np.complexfloating):
            raise TypeError(f"{where}: complex value {obj!r} is not JSON-serialisable")
        return _convert(obj.item(), where)
    if isinstance(obj, enum.Enum):
        return _convert(obj.value, where)
    if isinstance(obj, PurePath):
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {
            f.name: _convert(getattr(obj, f.name), f"{where}.{f.name}")
            for f in dataclasses.fields(obj)
        }
    if isinstance(obj, Mapping):
        return {_key(k, where): _convert(v, f"{where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_convert(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, set | frozenset):
        items = [_convert(v, f"{where}{{}}") for v in obj]
        try:
            return sorted(items)
        except TypeError:
            return items
    raise TypeError(f"{where}: object of type {type(obj).__name__} is not JSON-serialisable")


def _nan_to_none(x: Any) -> Any:
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def to_jsonable(obj: Any) -> Any:
    """Convert an object tree to plain JSON types.

    Parameters
    ----------
    obj : object
        Nested combination of ``None``, ``bool``, ``int``, ``float``, ``str``, dataclass
        instances (converted field by field to dicts), mappings (keys converted to strings as
        the :mod:`json` module does), lists, tuples, sets (sorted when possible), numpy arrays
        (nested lists) and scalars, :class:`pathlib.Path` (string) and :class:`enum.Enum`
        (its value).

    Returns
    -------
    object
        The same tree made of ``dict``, ``list``, ``str``, ``int``, ``float``, ``bool`` and
        ``None``; non-finite floats (NaN, +-inf) become ``None``.

    Raises
    ------
    TypeError
        For an unsupported type (complex numbers, arbitrary objects); the message gives the
        location in the tree, e.g. ``$.results[3]['x']``.
    """
    return _convert(obj, "$")


def write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented JSON atomically (temporary file, then :func:`os.replace`).

    Parameters
    ----------
    path : str or path-like
        Target file; parent directories are created if missing.
    obj : object
        Anything :func:`to_jsonable` accepts.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    TypeError
        If ``obj`` holds an unsupported type; no file is written then.
    """
    target = Path(path)
    text = json.dumps(to_jsonable(obj), indent=2, allow_nan=False, ensure_ascii=False) + "\n"
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")
    logger.debug("wrote %s", target)
    return target


def read_json(path: str | os.PathLike[str]) -> Any:
    """Read a JSON file (UTF-8).

    Parameters
    ----------
    path : str or path-like
        The file.

    Returns
    -------
    object
        The decoded JSON value (``null`` reads as ``None``).
    """
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)
