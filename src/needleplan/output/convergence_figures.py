"""Figures of the mesh-convergence study (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def convergence_figure(data: dict[str, Any], path: Path) -> Path:
    """Values against element size (a) and relative deviation, log-log (b), for every set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from needleplan.output.atomic import atomic_path

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    markers = "osd^v<>"
    for i, s in enumerate(data["sets"]):
        sm = data["summary"].get(s, data["summary"].get(str(s)))
        h = np.asarray(sm["h_mm"])
        for j, (name, q) in enumerate(sm["quantities"].items()):
            vals = np.asarray(q["values"])
            ref = q["extrapolated"]["value"]
            label = f"set {s}: {name}"
            axes[0].plot(h, vals / ref, marker=markers[j % len(markers)], label=label, lw=1)
            dev = np.maximum(np.asarray(q["relative_deviation"]), 1e-4)
            axes[1].loglog(
                h,
                dev,
                marker=markers[j % len(markers)],
                lw=1,
                color=f"C{i}",
                alpha=0.4 + 0.6 * (j == 0),
            )
    axes[0].set_xlabel("median edge length h (mm)")
    axes[0].set_ylabel("value / extrapolated value")
    axes[0].axhspan(0.95, 1.05, color="0.9", zorder=0, label="within 5 %")
    axes[0].set_title("(a) un-optimized error, target displacements, force")
    axes[0].legend(fontsize=6, ncol=2)
    axes[1].axhline(0.05, color="k", ls="--", lw=0.8)
    axes[1].set_xlabel("median edge length h (mm)")
    axes[1].set_ylabel("|value - extrapolated| / extrapolated")
    axes[1].set_title("(b) relative deviation (log-log); dashed: 5 %")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return path
