"""A kept factor of a reduced tangent, extended to a changed constrained set by bordering.

Elimination reduces a tangent ``K`` (3n, 3n, global components) to the free local dofs of a
constraint set: ``A = P^T K P`` with ``P = T[:, free]`` (n_f orthonormal columns; ``T`` the
per-node frames, :class:`~needleplan.fem.constraints.NodalConstraints`). When the set changes
at a few nodes (the needle picks up a node, a node sticks or slips), the new free space is the
old one less some directions ``C`` (newly prescribed) plus some new directions ``Q`` (newly
free), node by node. A factor of the old ``A0 = P0^T K P0`` then solves the new
``A1 = P1^T K P1`` exactly, for the same ``K``, through the bordered system::

    [ A0    B   Cy ] [y]   [P0^T g]        B  = P0^T K Q   (n_0, s)
    [ B^T   c   0  ] [z] = [Q^T g ]        c  = Q^T K Q    (s, s)
    [ Cy^T  0   0  ] [l]   [  0   ]        Cy = P0^T C     (n_0, r)

(``l``: multipliers of the removed directions), whose solution ``v = P0 y + Q z`` lies in
the new free space: ``x = P1^T v``. Eliminating ``y`` leaves the capacitance (Schur
complement) ``S = D - E^T A0^-1 E`` of size ``m = s + r`` (``E = [B, Cy]``,
``D = diag(c, 0)``): one solve with the kept factor per system, after ``m`` solves for
``Z = A0^-1 E`` (kept with the factor, by direction, for the next changes). Units are those of
the tangent (N/mm); vectors are node-major (3n,).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from needleplan.fem.constraints import NodalConstraints

Array = NDArray[np.float64]

__all__ = ["BorderedSolve", "changed_directions"]

_ONE = 1.0 - 1e-9  # singular values of the old-new overlap: 1 (shared) or 0 (not)
_ZERO = 1e-9


def _frames_at(
    c: NodalConstraints, nodes: NDArray[np.int64]
) -> tuple[Array, NDArray[np.bool_]]:
    """Frames (k, 3, 3) and prescribed masks (k, 3) at ``nodes`` (identity and none if free)."""
    frames = np.tile(np.eye(3), (nodes.size, 1, 1))
    mask = np.zeros((nodes.size, 3), dtype=bool)
    if c.nodes.size and nodes.size:
        order = np.argsort(c.nodes, kind="stable")
        at = np.searchsorted(c.nodes, nodes, sorter=order).clip(max=c.nodes.size - 1)
        held = c.nodes[order[at]] == nodes
        frames[held] = c.frames[order[at[held]]]
        mask[held] = c.prescribed[order[at[held]]]
    return frames, mask


def changed_directions(
    old: NodalConstraints, new: NodalConstraints
) -> tuple[NDArray[np.int64], list[tuple[int, Array]], list[tuple[int, Array]]] | None:
    """The nodes whose constraints changed, and the unit directions removed and added there.

    Returns ``(nodes, removed, added)``: the changed nodes (sorted), and lists of
    ``(node, direction (3,))`` in global components: at each changed node the old free space
    less the part it shares with the new, and the new less the shared part. None when a
    node's old and new free spaces overlap only partly (a turned frame that neither contains
    nor excludes the other's directions), which bordering does not cover.
    """
    both = np.union1d(old.nodes, new.nodes)
    f0, m0 = _frames_at(old, both)
    f1, m1 = _frames_at(new, both)
    differs = np.any(m0 != m1, axis=1) | np.any(np.abs(f0 - f1) > 1e-14, axis=(1, 2))
    removed: list[tuple[int, Array]] = []
    added: list[tuple[int, Array]] = []
    for k in np.flatnonzero(differs).tolist():
        i = int(both[k])
        if not np.any(np.abs(f0[k] - f1[k]) > 1e-14):  # the same frame: the masks differ
            removed += [(i, f0[k][j]) for j in np.flatnonzero(~m0[k] & m1[k]).tolist()]
            added += [(i, f0[k][j]) for j in np.flatnonzero(m0[k] & ~m1[k]).tolist()]
            continue
        B0 = f0[k][~m0[k]].T  # (3, k0): the old free local axes in global components
        B1 = f1[k][~m1[k]].T
        k0, k1 = B0.shape[1], B1.shape[1]
        if k0 == 3 or k1 == 3:  # one space is all of R^3: the other's complement differs
            removed += [(i, f1[k][j]) for j in np.flatnonzero(m1[k]).tolist()] if k0 == 3 else []
            added += [(i, f0[k][j]) for j in np.flatnonzero(m0[k]).tolist()] if k1 == 3 else []
            continue
        if k0 and k1:
            U, s, Vt = np.linalg.svd(B0.T @ B1)
        else:
            U, s, Vt = np.eye(k0), np.zeros(0), np.eye(k1)
        if np.any((s > _ZERO) & (s < _ONE)):
            return None
        shared = np.zeros(max(k0, k1), dtype=bool)
        shared[: s.size] = s >= _ONE
        for j in np.flatnonzero(~shared[:k0]).tolist():
            removed.append((i, B0 @ U[:, j]))
        for j in np.flatnonzero(~shared[:k1]).tolist():
            added.append((i, B1 @ Vt[j]))
    return both[differs], removed, added


def _free_axes(
    c: NodalConstraints, nodes: NDArray[np.int64], free: NDArray[np.int64]
) -> tuple[NDArray[np.int64], Array]:
    """Where the free dofs of ``nodes`` sit in ``free``, and their axes in global components.

    Returns the positions (k,) in ``free`` of the dofs at ``nodes`` and the matrix G
    (3 len(nodes), k) taking those local components to the nodes' global ones.
    """
    pos = np.flatnonzero(np.isin(free // 3, nodes))
    frames, _ = _frames_at(c, nodes)
    node_of = np.searchsorted(nodes, free[pos] // 3)
    G = np.zeros((3 * nodes.size, pos.size))
    for j, (k, comp) in enumerate(zip(node_of.tolist(), (free[pos] % 3).tolist(), strict=True)):
        G[3 * k : 3 * k + 3, j] = frames[k][comp]
    return pos, G


class BorderedSolve:
    """Solves the reduced tangent of ``new`` with a kept factor of that of ``old``.

    Parameters
    ----------
    base : solve of ``A0 = (T0^T K T0)[free0, free0]`` ((n_0,) or (n_0, k) right-hand sides).
    tangent : K (3n, 3n) N/mm, global components: the tangent ``base`` factored.
    old, new : the constraint sets of the factor and of the system to solve.
    max_rank : most directions (removed plus added) to border; beyond, ``ok`` is False.
    cache : ``A0^-1`` of bordering columns by direction, shared by the solves of one factor.

    Attributes
    ----------
    ok : whether the bordering applies (few enough directions, whole overlaps, a well
        conditioned capacitance matrix).
    rank : the number m of directions bordered.
    """

    def __init__(
        self,
        base: Callable[[Array], Array],
        tangent: sp.csr_matrix,
        old: NodalConstraints,
        new: NodalConstraints,
        max_rank: int,
        cache: dict[bytes, tuple[Array, Array]] | None = None,
    ) -> None:
        self.base, self.K, self.new = base, tangent, new
        self.single = bool(getattr(base, "single", False))
        n_dofs = tangent.shape[0]
        free0, free1 = old.free_dofs(n_dofs), new.free_dofs(n_dofs)
        self.pd1 = new.prescribed_dofs()
        self.free1 = free1
        self.n1 = free1.size
        self.ok = False
        self.rank = 0
        changes = changed_directions(old, new)
        if changes is None:
            return
        nodes, removed, added = changes
        self.rank = len(removed) + len(added)
        if self.rank > max_rank:
            return
        # the dofs of the unchanged nodes have the same local components in both sets
        self.pos0, G0 = _free_axes(old, nodes, free0)
        self.pos1, G1 = _free_axes(new, nodes, free1)
        self.same0 = np.setdiff1d(np.arange(free0.size), self.pos0, assume_unique=True)
        self.same1 = np.setdiff1d(np.arange(free1.size), self.pos1, assume_unique=True)
        if not np.array_equal(free0[self.same0], free1[self.same1]):
            return  # (cannot happen: the same constraints on the unchanged nodes)
        # the directions at the changed nodes' global components (3 len(nodes), .)
        where = {int(i): k for k, i in enumerate(nodes.tolist())}

        def at_nodes(dirs: list[tuple[int, Array]]) -> Array:
            out = np.zeros((3 * nodes.size, len(dirs)))
            for j, (i, d) in enumerate(dirs):
                out[3 * where[i] : 3 * where[i] + 3, j] = d
            return out

        Qc, Cc = at_nodes(added), at_nodes(removed)
        node_dofs = (3 * nodes[:, None] + np.arange(3)).ravel()
        self.s = s = len(added)
        keys = [b"a" + np.int64(i).tobytes() + d.tobytes() for i, d in added]
        keys += [b"r" + np.int64(i).tobytes() + d.tobytes() for i, d in removed]
        cache = {} if cache is None else cache
        missing = [j for j, k in enumerate(keys) if k not in cache]
        if missing:  # the columns of E = [P0^T K Q, P0^T C] not seen before, and their solves
            E_new = np.zeros((free0.size, len(missing)))
            for col, j in enumerate(missing):
                if j < s:
                    q = np.zeros(n_dofs)
                    q[node_dofs] = Qc[:, j]
                    E_new[:, col] = old.to_local(np.asarray(tangent @ q))[free0]
                else:
                    E_new[self.pos0, col] = G0.T @ Cc[:, j - s]
            Z_new = np.asarray(base(E_new)).reshape(free0.size, len(missing))
            for col, j in enumerate(missing):
                cache[keys[j]] = (E_new[:, col], Z_new[:, col])
        n0 = free0.size
        self.E = np.stack([cache[k][0] for k in keys], axis=1) if keys else np.zeros((n0, 0))
        self.Z = np.stack([cache[k][1] for k in keys], axis=1) if keys else np.zeros((n0, 0))
        D = np.zeros((self.rank, self.rank))
        if s:
            Q = np.zeros((n_dofs, s))
            Q[node_dofs] = Qc
            D[:s, :s] = Qc.T @ np.asarray(tangent @ Q)[node_dofs]
        S = D - self.E.T @ self.Z
        S = 0.5 * (S + S.T)
        self.S_inv = np.zeros((self.rank, self.rank))
        if self.rank:
            if not np.all(np.isfinite(S)):
                return
            lam, V = np.linalg.eigh(S)
            size = np.abs(lam)
            if not size.min() > 1e-10 * size.max():
                return
            self.S_inv = (V / lam) @ V.T
        # the changed nodes' components: new local -> old local, -> added, and back
        self.n0 = n0
        self.in_y = G0.T @ G1  # (len pos0, len pos1)
        self.in_z = Qc.T @ G1  # (s, len pos1)
        self.out_y = G1.T @ G0  # (len pos1, len pos0)
        self.out_z = G1.T @ Qc  # (len pos1, s)
        self.ok = True

    def __call__(self, b: Array) -> Array:
        """``A1^-1 b`` for b (n_1,) on the new free dofs."""
        b = np.asarray(b)
        b_ch = b[self.pos1]
        b_y = np.empty(self.n0)
        b_y[self.same0] = b[self.same1]
        b_y[self.pos0] = self.in_y @ b_ch
        y0 = np.asarray(self.base(b_y))
        rhs = -(self.E.T @ y0)
        rhs[: self.s] += self.in_z @ b_ch
        w = self.S_inv @ rhs
        y = y0 - self.Z @ w
        x = np.empty(self.n1)
        x[self.same1] = y[self.same0]
        x[self.pos1] = self.out_y @ y[self.pos0] + self.out_z @ w[: self.s]
        return x

    def prescribed_columns(self, gap: Array) -> Array:
        """``(T1^T K T1)[free1, prescribed1] @ gap`` (n_1,): the response to prescribed values."""
        full = np.zeros(self.K.shape[0])
        full[self.pd1] = gap  # gap is aligned with them
        return self.new.to_local(self.K @ self.new.to_global(full))[self.free1]

