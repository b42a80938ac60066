"""numba's on-disk cache serves the compiled kernels to the next process.

Each kernel was once defined in a closure that called another jitted closure: its cache key
then held the callee's pickle, which carries a per-process id, so every process compiled the
kernels again (about 3 s before its first insertion) and left one more file in ``__pycache__``.
Two processes here share a fresh cache folder: the first compiles and stores every kernel, the
second must load each of them (a hit) and compile none (no miss), and add no file.
"""

import json
import os
import subprocess
import sys

import pytest

from needleplan.fem.compiled import numba_available

pytestmark = pytest.mark.skipif(not numba_available(), reason="numba not installed")

SCRIPT = r"""
import json
import numpy as np
import scipy.sparse as sp
from needleplan.fem import NeoHookean, pinned
from needleplan.fem import _numba_anderson, _numba_elements, _numba_frames, _numba_pinned
from needleplan.fem import _numba_compressed, _numba_mollifier
from needleplan.fem.lowrank import select_columns
from needleplan.fem.constraints import NodalConstraints
from needleplan.fem.acceleration import AndersonMixing
from needleplan.fem.mollifier import mollified_weights
from needleplan.fem.nodal_volume import NodalVolumeAssembler
from needleplan.mesh import _numba_walk
from needleplan.mesh.locate import PointLocator
from needleplan.mesh.phantom import box_with_ellipsoid

mesh = box_with_ellipsoid(element_size_mm=20.0)
asm = NodalVolumeAssembler(mesh.nodes, mesh.tets, NeoHookean(lam=0.5, mu=0.01))
u = 1e-3 * np.sin(mesh.nodes / 17.0)
asm.internal_force(u)  # the volume measure, the averaged pressure and the element terms
locator = PointLocator(mesh)
centroids = mesh.nodes[mesh.tets].mean(axis=1)
locator.locate_from(centroids[:5], np.arange(5)[::-1].copy())  # walks
locator.locate_displaced(np.zeros_like(mesh.nodes), centroids[:3], seeds=np.arange(3))
mollified_weights(locator, centroids[:2], 5.0, mesh.n_nodes)  # the weight rows
select_columns((sp.csc_matrix(np.eye(4)), np.array([2, 0])))  # the gathered columns
W = sp.csr_matrix(np.eye(2, 5))
_numba_compressed.outer_columns(
    W.indptr, W.indices, W.data, W.indptr, W.indices, W.data, np.array([0, 1]), np.eye(3)[:2]
)
L = sp.identity(4, format="csr") * 2.0
upper = pinned.upper_pattern(L)
keep = np.arange(4, dtype=np.int64)
assert pinned.pinned_upper_values(L, None, None, keep, keep, upper) is not None
mixing = AndersonMixing(2)
for k in range(3):
    mixing.step(np.full(4, float(k)), np.full(4, 1.0 / (k + 1)))
turned = NodalConstraints([1], np.eye(3)[[1, 2, 0]][None], np.ones((1, 3), bool), np.zeros((1, 3)))
turned.to_global(turned.to_local(np.arange(9.0)))
kernels = {
    "volume_measure": _numba_elements.volume_measure,
    "assemble_pressure": _numba_elements.assemble_pressure,
    "averaged_pressure": _numba_elements.averaged_pressure,
    "fill": _numba_pinned.fill,
    "walk": _numba_walk.walk,
    "locate_displaced": _numba_walk.locate_displaced,
    "anderson_step": _numba_anderson.anderson_step,
    "rotate_nodes": _numba_frames.rotate_nodes,
    "weight_rows": _numba_mollifier.weight_rows,
    "gather_columns": _numba_compressed.gather_columns,
    "outer_columns": _numba_compressed.outer_columns,
}
print(json.dumps({
    name: [sum(k.stats.cache_hits.values()), sum(k.stats.cache_misses.values())]
    for name, k in kernels.items()
}))
"""


def _run(cache_dir):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir), "NEEDLEPLAN_NUMBA": "1"}
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _files(folder):
    return sorted(p.relative_to(folder) for p in folder.rglob("*") if p.is_file())


@pytest.mark.slow
def test_kernels_compile_once_and_load_from_the_cache_after(tmp_path):
    first = _run(tmp_path)
    stored = _files(tmp_path)
    assert all(misses > 0 for _, misses in first.values()), first  # a fresh cache: compiled
    second = _run(tmp_path)
    assert all(hits > 0 and misses == 0 for hits, misses in second.values()), second
    assert _files(tmp_path) == stored  # nothing new written
