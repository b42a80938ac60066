"""The numba walk of :mod:`needleplan.mesh.walk` (imported only when numba is installed).

A module-level function, so that numba's on-disk cache finds it again in the next process.
"""

from __future__ import annotations

import numba


@numba.njit(cache=True, nogil=True, inline="always")
def walk_point(inv, origin, neighbours, x0, x1, x2, e, tol, max_steps):
    """One visibility walk from element ``e`` to the point (x0, x1, x2).

    Returns (found, element, l0, l1, l2, l3): the element it ended in and the point's
    barycentrics there (found), or where it stopped (left the mesh: element -1, or out of
    steps).
    """
    l0 = l1 = l2 = l3 = 0.0
    for _ in range(max_steps):
        if e < 0:
            break
        d0, d1, d2 = x0 - origin[e, 0], x1 - origin[e, 1], x2 - origin[e, 2]
        l1 = inv[e, 0, 0] * d0 + inv[e, 0, 1] * d1 + inv[e, 0, 2] * d2
        l2 = inv[e, 1, 0] * d0 + inv[e, 1, 1] * d1 + inv[e, 1, 2] * d2
        l3 = inv[e, 2, 0] * d0 + inv[e, 2, 1] * d1 + inv[e, 2, 2] * d2
        l0 = 1.0 - (l1 + l2 + l3)
        worst, lowest = 0, l0
        if l1 < lowest:
            worst, lowest = 1, l1
        if l2 < lowest:
            worst, lowest = 2, l2
        if l3 < lowest:
            worst, lowest = 3, l3
        if lowest >= -tol:
            return True, e, l0, l1, l2, l3
        e = neighbours[e, worst]
    return False, e, l0, l1, l2, l3


@numba.njit(cache=True, nogil=True)
def walk(inv, origin, neighbours, points, seeds, tol, max_steps, elements, bary, done):
    for k in range(points.shape[0]):
        e = seeds[k]
        x0, x1, x2 = points[k, 0], points[k, 1], points[k, 2]
        if e < 0 or not (abs(x0) < 1e150 and abs(x1) < 1e150 and abs(x2) < 1e150):
            continue
        found, e, l0, l1, l2, l3 = walk_point(
            inv, origin, neighbours, x0, x1, x2, e, tol, max_steps
        )
        if found:
            elements[k] = e
            bary[k, 0], bary[k, 1], bary[k, 2], bary[k, 3] = l0, l1, l2, l3
            done[k] = True


@numba.njit(cache=True, nogil=True)
def locate_displaced(
    inv, origin, neighbours, tets, nodes, u, points, seeds, tol, max_steps, iterations,
    elements, bary, done,
):
    """The fixed point ``X <- p - u(X)`` of :meth:`PointLocator.locate_displaced`, walked.

    Per point: walk from its seed to the guess in the reference mesh, verify the point in that
    element as displaced (barycentrics from the displaced edge matrix), and if it is not there
    guess again from the displacement interpolated at the guess. ``done`` stays False where a
    walk leaves the mesh or runs out of steps, a displaced element is degenerate, or the
    iterations run out: the caller locates those points as without this kernel.
    """
    for k in range(points.shape[0]):
        p0, p1, p2 = points[k, 0], points[k, 1], points[k, 2]
        if not (abs(p0) < 1e150 and abs(p1) < 1e150 and abs(p2) < 1e150):
            continue
        g0, g1, g2 = p0, p1, p2
        e = seeds[k]
        for _ in range(iterations):
            # the walk to the guess in the reference mesh
            found, e, l0, l1, l2, l3 = walk_point(
                inv, origin, neighbours, g0, g1, g2, e, tol, max_steps
            )
            if not found:
                break  # the caller searches
            # the element as displaced: its edge matrix and the point's barycentrics in it
            a, b, c, d = tets[e, 0], tets[e, 1], tets[e, 2], tets[e, 3]
            x00 = nodes[a, 0] + u[a, 0]
            x01 = nodes[a, 1] + u[a, 1]
            x02 = nodes[a, 2] + u[a, 2]
            m00 = nodes[b, 0] + u[b, 0] - x00
            m10 = nodes[b, 1] + u[b, 1] - x01
            m20 = nodes[b, 2] + u[b, 2] - x02
            m01 = nodes[c, 0] + u[c, 0] - x00
            m11 = nodes[c, 1] + u[c, 1] - x01
            m21 = nodes[c, 2] + u[c, 2] - x02
            m02 = nodes[d, 0] + u[d, 0] - x00
            m12 = nodes[d, 1] + u[d, 1] - x01
            m22 = nodes[d, 2] + u[d, 2] - x02
            c00 = m11 * m22 - m12 * m21
            c01 = m02 * m21 - m01 * m22
            c02 = m01 * m12 - m02 * m11
            det = m00 * c00 + m10 * c01 + m20 * c02
            if not abs(det) > 0.0:
                break
            q0, q1, q2 = p0 - x00, p1 - x01, p2 - x02
            c10 = m12 * m20 - m10 * m22
            c11 = m00 * m22 - m02 * m20
            c12 = m02 * m10 - m00 * m12
            c20 = m10 * m21 - m11 * m20
            c21 = m01 * m20 - m00 * m21
            c22 = m00 * m11 - m01 * m10
            k1 = (c00 * q0 + c01 * q1 + c02 * q2) / det
            k2 = (c10 * q0 + c11 * q1 + c12 * q2) / det
            k3 = (c20 * q0 + c21 * q1 + c22 * q2) / det
            k0 = 1.0 - (k1 + k2 + k3)
            if min(min(k0, k1), min(k2, k3)) >= -tol:
                elements[k] = e
                bary[k, 0], bary[k, 1], bary[k, 2], bary[k, 3] = k0, k1, k2, k3
                done[k] = True
                break
            # the next guess: p minus the displacement interpolated at the guess
            g0 = p0 - (l0 * u[a, 0] + l1 * u[b, 0] + l2 * u[c, 0] + l3 * u[d, 0])
            g1 = p1 - (l0 * u[a, 1] + l1 * u[b, 1] + l2 * u[c, 1] + l3 * u[d, 1])
            g2 = p2 - (l0 * u[a, 2] + l1 * u[b, 2] + l2 * u[c, 2] + l3 * u[d, 2])
