"""Benchmark of the nodal-volume tangent: one-pass element block against the two-pass baseline.

Not a test. ``NodalVolumeAssembler.force_and_tangent`` builds the element block in one
``isotropic_stiffness`` pass (deviatoric part, pressure times d2J and the beta share are
combinations of the same three products). The baseline, written here, is the previous
formulation: the deviatoric stiffness and d2J in two passes, and the beta share as an einsum.
Both run on the same meshes in the same process, alternating, after a check that they agree to
round-off. Writes ``bench_nodal_volume_tangent.json`` and ``.md`` to the output folder.

Usage::

    python benchmarks/bench_nodal_volume_tangent.py [--repeats N] [--out benchmarks/results]

Meshes: the default phantom (653 nodes) and the phantom graded along the needle
(``mesh.band={half_width_mm=10,element_size_mm=5}``, 2624 nodes). Times in s.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from needleplan.fem.nodal_volume import NodalVolumeAssembler
from needleplan.scenario import load_scenario

MESHES = {
    "paper resolution (653 nodes)": ["mesh.preset=paper"],
    "band 5 mm (2624 nodes)": [
        "mesh.band={half_width_mm=10,element_size_mm=5}",
        "mesh.axial_element_size_mm=6.5",
    ],
}


def baseline_tangent(asm: NodalVolumeAssembler, u: np.ndarray) -> sp.csr_matrix:
    """Force and tangent as computed before the one-pass block (two stiffness passes, an einsum).

    Returns the tangent; the force is computed (as the package does) for a like-for-like time.
    """
    F = asm.deformation_gradient(u)
    f, K = asm.material.element_kernels(F, asm.G, asm._zero, asm.mu, want_tangent=True)
    theta, dtheta, d2 = asm.material.volumetric_measure(F, asm.G, want_second=True)
    pbar = asm._element_pressure(asm._average(theta), theta)
    fe = ((f + pbar[:, None, None] * dtheta) * asm.V[:, None, None]).reshape(-1, 12)
    np.bincount(asm.element_dofs.ravel(), weights=fe.ravel(), minlength=asm.n_dofs)
    Ke = K.reshape(-1, 144) + pbar[:, None] * d2.reshape(-1, 144)
    if asm.beta > 0.0:
        g = dtheta.reshape(-1, 12)
        Ke = Ke + (asm.beta * asm.lam)[:, None] * np.einsum("ei,ej->eij", g, g).reshape(-1, 144)
    Ke = Ke * asm.V[:, None]
    data = np.bincount(asm._coo_to_csr, weights=Ke.ravel(), minlength=asm._nnz)
    local = sp.csr_matrix((data, asm._indices, asm._indptr), shape=(asm.n_dofs, asm.n_dofs))
    b_vals = (dtheta.reshape(-1, 1, 12) * (asm.V / 4.0)[:, None, None]).repeat(4, axis=1)
    b_data = np.bincount(asm._b_map, weights=b_vals.ravel(), minlength=asm._b_nnz)
    B = sp.csr_matrix((b_data, asm._b_indices, asm._b_indptr), shape=(asm.n_groups, asm.n_dofs))
    scale = sp.diags((1.0 - asm.beta) * asm.group_lam / asm.group_volume)
    return (local + (B.T @ (scale @ B)).tocsr()).tocsr()


def one_pass_tangent(asm: NodalVolumeAssembler, u: np.ndarray) -> sp.csr_matrix:
    """The package's tangent."""
    return asm.force_and_tangent(u)[1]


def run(repeats: int) -> dict:
    rows = []
    for name, overrides in MESHES.items():
        problem = load_scenario(None, overrides).build()
        mesh = problem.tissue.mesh
        for beta in (0.0, 0.2):
            asm = NodalVolumeAssembler(
                mesh.nodes, mesh.tets, problem.tissue.material, stabilization=beta
            )
            u = np.random.default_rng(0).normal(scale=0.2, size=asm.n_dofs)
            K0, K1 = baseline_tangent(asm, u), one_pass_tangent(asm, u)
            diff = abs(K0 - K1).max() / abs(K0).max()
            times: dict[str, list[float]] = {"baseline": [], "one pass": []}
            for _ in range(repeats):
                for label, fn in (("baseline", baseline_tangent), ("one pass", one_pass_tangent)):
                    t = time.perf_counter()
                    fn(asm, u)
                    times[label].append(time.perf_counter() - t)
            med = {k: statistics.median(v) for k, v in times.items()}
            rows.append(
                dict(
                    mesh=name,
                    beta=beta,
                    elements=int(mesh.n_elements),
                    relative_difference=float(diff),
                    samples_s=times,
                    median_s=med,
                    min_s={k: min(v) for k, v in times.items()},
                    max_s={k: max(v) for k, v in times.items()},
                    speedup=med["baseline"] / med["one pass"],
                )
            )
    return dict(rows=rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rev = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
    ).stdout.strip()
    stamp = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    result = run(args.repeats)
    result.update(
        revision=rev,
        date=stamp,
        load_at_start=os.getloadavg()[0],
        command=f"python benchmarks/bench_nodal_volume_tangent.py --repeats {args.repeats}",
    )
    (out / "bench_nodal_volume_tangent.json").write_text(json.dumps(result, indent=1))
    lines = [
        f"{stamp}, revision {rev}, load {result['load_at_start']:.1f} at start; "
        f"`{result['command']}`",
        "",
        "Nodal-volume tangent (force and tangent), one call; baseline = the two-pass block "
        "(written in the script), same process, alternating.",
        "",
        "| mesh | beta | elements | baseline median s | one pass median s | min s (base / one) "
        "| speed-up | max relative difference |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['mesh']} | {r['beta']} | {r['elements']} | {r['median_s']['baseline']:.4f} "
            f"| {r['median_s']['one pass']:.4f} | {r['min_s']['baseline']:.4f} / "
            f"{r['min_s']['one pass']:.4f} | {r['speedup']:.2f}x | "
            f"{r['relative_difference']:.1e} |"
        )
    (out / "bench_nodal_volume_tangent.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
