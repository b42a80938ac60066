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
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse
from matplotlib.ticker import MaxNLocator, ScalarFormatter
from numpy.typing import ArrayLike, NDArray

from needleplan.output.atomic import atomic_path

logger = logging.getLogger(__name__)

__all__ = [
    "plot_error_history",
    "plot_force_depth",
    "plot_iterations_3d",
    "plot_iterations_projections",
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
        with atomic_path(target) as tmp:
            fig.savefig(tmp, format="png", dpi=_DPI)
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
        ax.axvline(d, color=color, ls="--", lw=1.0, label=f"{label} ({d:.1f} mm)")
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
    paper_values : mapping of str to (float, float) or (float, float, int), optional
        Published ``(initial_error, final_error[, n_iterations])`` (mm) per label of
        ``histories``, drawn as open squares at iteration 1 and at the published iteration
        count (default: the last iteration of that history), in its colour. Iterations are
        numbered from 1.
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
    paper: dict[str, tuple[float, float, float | None]] = {}
    for label, val in (paper_values or {}).items():
        if str(label) not in curves:
            raise ValueError(
                f"paper_values has label {label!r}, which is not in histories ({sorted(curves)})"
            )
        try:
            values = [float(v) for v in val]
            if len(values) not in (2, 3):
                raise ValueError
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"paper_values[{label!r}] must be (initial_error, final_error) or "
                f"(initial_error, final_error, n_iterations), got {val!r}"
            ) from exc
        paper[str(label)] = (values[0], values[1], values[2] if len(values) == 3 else None)

    fig = _new_figure((6.4, 4.4))
    ax = fig.add_subplot()
    for i, (label, a) in enumerate(curves.items()):
        color = f"C{i % 10}"
        it = np.arange(1, a.size + 1)
        ax.plot(it, a, "-o", color=color, ms=4, lw=1.5, label=label)
        if label in paper:
            v0, v1, n_paper = paper[label]
            ax.plot(
                [1, a.size if n_paper is None else n_paper],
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
    ax.set_xlabel("iteration (simulation)")
    ax.set_ylabel("targeting error (mm)")
    ax.grid(True, which="both" if log_y else "major", alpha=0.4)
    ax.legend(loc="best", fontsize="small", ncol=2 if len(curves) + len(paper) > 6 else 1)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)


# ------------------------------------------------------------------------- iteration panels
_MIN_HALF_SPAN_MM = 2.0  # an axis whose data span is below 4 mm is shown as centre +- 2 mm
_MARGIN = 0.05  # relative padding of an axis beyond its data


def _axis_limits(
    data_min: ArrayLike,
    data_max: ArrayLike,
    pad: ArrayLike | None = None,
    min_half_span: float = _MIN_HALF_SPAN_MM,
) -> NDArray[np.float64]:
    """Axis limits around data spans, never narrower than ``2 * min_half_span``.

    Each axis is shown as ``centre -+ max(min_half_span, span / 2 + pad)`` with ``centre``
    the middle of the data: a wide axis gets ``pad`` beyond its data on both sides, while a
    (nearly) degenerate axis, e.g. all x equal up to round-off, is widened symmetrically so
    that its ticks are readable.

    Parameters
    ----------
    data_min, data_max : array_like, shape (n,)
        Smallest and largest data value of each axis, mm.
    pad : array_like, shape (n,) or scalar, optional
        Padding beyond the data, mm; default 5 % of each axis' span.
    min_half_span : float, default 2.0
        Smallest half-width of the limits, mm.

    Returns
    -------
    numpy.ndarray, shape (n, 2)
        ``(low, high)`` limits of each axis.
    """
    lo = np.atleast_1d(np.asarray(data_min, dtype=np.float64))
    hi = np.atleast_1d(np.asarray(data_max, dtype=np.float64))
    span = hi - lo
    p = _MARGIN * span if pad is None else np.broadcast_to(np.asarray(pad, np.float64), lo.shape)
    centre = 0.5 * (lo + hi)
    half = np.maximum(min_half_span, 0.5 * span + p)
    return np.stack([centre - half, centre + half], axis=-1)


def _plain_ticks(*axes: Any) -> None:
    """Plain tick labels (no offset, no scientific notation) on the given matplotlib axes."""
    for axis in axes:
        fmt = ScalarFormatter(useOffset=False)
        fmt.set_scientific(False)
        axis.set_major_formatter(fmt)


def _panel_label(i: int) -> str:
    """Sub-figure letter of panel ``i`` (0-based): a, b, ..., z, aa, ab, ..."""
    label = ""
    n = i + 1
    while n > 0:
        n, r = divmod(n - 1, 26)
        label = chr(ord("a") + r) + label
    return label


def _panel_title(i: int, error_mm: float | None) -> str:
    """``"(a) simulation 1: error 7.81 mm"`` for panel ``i`` (0-based)."""
    text = f"({_panel_label(i)}) simulation {i + 1}"
    if error_mm is not None:
        text += f": error {error_mm:.2f} mm"
    return text


class _Panel:
    """Validated data of one planning iteration (mm)."""

    __slots__ = (
        "error_mm",
        "fitted_direction",
        "fitted_point",
        "insertion_point",
        "targets",
        "tip",
    )

    def __init__(self, i: int, it: Mapping[str, Any]) -> None:
        if not isinstance(it, Mapping):
            raise ValueError(f"iteration {i}: expected a mapping, got {type(it).__name__}")
        for key in ("insertion_point", "tip", "targets_final"):
            if key not in it:
                raise ValueError(f"iteration {i}: missing key {key!r}")
        self.insertion_point = _point(it["insertion_point"], f"iteration {i}: insertion_point")
        self.tip = _point(it["tip"], f"iteration {i}: tip")
        self.targets = _points(it["targets_final"], f"iteration {i}: targets_final")
        self.fitted_point: NDArray[np.float64] | None = None
        self.fitted_direction: NDArray[np.float64] | None = None
        if it.get("fitted_point") is not None and it.get("fitted_direction") is not None:
            fp = _point(it["fitted_point"], f"iteration {i}: fitted_point")
            fd = _point(it["fitted_direction"], f"iteration {i}: fitted_direction")
            norm = float(np.linalg.norm(fd))
            if norm == 0.0:
                raise ValueError(f"iteration {i}: fitted_direction is the zero vector")
            self.fitted_point, self.fitted_direction = fp, fd / norm
        self.error_mm: float | None = None
        if it.get("error_mm") is not None:
            try:
                self.error_mm = float(it["error_mm"])
            except (TypeError, ValueError) as exc:
                raise ValueError(
                    f"iteration {i}: error_mm must be a number, got {it['error_mm']!r}"
                ) from exc

    def core_points(self) -> NDArray[np.float64]:
        """Targets, insertion point and tip, shape (k + 2, 3)."""
        return np.vstack([self.targets, self.insertion_point, self.tip])


def _parse_iterations(
    iterations: Sequence[Mapping[str, Any]], targets_initial: ArrayLike
) -> tuple[list[_Panel], NDArray[np.float64]]:
    if not iterations:
        raise ValueError("iterations is empty: nothing to plot")
    initial = _points(targets_initial, "targets_initial")
    return [_Panel(i, it) for i, it in enumerate(iterations)], initial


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
    and the initial (undeformed) target positions (crosses). Panels are titled
    ``"(a) simulation 1: error 7.81 mm"``, ``"(b) simulation 2: ..."`` (the error only when the
    iteration has ``"error_mm"``). All panels share the same axis limits (mm), by default with
    equal scale on x, y and z; an axis whose data span less than 4 mm (e.g. all x equal, the
    needle in a sagittal plane) is shown as its centre +- 2 mm, with plain tick labels.

    Parameters
    ----------
    iterations : sequence of mapping
        One mapping per iteration with keys ``"insertion_point"`` (3,), ``"tip"`` (3,),
        ``"targets_final"`` (k, 3) and optionally ``"fitted_point"`` (3,),
        ``"fitted_direction"`` (3,) (all mm; both fitted keys are needed to draw the line) and
        ``"error_mm"`` (number, shown in the panel title). Other keys are ignored.
    path : str or path-like
        Output PNG file.
    targets_initial : array_like, shape (k, 3)
        Initial target positions, mm.
    title : str, optional
        Figure title.
    equal_aspect : bool, default True
        Equal scale on the three axes. With a long, thin scene (needle along y, millimetre
        displacements across it) the transverse displacements are hard to see then; False
        draws a cube-shaped box instead (axes scaled independently). See also
        :func:`plot_iterations_projections`, which shows them more clearly.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    ValueError
        If ``iterations`` is empty, a required key is missing, or an array has the wrong shape
        or non-finite values, or ``error_mm`` is not a number (the message names the iteration
        and key).
    """
    panels, initial = _parse_iterations(iterations, targets_initial)

    # Common bounding box of everything drawn except the fitted lines (computed below).
    allpts = np.vstack([initial, *(p.core_points() for p in panels)])
    dmin, dmax = allpts.min(axis=0), allpts.max(axis=0)
    span = float(np.max(dmax - dmin))
    pad = _MARGIN * span if span > 0 else 1.0
    lines: list[NDArray[np.float64] | None] = []
    for p in panels:
        if p.fitted_point is None or p.fitted_direction is None:
            lines.append(None)
            continue
        pts = np.vstack([p.targets, initial])
        lines.append(_line_extent(p.fitted_point, p.fitted_direction, pts, pad))
    # equal scale: the same absolute padding on every axis; otherwise each axis is padded by
    # its own span so that flat directions stay visible. Degenerate axes get +- 2 mm.
    limits = _axis_limits(dmin, dmax, pad=pad if equal_aspect else None)
    ranges = limits[:, 1] - limits[:, 0] if equal_aspect else np.ones(3)
    # fewer ticks on the short sides of the box, so that their labels do not overlap
    nbins = [max(2, round(5 * float(r / ranges.max()))) for r in ranges]

    n = len(panels)
    ncols = min(n, 3)
    nrows = math.ceil(n / ncols)
    fig = _new_figure((4.6 * ncols, 4.4 * nrows + (0.4 if title else 0.0)))
    for i, (p, line) in enumerate(zip(panels, lines, strict=True)):
        ax = fig.add_subplot(nrows, ncols, i + 1, projection="3d")
        ax.scatter(*initial.T, marker="x", color="0.4", s=25, label="initial targets")
        ax.scatter(*p.targets.T, marker="o", color="C3", s=25, depthshade=False, label="targets")
        ax.plot(*np.vstack([p.insertion_point, p.tip]).T, "-", color="k", lw=2.0, label="needle")
        ax.scatter(*p.tip, marker="^", color="k", s=20)
        if line is not None:
            ax.plot(*line.T, ":", color="C0", lw=1.5, label="fitted line")
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
        ax.set_zlim(*limits[2])
        for axis, nb in zip((ax.xaxis, ax.yaxis, ax.zaxis), nbins, strict=True):
            axis.set_major_locator(MaxNLocator(nbins=nb, steps=[1, 2, 5, 10], min_n_ticks=1))
        _plain_ticks(ax.xaxis, ax.yaxis, ax.zaxis)
        ax.set_box_aspect(tuple(float(r) for r in ranges), zoom=0.9)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.set_title(_panel_title(i, p.error_mm))
        if i == 0:
            ax.legend(loc="upper left", fontsize="x-small")
    fig.subplots_adjust(left=0.0, right=0.95, bottom=0.02, top=0.9 if title else 0.95)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def _line_across_y(
    p0: NDArray[np.float64], d: NDArray[np.float64], y_lo: float, y_hi: float
) -> NDArray[np.float64]:
    """End points of the line ``p0 + t d`` where it crosses ``y = y_lo`` and ``y = y_hi``.

    A line nearly perpendicular to y (``|d_y| < 0.1``, unit ``d``) is drawn instead over the
    projections of ``y_lo`` and ``y_hi`` on it, so that it never runs off to infinity.
    """
    if abs(d[1]) >= 0.1:
        t = (np.array([y_lo, y_hi]) - p0[1]) / d[1]
    else:
        t = np.array([-0.5, 0.5]) * (y_hi - y_lo)
    return p0 + t[:, None] * d


def plot_iterations_projections(
    iterations: Sequence[Mapping[str, Any]],
    path: str | os.PathLike[str],
    targets_initial: ArrayLike,
    title: str | None = None,
) -> Path:
    """Draw the side and top views of every planning iteration (one column per iteration).

    Top row: side view (y horizontal, z vertical); bottom row: top view (y horizontal,
    x vertical). Each panel shows the initial targets (grey crosses), the displaced targets
    (red dots), the needle segment from the insertion point to the tip (black line, the tip
    marked by a triangle) and the line fitted to the displaced targets (dotted blue), drawn
    across the y range of the targets plus a margin. The lateral axes (z, x) are scaled
    independently of y so that millimetre deviations are visible; an axis whose data span
    less than 4 mm is shown as its centre +- 2 mm. All columns share the same limits, so the
    iterations compare directly. Columns are titled ``"(a) simulation 1: error 7.81 mm"``,
    ... (the error only when the iteration has ``"error_mm"``).

    Parameters
    ----------
    iterations : sequence of mapping
        One mapping per iteration with keys ``"insertion_point"`` (3,), ``"tip"`` (3,),
        ``"targets_final"`` (k, 3) and optionally ``"fitted_point"`` (3,),
        ``"fitted_direction"`` (3,) (all mm; both fitted keys are needed to draw the line) and
        ``"error_mm"`` (number, shown in the column title). Other keys are ignored.
    path : str or path-like
        Output PNG file.
    targets_initial : array_like, shape (k, 3)
        Initial target positions, mm.
    title : str, optional
        Figure title.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    ValueError
        If ``iterations`` is empty, a required key is missing, or an array has the wrong shape
        or non-finite values, or ``error_mm`` is not a number (the message names the iteration
        and key).
    """
    panels, initial = _parse_iterations(iterations, targets_initial)

    lines: list[NDArray[np.float64] | None] = []
    for p in panels:
        if p.fitted_point is None or p.fitted_direction is None:
            lines.append(None)
            continue
        ty = np.concatenate([p.targets[:, 1], initial[:, 1]])
        margin = max(0.1 * float(np.ptp(ty)), 2.0)
        lines.append(
            _line_across_y(p.fitted_point, p.fitted_direction, ty.min() - margin, ty.max() + margin)
        )
    allpts = np.vstack(
        [initial, *(p.core_points() for p in panels), *(ln for ln in lines if ln is not None)]
    )
    limits = _axis_limits(allpts.min(axis=0), allpts.max(axis=0))

    n = len(panels)
    width, height = max(3.4 * n, 5.0), 6.0 + (0.3 if title else 0.0)
    fig = Figure(figsize=(width, height), dpi=_DPI)
    FigureCanvasAgg(fig)
    # Fixed margins in inches (the grid is regular and only the outer panels carry labels):
    # matplotlib's constrained layout measured every panel's ticks first, half of the time
    # of a many-column figure. Left: tick labels and the two-line row labels; bottom: tick
    # labels, the axis label and the legend; top: the column titles and the figure's title.
    top = 0.45 + (0.35 if title else 0.0)
    fig.subplots_adjust(
        left=1.15 / width,
        right=1.0 - 0.15 / width,
        bottom=1.0 / height,
        top=1.0 - top / height,
        wspace=0.08,
        hspace=0.1,
    )
    axes = fig.subplots(2, n, sharex="all", sharey="row", squeeze=False)
    views = ((2, "side view\nz (mm)"), (0, "top view\nx (mm)"))  # vertical coordinate per row
    for row, (c, ylabel) in enumerate(views):
        for col, (p, line) in enumerate(zip(panels, lines, strict=True)):
            ax = axes[row, col]
            ax.plot(
                initial[:, 1],
                initial[:, c],
                "x",
                color="0.4",
                ms=7,
                mew=1.5,
                ls="none",
                label="initial targets",
            )
            ax.plot(
                p.targets[:, 1],
                p.targets[:, c],
                "o",
                color="C3",
                ms=5,
                ls="none",
                label="displaced targets",
            )
            needle = np.vstack([p.insertion_point, p.tip])
            ax.plot(needle[:, 1], needle[:, c], "-", color="k", lw=1.8, label="needle")
            ax.plot([p.tip[1]], [p.tip[c]], "^", color="k", ms=5)
            if line is not None:
                ax.plot(line[:, 1], line[:, c], ":", color="C0", lw=1.5, label="fitted line")
            ax.grid(True, alpha=0.4)
            _plain_ticks(ax.xaxis, ax.yaxis)
            if row == 0:
                ax.set_title(_panel_title(col, p.error_mm), fontsize="medium")
            else:
                ax.set_xlabel("y (mm)")
            if col == 0:
                ax.set_ylabel(ylabel)
        axes[row, 0].set_ylim(*limits[c])  # shared along the row
    axes[0, 0].set_xlim(*limits[1])  # shared by all panels
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="lower center",
        bbox_to_anchor=(0.5, 0.08 / height),
        ncol=len(labels),
        fontsize="small",
    )
    if title:
        fig.suptitle(title, y=1.0 - 0.1 / height, va="top")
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
