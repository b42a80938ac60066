"""Tests of the ParaView time series writer (VTU per frame + PVD index)."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import meshio
import numpy as np
import pytest

from needleplan.output import Frame, TimeSeriesWriter, read_pvd, write_pvd

# Unit cube split into 6 tets (Kuhn split around the diagonal 0-6), built by hand.
CUBE = np.array(
    [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [1.0, 0.0, 1.0],
        [1.0, 1.0, 1.0],
        [0.0, 1.0, 1.0],
    ]
)
TETS = np.array(
    [[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]]
)


def _volumes(x, t):
    a, b, c, d = (x[t[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def test_hand_mesh_is_valid():
    # Sanity check of the fixture itself: positive orientation, fills the unit cube.
    v = _volumes(CUBE, TETS)
    assert np.all(v > 0)
    assert v.sum() == pytest.approx(1.0)


def _frame(k: int, rng) -> Frame:
    n, m = len(CUBE), len(TETS)
    u = 0.01 * (k + 1) * rng.standard_normal((n, 3))
    stress = rng.standard_normal((m, 3, 3))
    stress = stress + stress.transpose(0, 2, 1)
    return Frame(
        time=2.5 * k,
        points=CUBE * 10.0 + u + np.pi / 7,  # non-round coordinates, mm
        cells=TETS,
        point_data={"displacement": u, "tissue": np.arange(n, dtype=np.int32) % 2},
        cell_data={
            "stress": stress,
            "J": 1.0 + 0.01 * rng.standard_normal(m),
            "region": np.array([1, 1, 2, 2, 1, 2], dtype=np.int32),
        },
        lines=np.array([[5.0, -3.0, 5.0], [5.0, -1.0, 5.0], [5.0, 2.5 * k, 5.0]]),
        line_point_data={"s": np.array([0.0, 2.0, 3.0 + 2.5 * k])},
    )


def test_two_frame_round_trip(tmp_path, rng):
    frames = [_frame(0, rng), _frame(1, rng)]
    with TimeSeriesWriter(tmp_path / "out", name="ins") as w:
        for f in frames:
            w.add(f)
    d = tmp_path / "out"
    assert sorted(p.name for p in d.iterdir()) == [
        "ins.pvd",
        "ins_0000.vtu",
        "ins_0001.vtu",
        "ins_needle.pvd",
        "ins_needle_0000.vtu",
        "ins_needle_0001.vtu",
    ]

    for k, f in enumerate(frames):
        path = d / f"ins_{k:04d}.vtu"
        # zlib-compressed binary VTU
        root = ET.parse(path).getroot()
        assert root.get("compressor") == "vtkZLibDataCompressor"
        assert {da.get("format") for da in root.iter("DataArray")} == {"binary"}

        m = meshio.read(path)
        np.testing.assert_allclose(m.points, f.points, rtol=0, atol=1e-12)
        assert [c.type for c in m.cells] == ["tetra"]
        np.testing.assert_array_equal(m.cells[0].data, TETS)
        np.testing.assert_allclose(
            m.point_data["displacement"], f.point_data["displacement"], rtol=0, atol=1e-15
        )
        np.testing.assert_array_equal(m.point_data["tissue"], f.point_data["tissue"])
        assert m.point_data["tissue"].dtype == np.int32
        stress = m.cell_data["stress"][0]
        assert stress.shape == (len(TETS), 9)
        np.testing.assert_array_equal(stress.reshape(-1, 3, 3), f.cell_data["stress"])
        np.testing.assert_array_equal(m.cell_data["J"][0], f.cell_data["J"])
        np.testing.assert_array_equal(m.cell_data["region"][0], f.cell_data["region"])
        # ParaView treats a 9-component array as a tensor
        comps = {da.get("Name"): da.get("NumberOfComponents") for da in root.iter("DataArray")}
        assert comps["stress"] == "9"
        assert comps["displacement"] == "3"

        needle = meshio.read(d / f"ins_needle_{k:04d}.vtu")
        np.testing.assert_allclose(needle.points, f.lines, rtol=0, atol=1e-12)
        assert [c.type for c in needle.cells] == ["line"]
        np.testing.assert_array_equal(needle.cells[0].data, [[0, 1], [1, 2]])
        np.testing.assert_array_equal(needle.point_data["s"], f.line_point_data["s"])


def test_pvd_lists_frames(tmp_path, rng):
    w = TimeSeriesWriter(tmp_path, name="insertion")
    w.add(_frame(0, rng))
    w.add(_frame(1, rng))
    w.close()
    root = ET.parse(tmp_path / "insertion.pvd").getroot()
    assert root.tag == "VTKFile" and root.get("type") == "Collection"
    ds = root.findall("./Collection/DataSet")
    assert [(float(e.get("timestep")), e.get("file")) for e in ds] == [
        (0.0, "insertion_0000.vtu"),
        (2.5, "insertion_0001.vtu"),
    ]
    assert read_pvd(tmp_path / "insertion_needle.pvd") == [
        (0.0, "insertion_needle_0000.vtu"),
        (2.5, "insertion_needle_0001.vtu"),
    ]
    for _, name in read_pvd(tmp_path / "insertion.pvd"):
        assert (tmp_path / name).is_file()
    assert w.closed
    w.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        w.add(_frame(2, rng))


def test_pvd_updated_after_each_frame_and_no_needle(tmp_path, rng):
    w = TimeSeriesWriter(tmp_path)
    f = _frame(0, rng)
    f.lines, f.line_point_data = None, None
    w.add(f)
    # index usable before close
    assert read_pvd(tmp_path / "insertion.pvd") == [(0.0, "insertion_0000.vtu")]
    assert not (tmp_path / "insertion_needle.pvd").exists()
    assert not list(tmp_path.glob("insertion_needle_*.vtu"))
    w.close()


def test_bad_point_data_length_raises_and_writes_nothing(tmp_path, rng):
    w = TimeSeriesWriter(tmp_path)
    w.add(_frame(0, rng))
    before = sorted(p.name for p in tmp_path.iterdir())
    pvd_before = (tmp_path / "insertion.pvd").read_bytes()

    bad = _frame(1, rng)
    bad.point_data["pressure"] = np.zeros(len(CUBE) - 1)
    with pytest.raises(ValueError, match="'pressure'"):
        w.add(bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no new file, no temp file
    assert (tmp_path / "insertion.pvd").read_bytes() == pvd_before
    assert len(w) == 1

    bad = _frame(1, rng)
    bad.cell_data["stress"] = np.zeros((len(TETS) + 1, 3, 3))
    with pytest.raises(ValueError, match="'stress'"):
        w.add(bad)
    bad = _frame(1, rng)
    bad.line_point_data = {"s": np.zeros(5)}
    with pytest.raises(ValueError, match="'s'"):
        w.add(bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == before

    # the writer is still usable; the next frame gets the next number
    w.add(_frame(1, rng))
    w.close()
    assert [n for _, n in read_pvd(tmp_path / "insertion.pvd")] == [
        "insertion_0000.vtu",
        "insertion_0001.vtu",
    ]


def test_failed_write_leaves_no_file(tmp_path, rng, monkeypatch):
    w = TimeSeriesWriter(tmp_path)
    calls = []

    def failing_write(path, mesh, **kwargs):
        calls.append(path)
        if len(calls) == 2:  # the needle file, after the mesh file was written to a temp file
            raise OSError("disk full")
        return real_write(path, mesh, **kwargs)

    real_write = meshio.write
    monkeypatch.setattr(meshio, "write", failing_write)
    with pytest.raises(OSError, match="disk full"):
        w.add(_frame(0, rng))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"cells": TETS + 1}, "outside"),
        ({"cells": TETS[:, :3]}, r"\(m, 4\)"),
        ({"points": CUBE[:, :2]}, r"\(n, 3\)"),
        ({"time": float("nan")}, "finite"),
        ({"lines": np.zeros((1, 3))}, "at least 2"),
        ({"point_data": {"c": np.zeros(8, dtype=complex)}}, "'c'"),
    ],
)
def test_invalid_frames(tmp_path, rng, change, match):
    f = _frame(0, rng)
    for k, v in change.items():
        setattr(f, k, v)
    with TimeSeriesWriter(tmp_path) as w, pytest.raises(ValueError, match=match):
        w.add(f)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["insertion.pvd"]
    assert read_pvd(tmp_path / "insertion.pvd") == []


def test_time_must_increase_unless_allowed(tmp_path, rng):
    with TimeSeriesWriter(tmp_path / "a") as w:
        w.add(_frame(1, rng))
        with pytest.raises(ValueError, match="does not increase"):
            w.add(_frame(0, rng))
    with TimeSeriesWriter(tmp_path / "b", require_increasing_time=False) as w:
        w.add(_frame(1, rng))
        w.add(_frame(0, rng))
    assert [t for t, _ in read_pvd(tmp_path / "b" / "insertion.pvd")] == [2.5, 0.0]


def test_write_read_pvd(tmp_path):
    entries = [(0.1, "a_0.vtu"), (1e-17, "sub/b & c.vtu"), (3.0, "x.vtu")]
    p = write_pvd(tmp_path / "new" / "s.pvd", entries)
    assert read_pvd(p) == entries  # exact float round trip, XML escaping
    assert [q.name for q in p.parent.iterdir()] == ["s.pvd"]
    with pytest.raises(ValueError, match="finite"):
        write_pvd(tmp_path / "t.pvd", [(float("inf"), "a.vtu")])
    assert not (tmp_path / "t.pvd").exists()
