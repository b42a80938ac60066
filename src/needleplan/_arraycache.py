"""Values computed once per set of read-only arrays (a mesh's), kept while the arrays live.

Every simulation on a mesh builds the same things from its nodes and connectivity (the
tangent's pattern, the nodal-volume groups, the shape gradients): tens of milliseconds of a
sub-second insertion, paid again by every simulation of a plan, a sweep or a ``reproduce``
task. A
:class:`~needleplan.mesh.tetmesh.TetMesh` holds read-only arrays that own their data, so the
same array objects hold the same values for as long as they live; :func:`cached_on_arrays`
keys a value on their identities and drops it when any of them is collected. Arrays that are
writable, or views of other arrays, are never cached (their contents may change).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Hashable, Sequence
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")

# single dict operations are atomic (no lock: a lock taken by a weakref callback during a
# garbage collection that its own holder triggered would deadlock)
_VALUES: dict[tuple[Any, ...], tuple[tuple[weakref.ref, ...], Any]] = {}


def cacheable(array: np.ndarray) -> bool:
    """Whether ``array`` is read-only and owns its data (its values cannot change)."""
    return isinstance(array, np.ndarray) and not array.flags.writeable and array.flags.owndata


def read_only(value: Any) -> Any:
    """``value`` with every array in it (nested in tuples) made read-only."""
    if isinstance(value, np.ndarray):
        value.setflags(write=False)
    elif isinstance(value, tuple):
        for item in value:
            read_only(item)
    return value


def _arrays_in(value: Any) -> list[np.ndarray]:
    if isinstance(value, np.ndarray):
        return [value]
    if isinstance(value, tuple):
        return [a for item in value for a in _arrays_in(item)]
    return []


def cached_on_arrays(arrays: Sequence[np.ndarray], key: Hashable, compute: Callable[[], T]) -> T:
    """``compute()``, a pure function of ``arrays`` and ``key``, once per live set of arrays.

    Computed every time unless every array is :func:`cacheable`. The value's arrays (in nested
    tuples) are made read-only. The value must not refer to ``arrays``: the cache would keep
    them alive, and the value, forever (a value whose arrays share memory with them is not
    kept).
    """
    if not all(cacheable(a) for a in arrays):
        return compute()
    k = (*(id(a) for a in arrays), key)
    hit = _VALUES.get(k)
    if hit is not None and all(r() is a for r, a in zip(hit[0], arrays, strict=True)):
        return hit[1]  # type: ignore[no-any-return]
    value = compute()
    if any(np.may_share_memory(v, a) for v in _arrays_in(value) for a in arrays):
        return value
    read_only(value)

    def forget(_: weakref.ref, k: tuple[Any, ...] = k, values: dict = _VALUES) -> None:
        values.pop(k, None)  # (bound here: at interpreter exit the module's names are gone)

    refs = tuple(weakref.ref(a, forget) for a in arrays)
    _VALUES[k] = (refs, value)
    return value
