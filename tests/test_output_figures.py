"""Tests of the PNG figures (matplotlib Agg, written atomically)."""

from __future__ import annotations

import struct
import subprocess
import sys

import numpy as np
import pytest

from needleplan.output import (
    figures,
    plot_error_history,
    plot_force_depth,
    plot_iterations_3d,
    plot_iterations_projections,
    plot_target_grid,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _check_png(path, min_width=200):
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert len(data) > 1024
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert width >= min_width and height >= 200
    assert data.rstrip(b"\x00")[-8:-4] == b"IEND"  # complete file
    # no temporary file left beside it
    assert [p.name for p in path.parent.iterdir()] == [path.name]
    return width, height


def test_force_depth(tmp_path):
    depth = np.linspace(0.0, 40.0, 81)
    force = 0.02 * depth + np.where(depth > 12.0, 0.3, 0.0)
    p = plot_force_depth(
        depth,
        force,
        tmp_path / "a" / "b" / "force.png",
        title="insertion",
        annotations={"puncture": 12.0},
    )
    assert p == tmp_path / "a" / "b" / "force.png"
    _check_png(p)


def test_force_depth_rejects_unequal_lengths(tmp_path):
    with pytest.raises(ValueError, match=r"same length.*3 depths and 2 forces"):
        plot_force_depth([0.0, 1.0, 2.0], [0.0, 1.0], tmp_path / "f.png")
    with pytest.raises(ValueError, match="one-dimensional"):
        plot_force_depth(np.zeros((2, 2)), np.zeros((2, 2)), tmp_path / "f.png")
    with pytest.raises(ValueError, match="puncture"):
        plot_force_depth([0, 1], [0, 1], tmp_path / "f.png", annotations={"puncture": "x"})
    assert not tmp_path.joinpath("f.png").exists()
    assert list(tmp_path.iterdir()) == []


def test_force_depth_replaces_existing_file(tmp_path):
    p = tmp_path / "force.png"
    p.write_bytes(b"old")
    plot_force_depth([0, 1, 2], [0.0, np.nan, 0.5], p)
    _check_png(p)


@pytest.mark.parametrize("log_y", [False, True])
def test_error_history(tmp_path, log_y):
    hist = {"set 1": [5.2, 1.1, 0.3, 0.08], "set 2": np.array([3.0, 0.9, 0.2])}
    p = plot_error_history(
        hist, tmp_path / "err.png", paper_values={"set 1": (5.0, 0.1)}, log_y=log_y
    )
    _check_png(p)


def test_error_history_rejects_unknown_paper_label(tmp_path):
    with pytest.raises(ValueError, match="'set 9'"):
        plot_error_history({"set 1": [1.0, 0.5]}, tmp_path / "e.png", {"set 9": (1.0, 0.1)})
    with pytest.raises(ValueError, match="empty"):
        plot_error_history({"set 1": []}, tmp_path / "e.png")


def _iteration(shift):
    targets = np.array([[0.0, 20.0, 0.0], [0.5, 25.0, 0.2], [1.0, 30.0, 0.4]]) + shift
    return {
        "insertion_point": np.array([shift, 0.0, 0.0]),
        "tip": np.array([1.0, 32.0, 0.5]),
        "targets_final": targets,
        "fitted_point": targets.mean(axis=0),
        "fitted_direction": targets[-1] - targets[0],
    }


def test_iterations_3d(tmp_path):
    initial = np.array([[0.0, 20.0, 0.0], [0.0, 25.0, 0.0], [0.0, 30.0, 0.0]])
    its = [_iteration(0.0), _iteration(0.5), _iteration(0.8)]
    del its[2]["fitted_point"]  # optional keys
    w, h = _check_png(plot_iterations_3d(its, tmp_path / "it.png", initial))
    assert w > h  # three panels side by side
    with pytest.raises(ValueError, match=r"iteration 1: missing key 'tip'"):
        del its[1]["tip"]
        plot_iterations_3d(its, tmp_path / "bad.png", initial)


# Realistic plan (as written by ``needleplan plan``): the needle stays in the plane x = 45 mm,
# so every x is 45 up to round-off, while the targets move by fractions of a millimetre in z.
PLAN_TARGETS_INITIAL = [[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]]
PLAN_ITERATIONS = [
    {
        "insertion_point": [45.0, 70.0, 30.0],
        "tip": [45.0, 15.0, 30.0],
        "targets_final": [
            [44.999999999999986, 26.12494590568088, 30.046719488085795],
            [44.99999999999999, 16.865652823311258, 29.717585019999877],
            [45.0, 7.559457135862419, 29.224585490360973],
        ],
        "fitted_point": [44.99999999999999, 16.850018621618187, 29.662963332815547],
        "fitted_direction": [7.646931172540225e-16, -0.9990205778563248, -0.044247994526470324],
        "error_mm": 7.809973042392104,
        "depth_mm": 55.0,  # other keys are ignored
    },
    {
        "insertion_point": [44.99999999999995, 70.0, 32.01704906161908],
        "tip": [45.0, 7.55826864483042, 29.251418955024597],
        "targets_final": [
            [45.0, 25.81004509615232, 29.739629790746214],
            [45.000000000000014, 16.485865693710952, 29.47536374413234],
            [45.000000000000014, 7.183185035357977, 29.03138384877461],
        ],
        "fitted_point": [45.0, 16.49303194, 29.41545913],
        "fitted_direction": [0.0, -0.99948, -0.03224],
        "error_mm": 0.9260345798898745,
    },
    {
        "insertion_point": [44.999999999999964, 70.0, 31.44980959426173],
        "tip": [45.000000000000014, 7.18204181350594, 29.061452578883436],
        "targets_final": [
            [45.00000000000001, 25.878238584447157, 29.779070895810413],
            [44.99999999999999, 16.612100372523514, 29.514008603090495],
            [45.0, 7.311248767942385, 29.092058513883728],
        ],
        "fitted_point": [45.0, 16.60052924, 29.46171267],
        "fitted_direction": [0.0, -0.99932, -0.03698],
        "error_mm": 0.12640806232073865,
    },
]


@pytest.fixture
def captured(monkeypatch):
    """Record, for every figure saved, the axes' limits, titles and drawn tick labels."""
    records = []
    original = figures._save

    def spy(fig, path):
        fig.canvas.draw()
        axes = []
        for ax in fig.axes:
            info = {
                "title": ax.get_title(),
                "xlim": ax.get_xlim(),
                "ylim": ax.get_ylim(),
                "xlabel": ax.get_xlabel(),
                "ylabel": ax.get_ylabel(),
                "ticklabels": [t.get_text() for t in ax.get_xticklabels() + ax.get_yticklabels()],
                "offsets": [ax.xaxis.get_major_formatter().get_offset()],
                "lines": [(ln.get_linestyle(), ln.get_xydata().copy()) for ln in ax.get_lines()],
            }
            if hasattr(ax, "get_zlim"):
                info["zlim"] = ax.get_zlim()
                info["ticklabels"] += [t.get_text() for t in ax.get_zticklabels()]
                info["offsets"] += [
                    a.get_major_formatter().get_offset() for a in (ax.yaxis, ax.zaxis)
                ]
            else:
                info["offsets"] += [ax.yaxis.get_major_formatter().get_offset()]
            axes.append(info)
        records.append(axes)
        return original(fig, path)

    monkeypatch.setattr(figures, "_save", spy)
    return records


def test_axis_limits_pads_degenerate_axes():
    # x: constant up to round-off; y: 60 mm wide; z: 3.5 mm wide (below 4 mm)
    lim = figures._axis_limits([45.0 - 1e-14, 10.0, 29.0], [45.0, 70.0, 32.5])
    assert lim.shape == (3, 2)
    np.testing.assert_allclose(lim[0], [43.0, 47.0], atol=1e-12)
    np.testing.assert_allclose(lim[1], [10.0 - 3.0, 70.0 + 3.0])  # 5 % of the span each side
    np.testing.assert_allclose(lim[2], [30.75 - 2.0, 30.75 + 2.0])  # symmetric, +- 2 mm
    # wide enough axes are padded by their own span; explicit pads are honoured
    np.testing.assert_allclose(figures._axis_limits([0.0], [10.0]), [[-0.5, 10.5]])
    np.testing.assert_allclose(figures._axis_limits([0.0], [10.0], pad=1.0), [[-1.0, 11.0]])
    # 3 mm: +- 2 mm around the centre; 3.9 mm: the 5 % padding already exceeds +- 2 mm
    np.testing.assert_allclose(figures._axis_limits([1.0], [4.0]), [[0.5, 4.5]])
    np.testing.assert_allclose(figures._axis_limits([1.0], [4.9]), [[0.805, 5.095]])
    # the minimum is configurable
    np.testing.assert_allclose(figures._axis_limits([5.0], [5.0], min_half_span=0.5), [[4.5, 5.5]])


def test_panel_titles():
    assert figures._panel_title(0, 7.809973042392104) == "(a) simulation 1: error 7.81 mm"
    assert figures._panel_title(1, None) == "(b) simulation 2"
    assert [figures._panel_label(i) for i in (0, 25, 26, 27, 51, 52)] == [
        "a",
        "z",
        "aa",
        "ab",
        "az",
        "ba",
    ]


def _assert_plain(labels):
    shown = [t for t in labels if t]
    assert shown
    for t in shown:
        assert "e" not in t.lower() and len(t) <= 6, t  # no 45.000000000000 nor 1e-14


@pytest.mark.parametrize("equal_aspect", [False, True])
def test_iterations_3d_realistic_plan(tmp_path, captured, equal_aspect):
    p = plot_iterations_3d(
        PLAN_ITERATIONS,
        tmp_path / "it.png",
        targets_initial=PLAN_TARGETS_INITIAL,
        equal_aspect=equal_aspect,
    )
    _check_png(p)
    (axes,) = captured
    assert [a["title"] for a in axes] == [
        "(a) simulation 1: error 7.81 mm",
        "(b) simulation 2: error 0.93 mm",
        "(c) simulation 3: error 0.13 mm",
    ]
    for a in axes:
        lo, hi = a["xlim"]  # all x are 45: centre +- 2 mm at least
        assert hi - lo >= 4.0 - 1e-9
        assert lo + hi == pytest.approx(90.0)
        if not equal_aspect:  # z spans 29.03..32.02 mm (< 4 mm): +- 2 mm around its centre
            np.testing.assert_allclose(a["xlim"], [43.0, 47.0], atol=1e-9)
            zc = 0.5 * (29.03138384877461 + 32.01704906161908)
            np.testing.assert_allclose(a["zlim"], [zc - 2.0, zc + 2.0])
        assert a["xlim"] == axes[0]["xlim"] and a["zlim"] == axes[0]["zlim"]  # shared
        assert all(o == "" for o in a["offsets"])
        _assert_plain(a["ticklabels"])


def test_iterations_projections(tmp_path, captured):
    p = plot_iterations_projections(
        PLAN_ITERATIONS,
        tmp_path / "sub" / "proj.png",
        targets_initial=np.array(PLAN_TARGETS_INITIAL),
        title="plan",
    )
    assert p == tmp_path / "sub" / "proj.png"
    w, h = _check_png(p)
    assert w > h  # three columns, two rows
    (axes,) = captured
    assert len(axes) == 6  # row-major: side views (a)-(c), then top views
    side, top = axes[:3], axes[3:]
    assert [a["title"] for a in side] == [
        "(a) simulation 1: error 7.81 mm",
        "(b) simulation 2: error 0.93 mm",
        "(c) simulation 3: error 0.13 mm",
    ]
    assert side[0]["ylabel"].endswith("z (mm)") and top[0]["ylabel"].endswith("x (mm)")
    assert all(a["xlabel"] == "y (mm)" for a in top)
    # the same limits in every column; y (horizontal) shared by all panels
    for row in (side, top):
        assert all(a["ylim"] == row[0]["ylim"] for a in row)
    assert all(a["xlim"] == axes[0]["xlim"] for a in axes)
    # top view: all x are 45 -> 45 +- 2 mm; side view: z spans < 4 mm -> +- 2 mm around centre
    np.testing.assert_allclose(top[0]["ylim"], [43.0, 47.0], atol=1e-9)
    z_lo, z_hi = side[0]["ylim"]
    assert z_hi - z_lo == pytest.approx(4.0)
    # horizontal axis covers the needle (y 70 .. 7.2) and the targets
    y_lo, y_hi = axes[0]["xlim"]
    assert y_lo < 7.18 and y_hi > 70.0
    assert all(o == "" for a in axes for o in a["offsets"])
    _assert_plain([t for a in axes for t in a["ticklabels"]])  # inner panels hide theirs
    # needle: solid line from the insertion point to the tip (y, z in the side view)
    it0 = PLAN_ITERATIONS[0]
    solid = [xy for ls, xy in side[0]["lines"] if ls == "-"]
    np.testing.assert_allclose(solid[0], [[70.0, 30.0], [15.0, 30.0]])
    # fitted line: dotted, across the targets' y range (7.56 .. 35 mm) plus a margin
    (fit,) = [xy for ls, xy in side[0]["lines"] if ls == ":"]
    assert fit[:, 0].min() < 7.559457135862419 - 1.0 and fit[:, 0].max() > 35.0 + 1.0
    fp, fd = np.array(it0["fitted_point"]), np.array(it0["fitted_direction"])
    for y, z in fit:  # the points lie on the fitted line
        t = (y - fp[1]) / fd[1]
        assert z == pytest.approx(fp[2] + t * fd[2])


@pytest.mark.parametrize("plot", [plot_iterations_3d, plot_iterations_projections])
def test_iterations_plain_ticks_far_from_origin(tmp_path, captured, plot):
    # Far from the origin matplotlib would switch to an offset ("+1e5") or scientific labels.
    shift = np.array([1e5, 1e5, 1e5])
    its = [
        {
            **it,
            **{k: np.asarray(it[k]) + shift for k in ("insertion_point", "tip", "targets_final")},
        }
        for it in PLAN_ITERATIONS
    ]
    for it in its:
        it["fitted_point"] = np.asarray(it["fitted_point"]) + shift
    _check_png(plot(its, tmp_path / "far.png", np.asarray(PLAN_TARGETS_INITIAL) + shift))
    (axes,) = captured
    assert all(o == "" for a in axes for o in a["offsets"])
    labels = [t for a in axes for t in a["ticklabels"] if t]
    assert labels and all("e" not in t.lower() and "+" not in t for t in labels)
    assert any(t.replace("\u2212", "-").startswith("1000") for t in labels)  # full values


def test_iterations_projections_optional_keys_and_size(tmp_path, captured):
    initial = np.array([[0.0, 20.0, 0.0], [0.0, 25.0, 0.0], [0.0, 30.0, 0.0]])
    it = _iteration(0.0)
    del it["fitted_direction"]  # no fitted line
    w1, h1 = _check_png(plot_iterations_projections([it], tmp_path / "one.png", initial))
    (axes,) = captured
    assert len(axes) == 2
    assert axes[0]["title"] == "(a) simulation 1"  # no error_mm
    assert not [xy for ls, xy in axes[0]["lines"] if ls == ":"]
    (tmp_path / "one.png").unlink()
    its = [_iteration(s) for s in (0.0, 0.3, 0.6, 0.9)]
    w4, h4 = _check_png(plot_iterations_projections(its, tmp_path / "four.png", initial))
    assert h4 == h1 and w4 > 2 * w1  # one column per iteration


@pytest.mark.parametrize("case", ["plan", "far", "one", "twelve"])
def test_iterations_projections_layout_keeps_text_inside_and_apart(tmp_path, monkeypatch, case):
    """The fixed margins hold every label: each panel with its ticks, labels and title lies
    inside the figure, no two panels overlap, and the legend and the figure's title touch no
    panel (wide tick labels far from the origin, a single column, twelve columns)."""
    boxes = {}
    original = figures._save

    def spy(fig, path):
        fig.canvas.draw()
        r = fig.canvas.get_renderer()
        boxes["fig"] = fig.bbox
        boxes["axes"] = [ax.get_tightbbox(r) for ax in fig.axes]
        boxes["legend"] = fig.legends[0].get_window_extent(r)
        boxes["title"] = fig._suptitle.get_window_extent(r) if fig._suptitle else None
        return original(fig, path)

    monkeypatch.setattr(figures, "_save", spy)
    initial = np.asarray(PLAN_TARGETS_INITIAL)
    its = [dict(it) for it in PLAN_ITERATIONS]
    if case == "far":
        shift = np.array([1e5, 1e5, 1e5])
        for it in its:
            for k in ("insertion_point", "tip", "targets_final", "fitted_point"):
                it[k] = np.asarray(it[k]) + shift
        initial = initial + shift
    elif case == "one":
        its = its[:1]
    elif case == "twelve":
        its = (its * 4)[:12]
    plot_iterations_projections(its, tmp_path / "p.png", initial, title="Set 1: views")
    fig_box, axes = boxes["fig"], boxes["axes"]

    def inside(b):
        return b.x0 >= fig_box.x0 - 1 and b.y0 >= fig_box.y0 - 1 and (
            b.x1 <= fig_box.x1 + 1 and b.y1 <= fig_box.y1 + 1
        )

    def apart(a, b):
        return a.x1 <= b.x0 + 1 or b.x1 <= a.x0 + 1 or a.y1 <= b.y0 + 1 or b.y1 <= a.y0 + 1

    assert all(inside(b) for b in axes)
    assert all(apart(a, b) for i, a in enumerate(axes) for b in axes[i + 1 :])
    assert inside(boxes["legend"]) and all(apart(boxes["legend"], b) for b in axes)
    assert inside(boxes["title"]) and all(apart(boxes["title"], b) for b in axes)


def test_iterations_projections_rejects_bad_input(tmp_path):
    initial = np.zeros((3, 3))
    with pytest.raises(ValueError, match="iterations is empty"):
        plot_iterations_projections([], tmp_path / "p.png", initial)
    its = [_iteration(0.0), _iteration(0.5)]
    del its[1]["targets_final"]
    with pytest.raises(ValueError, match=r"iteration 1: missing key 'targets_final'"):
        plot_iterations_projections(its, tmp_path / "p.png", initial)
    bad = _iteration(0.0)
    bad["tip"] = [0.0, np.nan, 0.0]
    with pytest.raises(ValueError, match=r"iteration 0: tip"):
        plot_iterations_projections([bad], tmp_path / "p.png", initial)
    bad = _iteration(0.0)
    bad["error_mm"] = "large"
    with pytest.raises(ValueError, match=r"iteration 0: error_mm must be a number"):
        plot_iterations_projections([bad], tmp_path / "p.png", initial)
    with pytest.raises(ValueError, match="targets_initial"):
        plot_iterations_projections([_iteration(0.0)], tmp_path / "p.png", np.zeros((3, 2)))
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_iterations_3d_rejects_empty_and_bad_error(tmp_path):
    with pytest.raises(ValueError, match="iterations is empty"):
        plot_iterations_3d([], tmp_path / "p.png", np.zeros((3, 3)))
    bad = _iteration(0.0)
    bad["error_mm"] = [1.0, 2.0]
    with pytest.raises(ValueError, match=r"iteration 0: error_mm"):
        plot_iterations_3d([bad], tmp_path / "p.png", np.zeros((3, 3)))
    assert list(tmp_path.iterdir()) == []


def test_target_grid(tmp_path):
    sets = {1: (-5.0, 3.0), 2: (0.0, 0.0), 3: (np.array([4.0, 4.5]), np.array([-2.0, -2.5]))}
    p = plot_target_grid(sets, tmp_path / "grid.png", ellipse=(0.0, 0.0, 20.0, 15.0))
    _check_png(p)
    with pytest.raises(ValueError, match="semi-axes"):
        plot_target_grid(sets, tmp_path / "g2.png", ellipse=(0.0, 0.0, -1.0, 15.0))
    with pytest.raises(ValueError, match="target set 4"):
        plot_target_grid({4: ([0.0, 1.0], [0.0])}, tmp_path / "g3.png")


def test_no_pyplot_no_global_state(tmp_path):
    # In a fresh interpreter: importing and plotting neither imports pyplot nor sets a backend.
    code = (
        "import sys, matplotlib\n"
        "before = dict.__getitem__(matplotlib.rcParams, 'backend')\n"
        "from needleplan.output import plot_force_depth\n"
        f"plot_force_depth([0, 1], [0, 1], {str(tmp_path / 'f.png')!r})\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
        "assert dict.__getitem__(matplotlib.rcParams, 'backend') == before\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    _check_png(tmp_path / "f.png")
