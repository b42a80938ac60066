"""Figures of needle insertion results (PNG, matplotlib Agg, no global state).

The figures are built on :class:`matplotlib.figure.Figure` with an explicit Agg canvas, so
neither importing this module nor calling its functions touches pyplot or the global backend.
Every function writes its PNG atomically (temporary file beside the target, then
:func:`os.replace`), creates missing parent directories, releases the figure and returns the
path written. The file is always PNG, whatever the extension of ``path``.

Units: mm for lengths and errors, N for forces.
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse
from numpy.typing import ArrayLike, NDArray

logger = logging.getLogger(__name__)

__all__ = [
    "plot_error_history",
    "plot_force_depth",
    "plot_iterations_3d",
    "plot_target_grid",
]

_DPI = 150


# ------------------------------------------------------------------------------------ helpers
def _new_figure(figsize: tuple[float, float]) -> Figure:
    fig = Figure(figsize=figsize, dpi=_DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically, then release the figure."""
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        tmp = Path(name)
        try:
            with os.fdopen(fd, "wb") as fh:
                fig.savefig(fh, format="png", dpi=_DPI)
            os.replace(tmp, target)
        except BaseException:
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
            raise
    finally:
        fig.clear()
    logger.debug("wrote figure %s", target)
    return target


def _vector(values: ArrayLike, what: str) -> NDArray[np.float64]:
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be numeric: {exc}") from exc
    if a.ndim != 1:
        raise ValueError(f"{what} must be one-dimensional, got shape {a.shape}")
    return a


def _point(values: ArrayLike, what: str) -> NDArray[np.float64]:
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be numeric: {exc}") from exc
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be 3 finite coordinates, got {a.tolist()}")
    return a


def _points(values: ArrayLike, what: str) -> NDArray[np.float64]:
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be numeric: {exc}") from exc
    if a.ndim == 1 and a.shape == (3,):
        a = a.reshape(1, 3)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{what} must have shape (k, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} contains non-finite coordinates")
    return a


# ---------------------------------------------------------------------------- force vs depth
def plot_force_depth(
    depth_mm: ArrayLike,
    force_N: ArrayLike,
    path: str | os.PathLike[str],
    title: str | None = None,
    annotations: Mapping[str, float] | None = None,
) -> Path:
    """Plot the needle axial force against the tip depth.

    Parameters
    ----------
    depth_mm : array_like, shape (k,)
        Needle tip depth of each sample, mm (finite).
    force_N : array_like, shape (k,)
        Needle axial force of each sample, N, plotted as given (sign convention of the caller).
        NaN values leave gaps in the curve.
    path : str or path-like
        Output PNG file.
    title : str, optional
        Figure title.
    annotations : mapping of str to float, optional
        Events to mark, ``label -> depth`` (mm), e.g. ``{"puncture": 12.5}``: drawn as a dashed
        vertical line with a marker at the force of the sample nearest that depth.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    ValueError
        If the arrays are not one-dimensional, differ in length, are empty, the depths are not
        finite, or an annotation depth is not a finite number.
    """
    depth = _vector(depth_mm, "depth_mm")
    force = _vector(force_N, "force_N")
    if depth.shape != force.shape:
        raise ValueError(
            f"depth_mm and force_N must have the same length, got {depth.size} depths and "
            f"{force.size} forces"
        )
    if depth.size == 0:
        raise ValueError("depth_mm and force_N are empty: nothing to plot")
    if not np.all(np.isfinite(depth)):
        raise ValueError("depth_mm contains non-finite values")
    events: dict[str, float] = {}
    for label, d in (annotations or {}).items():
        try:
            dv = float(d)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"annotation {label!r}: depth {d!r} is not a number") from exc
        if not math.isfinite(dv):
            raise ValueError(f"annotation {label!r}: depth must be finite, got {dv}")
        events[str(label)] = dv

    fig = _new_figure((6.4, 4.4))
    ax = fig.add_subplot()
    ax.plot(depth, force, "-", color="C0", lw=1.5, marker="." if depth.size < 60 else None)
    finite = np.isfinite(force)
    for i, (label, d) in enumerate(events.items()):
        color = f"C{(i + 1) % 10}"
        ax.axvline(d, color=color, ls="--", lw=1.0, label=f"{label} ({d:g} mm)")
        if np.any(finite):
            j = np.flatnonzero(finite)[np.argmin(np.abs(depth[finite] - d))]
            ax.plot([d], [force[j]], "o", color=color, ms=6, mfc="none", mew=1.5)
    ax.set_xlabel("needle tip depth (mm)")
    ax.set_ylabel("needle axial force (N)")
    ax.grid(True, alpha=0.4)
    if events:
        ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


# ------------------------------------------------------------------------- error vs iteration
def plot_error_history(
    histories: Mapping[str, Sequence[float]],
    path: str | os.PathLike[str],
    paper_values: Mapping[str, tuple[float, float]] | None = None,
    log_y: bool = False,
    title: str | None = None,
) -> Path:
    """Plot the targeting error against the iteration for several target sets.

    Parameters
    ----------
    histories : mapping of str to sequence of float
        ``label -> errors`` (mm); entry ``i`` is plotted at iteration ``i`` (so entry 0 is the
        error before the first update). NaN values leave gaps.
    path : str or path-like
        Output PNG file.
    paper_values : mapping of str to (float, float), optional
        Published ``(initial_error, final_error)`` (mm) per label of ``histories``, drawn as
        open squares at the first and the last iteration of that history, in its colour.
    log_y : bool, default False
        Logarithmic error axis (non-positive errors are not shown then).
    title : str, optional
        Figure title.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    ValueError
        If ``histories`` is empty, a history is empty or not one-dimensional, or a label of
        ``paper_values`` is not in ``histories`` or its value is not two numbers.
    """
    if not histories:
        raise ValueError("histories is empty: nothing to plot")
    curves: dict[str, NDArray[np.float64]] = {}
    for label, h in histories.items():
        a = _vector(h, f"history {label!r}")
        if a.size == 0:
            raise ValueError(f"history {label!r} is empty")
        curves[str(label)] = a
    paper: dict[str, tuple[float, float]] = {}
    for label, val in (paper_values or {}).items():
        if str(label) not in curves:
            raise ValueError(
                f"paper_values has label {label!r}, which is not in histories ({sorted(curves)})"
            )
        try:
            v0, v1 = (float(v) for v in val)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"paper_values[{label!r}] must be (initial_error, final_error), got {val!r}"
            ) from exc
        paper[str(label)] = (v0, v1)

    fig = _new_figure((6.4, 4.4))
    ax = fig.add_subplot()
    for i, (label, a) in enumerate(curves.items()):
        color = f"C{i % 10}"
        it = np.arange(a.size)
        ax.plot(it, a, "-o", color=color, ms=4, lw=1.5, label=label)
        if label in paper:
            v0, v1 = paper[label]
            ax.plot(
                [0, a.size - 1],
                [v0, v1],
                "s",
                color=color,
                mfc="none",
                ms=8,
                mew=1.5,
                label=f"{label} (paper)",
            )
    if log_y:
        ax.set_yscale("log")
    max_len = max(a.size for a in curves.values())
    ax.set_xlim(-0.3, max(max_len - 1, 1) + 0.3)
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.set_xlabel("iteration")
    ax.set_ylabel("targeting error (mm)")
    ax.grid(True, which="both" if log_y else "major", alpha=0.4)
    ax.legend(loc="best", fontsize="small", ncol=2 if len(curves) + len(paper) > 6 else 1)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


# ------------------------------------------------------------------------- 3D iteration panels
def _line_extent(
    p0: NDArray[np.float64], d: NDArray[np.float64], pts: NDArray[np.float64], pad: float
) -> NDArray[np.float64]:
    t = (pts - p0) @ d
    return p0 + np.array([t.min() - pad, t.max() + pad])[:, None] * d


def plot_iterations_3d(
    iterations: Sequence[Mapping[str, Any]],
    path: str | os.PathLike[str],
    targets_initial: ArrayLike,
    title: str | None = None,
    equal_aspect: bool = True,
) -> Path:
    """Draw one 3D panel per planning iteration (in the style of Fig. 4 of the paper).

    Each panel shows the displaced targets (filled markers), the needle segment from the
    insertion point to the tip (solid), the line fitted to the displaced targets (dotted),
    and the initial (undeformed) target positions (crosses). All panels share the same axis
    limits (mm), by default with equal scale on x, y and z.

    Parameters
    ----------
    iterations : sequence of mapping
        One mapping per iteration with keys ``"insertion_point"`` (3,), ``"tip"`` (3,),
        ``"targets_final"`` (k, 3) and optionally ``"fitted_point"`` (3,) and
        ``"fitted_direction"`` (3,) (all mm; both fitted keys are needed to draw the line).
    path : str or path-like
        Output PNG file.
    targets_initial : array_like, shape (k, 3)
        Initial target positions, mm.
    title : str, optional
        Figure title.
    equal_aspect : bool, default True
        Equal scale on the three axes. With a long, thin scene (needle along y, millimetre
        displacements across it) the transverse displacements are hard to see then; False
        draws a cube-shaped box instead (axes scaled independently).

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    ValueError
        If ``iterations`` is empty, a required key is missing, or an array has the wrong shape
        or non-finite values (the message names the iteration and key).
    """
    if not iterations:
        raise ValueError("iterations is empty: nothing to plot")
    initial = _points(targets_initial, "targets_initial")
    panels: list[dict[str, NDArray[np.float64] | None]] = []
    for i, it in enumerate(iterations):
        for key in ("insertion_point", "tip", "targets_final"):
            if key not in it:
                raise ValueError(f"iteration {i}: missing key {key!r}")
        entry: dict[str, NDArray[np.float64] | None] = {
            "insertion_point": _point(it["insertion_point"], f"iteration {i}: insertion_point"),
            "tip": _point(it["tip"], f"iteration {i}: tip"),
            "targets_final": _points(it["targets_final"], f"iteration {i}: targets_final"),
            "fitted_point": None,
            "fitted_direction": None,
        }
        if it.get("fitted_point") is not None and it.get("fitted_direction") is not None:
            fp = _point(it["fitted_point"], f"iteration {i}: fitted_point")
            fd = _point(it["fitted_direction"], f"iteration {i}: fitted_direction")
            norm = float(np.linalg.norm(fd))
            if norm == 0.0:
                raise ValueError(f"iteration {i}: fitted_direction is the zero vector")
            entry["fitted_point"], entry["fitted_direction"] = fp, fd / norm
        panels.append(entry)

    # Common bounding box of everything drawn except the fitted lines (computed below).
    core = [initial]
    for e in panels:
        core += [e["targets_final"], e["insertion_point"][None], e["tip"][None]]  # type: ignore[index]
    allpts = np.vstack(core)
    span = float(np.max(allpts.max(axis=0) - allpts.min(axis=0)))
    pad = 0.05 * span if span > 0 else 1.0
    lines: list[NDArray[np.float64] | None] = []
    for e in panels:
        fp, fd = e["fitted_point"], e["fitted_direction"]
        if fp is None or fd is None:
            lines.append(None)
            continue
        pts = np.vstack([e["targets_final"], initial])  # type: ignore[list-item]
        lines.append(_line_extent(fp, fd, pts, pad))
    lo = allpts.min(axis=0) - pad
    hi = allpts.max(axis=0) + pad
    if not equal_aspect:  # pad each axis by its own range so flat directions stay visible
        own = allpts.max(axis=0) - allpts.min(axis=0)
        own_pad = np.where(own > 0, 0.05 * own, pad)
        lo, hi = allpts.min(axis=0) - own_pad, allpts.max(axis=0) + own_pad
    ranges = hi - lo if equal_aspect else np.ones(3)

    n = len(panels)
    ncols = min(n, 3)
    nrows = math.ceil(n / ncols)
    fig = _new_figure((4.6 * ncols, 4.4 * nrows + (0.4 if title else 0.0)))
    for i, (e, line) in enumerate(zip(panels, lines, strict=True)):
        ax = fig.add_subplot(nrows, ncols, i + 1, projection="3d")
        tf = e["targets_final"]
        ip, tip = e["insertion_point"], e["tip"]
        assert tf is not None and ip is not None and tip is not None
        ax.scatter(*initial.T, marker="x", color="0.4", s=25, label="initial targets")
        ax.scatter(*tf.T, marker="o", color="C3", s=25, depthshade=False, label="targets")
        ax.plot(*np.vstack([ip, tip]).T, "-", color="k", lw=2.0, label="needle")
        ax.scatter(*tip, marker="^", color="k", s=20)
        if line is not None:
            ax.plot(*line.T, ":", color="C0", lw=1.5, label="fitted line")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(tuple(float(r) for r in ranges), zoom=0.9)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.set_title(f"iteration {i}")
        if i == 0:
            ax.legend(loc="upper left", fontsize="x-small")
    fig.subplots_adjust(left=0.0, right=0.95, bottom=0.02, top=0.9 if title else 0.95)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


# ----------------------------------------------------------------------------- target grid
def plot_target_grid(
    sets: Mapping[int, tuple[ArrayLike, ArrayLike]],
    path: str | os.PathLike[str],
    ellipse: tuple[float, float, float, float] | None = None,
    title: str | None = None,
) -> Path:
    """Draw the target sets in an x-z cross-section (in the style of Fig. 5 of the paper).

    Parameters
    ----------
    sets : mapping of int to (x, z)
        ``set number -> (x, z)`` in mm; ``x`` and ``z`` are numbers or equal-length arrays (the
        targets of the set). Each set is drawn as markers labelled with its number (placed at
        the mean position of its targets).
    path : str or path-like
        Output PNG file.
    ellipse : (float, float, float, float), optional
        Prostate outline in this cross-section as ``(cx, cz, ax, az)``: centre and semi-axes
        along x and z, mm.
    title : str, optional
        Figure title, e.g. ``"target sets, y = 25 mm"``.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    ValueError
        If ``sets`` is empty, a set's x and z differ in length or are not finite, or the
        ellipse is not four finite numbers with positive semi-axes.
    """
    if not sets:
        raise ValueError("sets is empty: nothing to plot")
    parsed: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    for key, val in sets.items():
        try:
            xv, zv = val
        except (TypeError, ValueError) as exc:
            raise ValueError(f"target set {key}: expected (x, z), got {val!r}") from exc
        x = np.atleast_1d(np.asarray(xv, dtype=np.float64)).ravel()
        z = np.atleast_1d(np.asarray(zv, dtype=np.float64)).ravel()
        if x.shape != z.shape or x.size == 0:
            raise ValueError(
                f"target set {key}: x and z must have the same non-zero length, got "
                f"{x.size} and {z.size}"
            )
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(z))):
            raise ValueError(f"target set {key}: coordinates must be finite")
        parsed[int(key)] = (x, z)
    ell: tuple[float, float, float, float] | None = None
    if ellipse is not None:
        try:
            cx, cz, sa, sb = (float(v) for v in ellipse)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"ellipse must be (cx, cz, ax, az), got {ellipse!r}") from exc
        if not all(math.isfinite(v) for v in (cx, cz, sa, sb)) or sa <= 0 or sb <= 0:
            raise ValueError(f"ellipse needs finite values and positive semi-axes: {ellipse!r}")
        ell = (cx, cz, sa, sb)

    fig = _new_figure((5.6, 5.2))
    ax = fig.add_subplot()
    if ell is not None:
        cx, cz, sa, sb = ell
        ax.add_patch(
            Ellipse(
                (cx, cz),
                2 * sa,
                2 * sb,
                fill=False,
                ec="0.3",
                lw=1.5,
                ls="-",
                label="prostate outline",
            )
        )
    allx = np.concatenate([x for x, _ in parsed.values()])
    allz = np.concatenate([z for _, z in parsed.values()])
    span = max(float(np.ptp(allx)), float(np.ptp(allz)), 1.0)
    if ell is not None:
        span = max(span, 2 * ell[2], 2 * ell[3])
    offset = 0.02 * span
    for k, (x, z) in sorted(parsed.items()):
        ax.plot(x, z, "o", color="C3", ms=6, ls="none")
        ax.text(
            float(x.mean()) + offset,
            float(z.mean()) + offset,
            str(k),
            fontsize=10,
            fontweight="bold",
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.grid(True, alpha=0.4)
    if ell is not None:
        ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)
    ax.autoscale_view()
    fig.tight_layout()
    return _save(fig, path)
