"""The compiled frame rotation of :class:`needleplan.fem.constraints.NodalConstraints`.

Imported only when numba is installed. Turning a vector's components at the needle's nodes
into their local frames (and back) happens several times per Newton iteration of the paper's
nodal needle; numpy's stacked 3 x 3 products cost about 10 us a call there, mostly overhead.
Module-level, so that numba's on-disk cache serves it to the next process.
"""

from __future__ import annotations

import numba


@numba.njit(cache=True, nogil=True)
def rotate_nodes(vec, nodes, frames, transpose, out):
    """``out = vec`` (3n,) with each node ``nodes[k]``'s components turned by ``frames[k]``.

    ``frames[k]`` (3, 3) has the local axes as rows: ``R v`` (global -> local), or with
    ``transpose`` ``R^T v`` (local -> global).
    """
    out[:] = vec
    for k in range(nodes.shape[0]):
        i = 3 * nodes[k]
        x, y, z = vec[i], vec[i + 1], vec[i + 2]
        for j in range(3):
            if transpose:
                out[i + j] = frames[k, 0, j] * x + frames[k, 1, j] * y + frames[k, 2, j] * z
            else:
                out[i + j] = frames[k, j, 0] * x + frames[k, j, 1] * y + frames[k, j, 2] * z
