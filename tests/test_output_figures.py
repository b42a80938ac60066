"""Tests of the PNG figures (matplotlib Agg, written atomically)."""

from __future__ import annotations

import struct
import subprocess
import sys

import numpy as np
import pytest

from needleplan.output import (
    plot_error_history,
    plot_force_depth,
    plot_iterations_3d,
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
