"""The numba walk of :mod:`needleplan.mesh.walk` (imported only when numba is installed).

A module-level function, so that numba's on-disk cache finds it again in the next process.
"""

from __future__ import annotations

import numba


@numba.njit(cache=True, nogil=True)
def walk(inv, origin, neighbours, points, seeds, tol, max_steps, elements, bary, done):
    for k in range(points.shape[0]):
        e = seeds[k]
        x0, x1, x2 = points[k, 0], points[k, 1], points[k, 2]
        if e < 0 or not (abs(x0) < 1e150 and abs(x1) < 1e150 and abs(x2) < 1e150):
            continue
        for _ in range(max_steps):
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
                elements[k] = e
                bary[k, 0], bary[k, 1], bary[k, 2], bary[k, 3] = l0, l1, l2, l3
                done[k] = True
                break
            e = neighbours[e, worst]
            if e < 0:
                break
