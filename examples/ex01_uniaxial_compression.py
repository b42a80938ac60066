"""Example 1: uniaxial compression of a prostate-tissue block, against the closed form.

A 20 mm cube of prostate tissue (Table I) is compressed to 80 % of its height between frictionless
plates; its lateral faces are free. The neo-Hookean closed form gives the lateral stretch t from
``lambda l^2 t^4 + (mu - lambda l) t^2 - mu = 0`` and the nominal stress ``P = mu (l - t^2 / l)``.

Run: ``python examples/ex01_uniaxial_compression.py``.
"""

from __future__ import annotations

import numpy as np

import needleplan as npl
from needleplan.fem import NodalConstraints, table1_preset
from needleplan.mesh.phantom import box_with_ellipsoid

SIZE = 20.0  # mm
STRETCH = 0.8


def run() -> dict[str, float]:
    """Solve the problem; returns the computed and closed-form values."""
    prostate = table1_preset()["prostate"]
    lam, mu = prostate["lam"], prostate["mu"]
    # a block meshed by the phantom generator with no prostate inside (all one region)
    mesh = box_with_ellipsoid((SIZE, SIZE, SIZE), (SIZE / 2,) * 3, (1e-3,) * 3, element_size_mm=5.0)
    n = mesh.n_nodes
    mask = np.zeros((n, 3), dtype=bool)
    values = np.zeros((n, 3))
    mask[mesh.node_sets["bottom"], 2] = True  # plates: only the normal component held
    mask[mesh.node_sets["top"], 2] = True
    values[mesh.node_sets["top"], 2] = (STRETCH - 1.0) * SIZE
    mask[mesh.node_sets["left"], 0] = True  # symmetry planes remove rigid-body motion
    mask[mesh.node_sets["back"], 1] = True
    held = np.flatnonzero(mask.any(axis=1))
    plates = NodalConstraints.components(held, mask[held], values[held])
    result = npl.solve_static(
        mesh, npl.NeoHookean(lam=lam, mu=mu), [], np.zeros((0, 3)), constraints=plates
    )
    top = mesh.node_sets["top"]
    force = result.reaction[top, 2].sum()  # N
    lateral = result.displacement[mesh.node_sets["right"], 0].mean() / SIZE + 1.0
    s = np.roots([lam * STRETCH**2, mu - lam * STRETCH, -mu]).max()
    t = float(np.sqrt(s))
    nominal = mu * (STRETCH - t**2 / STRETCH)  # MPa
    return {
        "lateral_stretch": float(lateral),
        "lateral_stretch_exact": t,
        "force_N": float(force),
        "force_exact_N": nominal * SIZE * SIZE,
    }


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key:>22s}: {value: .6f}")
