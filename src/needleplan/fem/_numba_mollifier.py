"""The compiled weight rows of :func:`needleplan.fem.mollifier.mollified_weights_for_radii`.

Imported only when numba is installed. After the ball's quadrature points are located, the
numpy path turns them into a CSR matrix in some twenty small array operations per radius
(about 0.3 ms for a needle step's one or two new stations at the paper's resolution, a tenth
of what a step spends outside its solves); this is one compiled pass that gives the same
matrix to the bit. Bitwise equality needs numpy's order of summation: a duplicate entry's
value is what ``np.add.reduceat`` makes of its terms (taken in their order of appearance),
the first term plus the pairwise sum of the others (:func:`pairwise_sum`, numpy's blocked
summation). Module-level, so that numba's on-disk cache serves it to the next process.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _block_sum(a, lo, n):
    """The pairwise sum (numpy's) of ``a[lo:lo + n]`` for n <= 128: eight running sums."""
    if n < 8:
        s = 0.0
        for i in range(n):
            s += a[lo + i]
        return s
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    stop = n - n % 8
    while i < stop:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    s = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        s += a[lo + i]
        i += 1
    return s


@numba.njit(cache=True, nogil=True)
def pairwise_sum(a, lo, n):
    """Sum of ``a[lo:lo + n]`` in numpy's pairwise order.

    numpy splits a run longer than 128 at half its length (rounded down to a multiple of 8)
    and adds the halves' sums, the left one first. The same tree is walked here on an
    explicit stack (numba's on-disk cache does not keep recursive functions).
    """
    if n <= 128:
        return _block_sum(a, lo, n)
    f_lo = np.empty(64, dtype=np.int64)
    f_n = np.empty(64, dtype=np.int64)
    f_right = np.zeros(64, dtype=np.bool_)  # whether the frame waits for its right half
    f_left = np.empty(64)  # the frame's left half's sum
    f_lo[0], f_n[0] = lo, n
    top = 1
    value = 0.0
    arrived = False  # ``value`` is the sum of the top frame's child just finished
    while True:
        t = top - 1
        m = f_n[t]
        half = m // 2
        half -= half % 8
        if m <= 128:  # a block
            value = _block_sum(a, f_lo[t], m)
            top -= 1
            arrived = True
        elif not arrived:  # first visit: the left half
            f_right[t] = False
            f_lo[top], f_n[top] = f_lo[t], half
            top += 1
            continue
        elif not f_right[t]:  # the left half's sum arrived: the right half
            f_left[t] = value
            f_right[t] = True
            f_lo[top], f_n[top] = f_lo[t] + half, m - half
            top += 1
            arrived = False
            continue
        else:  # both halves summed
            value = f_left[t] + value
            top -= 1
        if top == 0:
            return value


@numba.njit(cache=True, nogil=True)
def weight_rows(elem, bary, inside, qw, row_sum, tets):
    """CSR arrays (indptr, indices, data) of the weights of k balls of q points each.

    ``elem`` (k q,), ``bary`` (k q, 4), ``inside`` (k q,) bool: the located quadrature points,
    ball by ball; ``qw`` (q,): the quadrature weights; ``row_sum`` (k,): each ball's sum of
    ``qw`` over its points inside (numpy's, > 0); ``tets`` (m, 4). Row j holds
    ``sum_p bary_pa qw_p / row_sum_j`` over its points p at their elements' nodes a, the zero
    products left out, the columns ascending (the numpy path's entries, values and order).
    """
    q = qw.shape[0]
    k = row_sum.shape[0]
    indptr = np.zeros(k + 1, dtype=np.int64)
    indices = np.empty(4 * q * k, dtype=np.int64)
    data = np.empty(4 * q * k)
    cols = np.empty(4 * q, dtype=np.int64)
    vals = np.empty(4 * q)
    terms = np.empty(4 * q)
    nnz = 0
    for j in range(k):
        count = 0
        for i in range(q):
            p = j * q + i
            w = qw[i] * (1.0 if inside[p] else 0.0)
            w = w / row_sum[j]
            e = elem[p]
            for a in range(4):
                v = bary[p, a] * w
                if v != 0.0:
                    cols[count] = tets[e, a]
                    vals[count] = v
                    count += 1
        order = np.argsort(cols[:count], kind="mergesort")  # stable: order of appearance
        start = 0
        while start < count:
            col = cols[order[start]]
            stop = start + 1
            while stop < count and cols[order[stop]] == col:
                stop += 1
            for t in range(stop - start):
                terms[t] = vals[order[start + t]]
            indices[nnz] = col
            data[nnz] = terms[0] + pairwise_sum(terms, 1, stop - start - 1)
            nnz += 1
            start = stop
        indptr[j + 1] = nnz
    return indptr, indices[:nnz].copy(), data[:nnz].copy()
