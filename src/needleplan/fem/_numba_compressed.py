"""Compiled gathers of :mod:`needleplan.fem.compressed` (imported only when numba is installed).

A needle step selects its springs' columns several times and appends a station's columns
once; in numpy each is some fifteen small array operations (tens of microseconds each at a
needle step's sizes). These give the same arrays in one pass. Module-level, so that numba's
on-disk cache serves them to the next process.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def gather_columns(indptr, indices, data, idx):
    """The CSC arrays of columns ``idx`` of a CSC matrix: (lengths, indices, data)."""
    m = idx.shape[0]
    lengths = np.empty(m, dtype=np.int64)
    total = 0
    for i in range(m):
        c = idx[i]
        lengths[i] = indptr[c + 1] - indptr[c]
        total += lengths[i]
    out_indices = np.empty(total, dtype=indices.dtype)
    out_data = np.empty(total, dtype=data.dtype)
    pos = 0
    for i in range(m):
        start = indptr[idx[i]]
        for t in range(lengths[i]):
            out_indices[pos] = indices[start + t]
            out_data[pos] = data[start + t]
            pos += 1
    return lengths, out_indices, out_data


@numba.njit(cache=True, nogil=True)
def outer_columns(a_indptr, a_indices, a_data, b_indptr, b_indices, b_data, which, vectors):
    """Columns ``w (x) e`` of the rows of two CSR matrices A, B (k rows) times 3-vectors.

    Column ``Q j + q`` (Q = len(which)) is row j of A (``which[q] == 0``) or of B times
    ``vectors[q]`` (3,): entries ``3 a + c`` with values ``w_a e_c`` in the row's order of
    columns, zero products left out. Returns (counts (Q k,), rows, values) in column order.
    """
    n_q = which.shape[0]
    k = a_indptr.shape[0] - 1
    cap = 0
    for q in range(n_q):
        cap += 3 * (a_indptr[k] if which[q] == 0 else b_indptr[k])
    counts = np.zeros(n_q * k, dtype=np.int64)
    rows = np.empty(cap, dtype=np.int64)
    values = np.empty(cap)
    n = 0
    for j in range(k):
        for q in range(n_q):
            start = n
            if which[q] == 0:
                lo, hi = a_indptr[j], a_indptr[j + 1]
            else:
                lo, hi = b_indptr[j], b_indptr[j + 1]
            for p in range(lo, hi):
                if which[q] == 0:
                    node, w = a_indices[p], a_data[p]
                else:
                    node, w = b_indices[p], b_data[p]
                for c in range(3):
                    v = w * vectors[q, c]
                    if v != 0.0:
                        rows[n] = 3 * node + c
                        values[n] = v
                        n += 1
            counts[n_q * j + q] = n - start
    return counts, rows[:n].copy(), values[:n].copy()
