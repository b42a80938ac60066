"""Point location: known barycentric positions are recovered; outside points are flagged."""

import numpy as np
import pytest

from needleplan.mesh import (
    PointLocator,
    PointOutsideMeshError,
    barycentric_coordinates,
    box_with_ellipsoid,
    interpolate,
)


@pytest.fixture(scope="module")
def phantom():
    return box_with_ellipsoid()


@pytest.fixture(scope="module")
def locator(phantom):
    return PointLocator(phantom)


def _known_points(mesh, n, seed):
    rng = np.random.default_rng(seed)
    elements = rng.integers(0, mesh.n_elements, n)
    bary = 0.8 * rng.dirichlet(np.ones(4), n) + 0.05  # strictly inside: every coordinate >= 0.05
    points = np.einsum("pj,pjk->pk", bary, mesh.nodes[mesh.tets[elements]])
    return elements, bary, points


def test_recovers_element_and_barycentrics(phantom, locator):
    elements, bary, points = _known_points(phantom, 500, seed=1)
    found, b = locator.locate(points, strict=True)
    np.testing.assert_array_equal(found, elements)
    np.testing.assert_allclose(b, bary, rtol=0, atol=1e-10)


def test_fine_mesh_and_array_constructor():
    mesh = box_with_ellipsoid(element_size_mm=4.0)
    elements, bary, points = _known_points(mesh, 2000, seed=2)
    loc = PointLocator(mesh.nodes, mesh.tets, k=4)
    found, b = loc.locate(points)
    np.testing.assert_array_equal(found, elements)
    np.testing.assert_allclose(b, bary, rtol=0, atol=1e-10)


def test_any_point_of_the_box_is_found(phantom, locator):
    rng = np.random.default_rng(3)
    pts = rng.uniform([0, 0, 0], [90, 70, 60], (3000, 3))
    pts = np.vstack([pts, phantom.nodes, [[0, 0, 0], [90, 70, 60], [45, 70, 30]]])
    el, b = locator.locate(pts, strict=True)
    assert np.all(el >= 0)
    assert b.min() >= -1e-9
    np.testing.assert_allclose(b.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    recon = np.einsum("pj,pjk->pk", b, phantom.nodes[phantom.tets[el]])
    np.testing.assert_allclose(recon, pts, rtol=0, atol=1e-10)


def test_outside_points(phantom, locator):
    outside = np.array([[45.0, 70.5, 30.0], [-1.0, 10.0, 10.0], [500.0, 500.0, 500.0]])
    inside = np.array([[45.0, 35.0, 30.0]])
    el, b = locator.locate(np.vstack([outside, inside]))
    np.testing.assert_array_equal(el[:3], -1)
    assert el[3] >= 0
    assert np.all(b[:3].min(axis=1) < 0)  # barycentrics of the closest candidate
    np.testing.assert_allclose(b.sum(axis=1), 1.0, atol=1e-12)
    # Just outside the front face: the closest candidate touches the front face.
    best, bb, ins = locator.locate_nearest(outside[:1])
    assert not ins[0] and best[0] >= 0
    assert np.isin(phantom.tets[best[0]], phantom.node_set("front")).sum() >= 2
    with pytest.raises(
        PointOutsideMeshError, match=r"3 points are outside the mesh: indices 0, 1, 2"
    ) as exc:
        locator.locate(np.vstack([outside, inside]), strict=True)
    np.testing.assert_array_equal(exc.value.indices, [0, 1, 2])


def test_barycentric_and_interpolate_linear_field(phantom, locator):
    rng = np.random.default_rng(4)
    pts = rng.uniform([1, 1, 1], [89, 69, 59], (400, 3))
    el, b = locator.locate(pts)
    np.testing.assert_allclose(
        barycentric_coordinates(phantom.nodes, phantom.tets, el, pts), b, atol=1e-12
    )
    # P1 interpolation of a linear field is exact.
    a = np.array([[1.0, -2.0, 0.5], [0.3, 0.0, 4.0]])
    field = phantom.nodes @ a.T + np.array([7.0, -1.0])  # (n, 2)
    np.testing.assert_allclose(
        interpolate(field, phantom.tets, el, b), pts @ a.T + [7.0, -1.0], atol=1e-9
    )
    scalar = interpolate(field[:, 0], phantom.tets, el, b)
    assert scalar.shape == (400,)
    # Element -1 interpolates to NaN; barycentric_coordinates refuses it.
    el2 = el.copy()
    el2[0] = -1
    out = interpolate(field, phantom.tets, el2, b)
    assert np.isnan(out[0]).all() and np.isfinite(out[1:]).all()
    with pytest.raises(ValueError, match="points 0"):
        barycentric_coordinates(phantom.nodes, phantom.tets, el2, pts)


def test_lazy_locator_gives_the_eager_answers_and_inverts_only_what_it_tries(phantom):
    """``lazy=True`` inverts the edge matrices of the candidates a query tries, not of every
    element: bitwise the eager locator's answers, inside and outside, on a sheared mesh."""
    rng = np.random.default_rng(4)
    x = phantom.nodes + 0.05 * phantom.nodes[:, [1, 2, 0]]  # an affine deformation
    eager = PointLocator(x, phantom.tets)
    lazy = PointLocator(x, phantom.tets, lazy=True)
    assert not lazy._have.any()
    lo, hi = x.min(axis=0) - 3.0, x.max(axis=0) + 3.0
    pts = rng.uniform(lo, hi, (40, 3))  # some inside, some just outside
    a, b = eager.locate_nearest(pts), lazy.locate_nearest(pts)
    assert 0 < a[2].sum() < pts.shape[0]
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)
    assert 0 < lazy._have.sum() < 0.5 * phantom.n_elements
    np.testing.assert_array_equal(lazy._inv[lazy._have], eager._inv[lazy._have])


def test_a_lazy_locator_compares_few_points_with_every_centroid(phantom):
    """A lazy locator asked about a few points (the tip, a station) finds their nearest
    centroids by comparing with every one, without a k-d tree: the eager locator's answers
    bitwise, inside and outside; a larger query builds the tree and still agrees."""
    rng = np.random.default_rng(5)
    x = phantom.nodes + 0.05 * phantom.nodes[:, [2, 0, 1]]
    eager = PointLocator(x, phantom.tets)
    lazy = PointLocator(x, phantom.tets, lazy=True)
    lo, hi = x.min(axis=0) - 3.0, x.max(axis=0) + 3.0
    few = rng.uniform(lo, hi, (PointLocator.brute_force_points, 3))
    a, b = eager.locate_nearest(few), lazy.locate_nearest(few)
    assert 0 < a[2].sum() < few.shape[0]
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)
    assert lazy._tree_value is None
    # the candidates themselves: the k nearest centroids in order, as the tree gives them
    dist, cand = lazy._nearest(few, 8)
    d_ref, c_ref = eager._tree.query(few, k=8)
    np.testing.assert_array_equal(cand, c_ref)
    np.testing.assert_allclose(dist, d_ref, rtol=1e-12)
    many = rng.uniform(lo, hi, (3 * PointLocator.brute_force_points, 3))
    for u, v in zip(eager.locate_nearest(many), lazy.locate_nearest(many), strict=True):
        np.testing.assert_array_equal(u, v)
    assert lazy._tree_value is not None


def test_locating_in_the_displaced_mesh_through_the_reference_one(phantom, locator, monkeypatch):
    """``locate_displaced`` gives the answers of a locator built on the displaced mesh: points
    strictly inside known displaced elements are found in them with their barycentrics, and
    map back to the reference points those barycentrics give, without searching the whole
    displaced mesh; points outside it get that search's answers bitwise."""
    X = phantom.nodes
    c = X.mean(axis=0)
    # a smooth, strongly non-affine displacement (gradient up to about 0.5), up to 8 mm
    u = 8.0 * np.exp(-(((X - c) / 15.0) ** 2).sum(axis=1))[:, None] * np.array([0.6, 0.0, 0.8])
    x = X + u
    elements, bary, points = _known_points(phantom, 300, seed=7)
    points = np.einsum("pj,pjk->pk", bary, x[phantom.tets[elements]])
    built = []
    original_init = PointLocator.__init__

    def counting_init(self, *args, **kwargs):
        built.append(1)
        original_init(self, *args, **kwargs)

    monkeypatch.setattr(PointLocator, "__init__", counting_init)
    el, b, inside = locator.locate_displaced(u, points)
    assert not built  # the fixed point settled every point
    assert inside.all()
    np.testing.assert_array_equal(el, elements)
    np.testing.assert_allclose(b, bary, rtol=0, atol=1e-10)
    # the first guesses walked to from given (here random) elements: the same answers
    seeds = np.random.default_rng(9).integers(0, phantom.n_elements, points.shape[0])
    el_s, b_s, inside_s = locator.locate_displaced(u, points, seeds=seeds)
    assert not built and inside_s.all()
    np.testing.assert_array_equal(el_s, elements)
    np.testing.assert_allclose(b_s, bary, rtol=0, atol=1e-10)
    monkeypatch.setattr(PointLocator, "__init__", original_init)
    # outside the displaced mesh (beyond its faces): the whole search's answers
    rng = np.random.default_rng(8)
    lo, hi = x.min(axis=0) - 3.0, x.max(axis=0) + 3.0
    pts = rng.uniform(lo, hi, (60, 3))
    full = PointLocator(x, phantom.tets)
    a = full.locate_nearest(pts)
    d = locator.locate_displaced(u, pts)
    assert 0 < a[2].sum() < pts.shape[0]
    np.testing.assert_array_equal(a[2], d[2])
    out = ~a[2]
    for p_, q_ in zip(a, d, strict=True):
        np.testing.assert_array_equal(p_[out], q_[out])
    # inside points of the random set: the same displaced point from the element found
    ins = a[2]
    np.testing.assert_allclose(
        np.einsum("pj,pjk->pk", d[1][ins], x[phantom.tets[d[0][ins]]]), pts[ins], atol=1e-9
    )


def test_face_neighbours_share_the_face_opposite_the_vertex(phantom):
    from needleplan.mesh.locate import face_neighbours

    nb = face_neighbours(phantom.tets)
    e, i = np.nonzero(nb >= 0)
    f = nb[e, i]
    # the face of e without its vertex i is a face of f, and f's neighbour across it is e
    face = phantom.tets[e][i[:, None] != np.arange(4)].reshape(-1, 3)
    assert all(set(a) <= set(b) for a, b in zip(face, phantom.tets[f], strict=True))
    back = (nb[f] == e[:, None]).sum(axis=1)
    np.testing.assert_array_equal(back, 1)
    # the faces without a neighbour are the mesh's boundary
    assert int((nb < 0).sum()) == phantom.boundary_faces().shape[0]


def test_walking_from_seeds_finds_what_the_search_finds(phantom, locator, monkeypatch):
    """locate_from: the points of known elements from far seeds, by walking alone (the box is
    convex); points outside, and walks cut short, get the search's answer."""
    elements, bary, points = _known_points(phantom, 400, seed=7)
    rng = np.random.default_rng(8)
    seeds = rng.integers(0, phantom.n_elements, points.shape[0])
    walker = PointLocator(phantom)
    searched = []
    search = walker.locate_nearest
    monkeypatch.setattr(walker, "locate_nearest", lambda p, tol=1e-9: searched.append(len(p)))
    found, b, inside = walker.locate_from(points, seeds)
    assert searched == []
    monkeypatch.setattr(walker, "locate_nearest", search)
    assert inside.all()
    np.testing.assert_array_equal(found, elements)
    np.testing.assert_allclose(b, bary, rtol=0, atol=1e-10)
    # a ball of lattice points about each of a few centres, some of it outside the box
    lo, hi = phantom.nodes.min(axis=0), phantom.nodes.max(axis=0)
    centres = np.array([lo + 0.5 * (hi - lo), lo + [1.0, 1.0, 1.0], [lo[0] + 3.0, hi[1], 30.0]])
    k = np.arange(-3, 4) * 2.0
    offsets = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = (centres[:, None, :] + offsets[None]).reshape(-1, 3)
    centre_el, _, _ = locator.locate_nearest(centres)
    for steps in (48, 1):
        seeds = np.repeat(centre_el, offsets.shape[0])
        el, lam, ins = locator.locate_from(pts, seeds, max_steps=steps)
        el_s, lam_s, ins_s = locator.locate_nearest(pts)
        np.testing.assert_array_equal(ins, ins_s)
        assert 0 < ins.sum() < pts.shape[0]
        x = np.einsum("pa,pai->pi", lam[ins], phantom.nodes[phantom.tets[el[ins]]])
        np.testing.assert_allclose(x, pts[ins], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(el[~ins], el_s[~ins])
    with pytest.raises(ValueError, match="seeds"):
        locator.locate_from(pts, centre_el)


def test_the_compiled_walk_takes_the_numpy_walks_steps(phantom, locator):
    """walk_to_points compiled (numba) and as a numpy loop: the same elements and outcomes,
    barycentrics equal to round-off, including walks cut short and points outside."""
    pytest.importorskip("numba")
    from needleplan.mesh.walk import walk_to_points

    rng = np.random.default_rng(11)
    lo, hi = phantom.nodes.min(axis=0) - 5.0, phantom.nodes.max(axis=0) + 5.0
    pts = rng.uniform(lo, hi, (500, 3))
    seeds = rng.integers(-1, phantom.n_elements, pts.shape[0])
    args = (locator._inv, locator._origin, locator._neighbours, pts, seeds)
    for steps in (48, 3):
        el_c, lam_c, ok_c = walk_to_points(*args, max_steps=steps, compiled=True)
        el_n, lam_n, ok_n = walk_to_points(*args, max_steps=steps, compiled=False)
        np.testing.assert_array_equal(ok_c, ok_n)
        assert 0 < ok_c.sum() < pts.shape[0]
        np.testing.assert_array_equal(el_c[ok_c], el_n[ok_n])
        np.testing.assert_allclose(lam_c[ok_c], lam_n[ok_n], rtol=0, atol=1e-12)
    assert not ok_c[seeds < 0].any()
    with pytest.raises(ValueError, match="below"):
        locator.locate_from(pts[:2], np.array([0, phantom.n_elements]))


def test_the_compiled_displaced_location_gives_the_numpy_answers(phantom, monkeypatch):
    """locate_displaced with seeds compiled (numba) and in numpy: the same outcomes, elements
    and (to round-off) barycentrics, for points inside, outside and across the displaced
    boundary, walks that leave the mesh included (those the numpy path finishes)."""
    pytest.importorskip("numba")
    import needleplan.mesh.locate as locate

    X = phantom.nodes
    c = X.mean(axis=0)
    u = 6.0 * np.exp(-(((X - c) / 12.0) ** 2).sum(axis=1))[:, None] * np.array([0.0, 0.6, 0.8])
    x = X + u
    rng = np.random.default_rng(12)
    lo, hi = x.min(axis=0) - 2.0, x.max(axis=0) + 2.0
    pts = np.vstack([rng.uniform(lo, hi, (300, 3)), c + rng.normal(scale=4.0, size=(100, 3))])
    seeds = rng.integers(0, phantom.n_elements, pts.shape[0])
    compiled = PointLocator(phantom).locate_displaced(u, pts, seeds=seeds)
    monkeypatch.setattr(locate, "numba_kernel", lambda *a: None)
    plain = PointLocator(phantom).locate_displaced(u, pts, seeds=seeds)
    np.testing.assert_array_equal(compiled[2], plain[2])
    inside = plain[2]
    assert 0 < inside.sum() < pts.shape[0]
    # a point on a face shared by two elements may be found in either: compare positions
    for el_, b_ in (compiled[:2], plain[:2]):
        back = np.einsum("pa,pai->pi", b_[inside], x[phantom.tets[el_[inside]]])
        np.testing.assert_allclose(back, pts[inside], rtol=0, atol=1e-9)
    same = compiled[0] == plain[0]
    assert same[inside].mean() > 0.99
    np.testing.assert_allclose(compiled[1][same], plain[1][same], rtol=0, atol=1e-12)


@pytest.mark.parametrize("lazy", [False, True], ids=["eager", "lazy"])
def test_a_locator_with_moved_nodes_is_the_one_built_for_the_moved_mesh(phantom, lazy):
    """``move_nodes`` (the paper's mesh adaptation moves a node at every relocation) updates
    the elements around the moved nodes only, and leaves the locator equal, array for array
    and answer for answer, to one built afresh; the caller's nodes array is not written."""
    rng = np.random.default_rng(7)
    nodes = phantom.nodes.copy()
    before = nodes.copy()
    loc = PointLocator(nodes, phantom.tets, lazy=lazy)
    interior = np.flatnonzero(
        np.all((nodes > nodes.min(axis=0) + 1.0) & (nodes < nodes.max(axis=0) - 1.0), axis=1)
    )
    pts = rng.uniform(nodes.min(axis=0) - 2.0, nodes.max(axis=0) + 2.0, (30, 3))
    loc.locate_nearest(pts)  # inverses and reach in use before the move
    moved = nodes.copy()
    for node in rng.choice(interior, 3, replace=False):  # one at a time, as relocations do
        moved[node] += rng.uniform(-0.8, 0.8, 3)
        loc.move_nodes([node], moved[node][None, :])
    np.testing.assert_array_equal(nodes, before)
    fresh = PointLocator(moved, phantom.tets, lazy=lazy)
    np.testing.assert_array_equal(loc.nodes, fresh.nodes)
    np.testing.assert_array_equal(loc._centroids, fresh._centroids)
    np.testing.assert_array_equal(loc._origin, fresh._origin)
    assert loc._reach == fresh._reach
    if not lazy:
        np.testing.assert_array_equal(loc._inv, fresh._inv)
    for a, b in zip(loc.locate_nearest(pts), fresh.locate_nearest(pts), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(loc._inv[loc._have], fresh._inv[loc._have])


def test_a_meshs_shared_locator_is_built_once_and_never_moved(phantom):
    """shared_locator: one locator per mesh object, with the answers of a fresh one; it goes
    with its mesh; it refuses to move nodes (every simulation on the mesh shares it)."""
    import gc
    import weakref

    from needleplan.mesh import TetMesh
    from needleplan.mesh.locate import shared_locator

    a = shared_locator(phantom)
    assert shared_locator(phantom) is a
    _, _, points = _known_points(phantom, 50, seed=3)
    fresh = PointLocator(phantom)
    for x, y in zip(a.locate_nearest(points), fresh.locate_nearest(points), strict=True):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(RuntimeError, match="cannot move"):
        a.move_nodes([0], phantom.nodes[:1] + 0.1)
    other = TetMesh(phantom.nodes, phantom.tets)
    gone = weakref.ref(shared_locator(other))
    assert gone() is not a
    del other
    gc.collect()
    assert gone() is None  # the locator went with its mesh (it does not keep it alive)
