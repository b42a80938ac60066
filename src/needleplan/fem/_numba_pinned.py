"""The numba pass of :mod:`needleplan.fem.pinned` (imported only when numba is installed).

Module-level functions, so that numba's on-disk cache finds them again in the next process
(see :mod:`needleplan.fem._numba_elements`).
"""

from __future__ import annotations

import numba


@numba.njit(cache=True, nogil=True, inline="always")
def add_row(indptr, indices, data, r, offset, i, new, pinned, p, end, U_indices, out):
    """Add row r's kept upper entries (columns ``new[offset + c]``) into row i of U.

    Returns where the walk along U's row stopped, or -1 for an entry outside U.
    """
    for q in range(indptr[r], indptr[r + 1]):
        j = new[offset + indices[q]]
        if j < i or pinned[j]:
            continue
        while p < end and U_indices[p] < j:
            p += 1
        if p == end or U_indices[p] != j:
            return -1
        out[p] += data[q]
    return p


@numba.njit(cache=True, nogil=True)
def fill(
    L_indptr, L_indices, L_data, T_indptr, T_indices, T_data, trailing, new, pinned,
    U_indptr, U_indices, out,
):  # fmt: skip
    """Add the kept upper entries of [[L, T], [T^T, diag(trailing)]] into out.

    False if one lies outside the pattern U (or a kept trailing row has no diagonal in U).
    """
    n_lead = L_indptr.shape[0] - 1
    for r in range(new.shape[0]):
        i = new[r]
        if i < 0 or pinned[i]:
            continue
        p = U_indptr[i]
        end = U_indptr[i + 1]
        if r >= n_lead:  # a trailing row: its coupling lies below the diagonal
            if p == end or U_indices[p] != i:
                return False
            out[p] += trailing[r - n_lead]
            continue
        # the row of L, then that of T (its columns follow L's in the block)
        p = add_row(L_indptr, L_indices, L_data, r, 0, i, new, pinned, p, end, U_indices, out)
        if p >= 0:
            p = add_row(
                T_indptr, T_indices, T_data, r, n_lead, i, new, pinned, p, end, U_indices, out
            )
        if p < 0:
            return False
    return True
