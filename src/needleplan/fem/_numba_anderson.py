"""The compiled step of :class:`needleplan.fem.acceleration.AndersonMixing` (numba only).

Imported only when numba is installed. One Anderson step on a ring of ``depth`` difference
slots, in one compiled call: the plain numpy step spends about 0.1 ms in some thirty small
array operations at the paper's resolution (1710 unknowns), a tenth of a Newton iteration
there. Module-level, so that numba's on-disk cache serves it to the next process.
"""

from __future__ import annotations

import numba
import numpy as np

PLAIN, MIXED, RESET = 0, 1, 2


@numba.njit(cache=True, nogil=True)
def anderson_step(x, g, last, ring, gram, state, max_growth, out):
    """One step: records (x, g), writes the step to ``out`` (n,), returns PLAIN/MIXED/RESET.

    ``last`` (2, n): the last iterate and its plain step; ``ring`` (2, depth, n): the
    differences dX + dG and dG per slot; ``gram`` (depth, depth): dG^T dG by slots;
    ``state`` (3,) int64: [differences held, oldest slot, whether ``last`` holds a pair].
    PLAIN: ``out`` is g (nothing to mix, or no direction kept); RESET: the mixed step was not
    trusted (non-finite or longer than ``max_growth`` times g): ``out`` is g, and the caller
    forgets the differences (``last`` already holds x, g).
    """
    n = x.shape[0]
    depth = gram.shape[0]
    count, head, has_last = state[0], state[1], state[2]
    if has_last:
        if count == depth:
            slot = head  # the oldest difference makes room
            head = (head + 1) % depth
            count -= 1
        else:
            slot = (head + count) % depth
        for i in range(n):
            dg = g[i] - last[1, i]
            ring[1, slot, i] = dg
            ring[0, slot, i] = (x[i] - last[0, i]) + dg
        count += 1
        for j in range(count):
            s = (head + j) % depth
            acc = 0.0
            for i in range(n):
                acc += ring[1, s, i] * ring[1, slot, i]
            gram[slot, s] = acc
            gram[s, slot] = acc
    for i in range(n):
        last[0, i] = x[i]
        last[1, i] = g[i]
    state[0], state[1], state[2] = count, head, 1
    for i in range(n):
        out[i] = g[i]
    if count == 0:
        return PLAIN
    G = np.empty((count, count))
    slots = np.empty(count, dtype=np.int64)
    for a in range(count):
        slots[a] = (head + a) % depth
    for a in range(count):
        for b in range(count):
            G[a, b] = gram[slots[a], slots[b]]
    lam, V = np.linalg.eigh(G)
    cut = 1e-14 * max(lam[count - 1], 0.0)
    rhs = np.zeros(count)
    for a in range(count):
        acc = 0.0
        for i in range(n):
            acc += ring[1, slots[a], i] * g[i]
        rhs[a] = acc
    gamma = np.zeros(count)
    kept = 0
    for k in range(count):
        if lam[k] > cut:
            kept += 1
            c = 0.0
            for a in range(count):
                c += V[a, k] * rhs[a]
            c /= lam[k]
            for a in range(count):
                gamma[a] += V[a, k] * c
    if kept == 0:
        return PLAIN
    for a in range(count):
        ga = gamma[a]
        s = slots[a]
        for i in range(n):
            out[i] -= ga * ring[0, s, i]
    gg = 0.0
    dd = 0.0
    for i in range(n):
        gg += g[i] * g[i]
        dd += out[i] * out[i]
    if not (np.isfinite(dd) and np.sqrt(dd) <= max_growth * np.sqrt(gg)):
        for i in range(n):
            out[i] = g[i]
        return RESET
    return MIXED
