"""Outputs of ``needleplan implant``: implant.json, dose.vti, DVH and template figures, report.md.

Every file is written atomically; the per-task results stay in ``tasks/`` (the runner's).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from needleplan.output.atomic import atomic_path
from needleplan.output.figures import _new_figure, _save
from needleplan.output.jsonio import write_json
from needleplan.output.vti import write_vti

log = logging.getLogger(__name__)

LABELS = {
    "planned": "plan (seeds as planned)",
    "uncompensated_full_insertion": "no compensation",
    "compensated_full_insertion": "compensated (paper's optimizer)",
    "uncompensated_withdrawal": "no compensation, withdrawal",
    "compensated_withdrawal": "compensated, withdrawal",
}
_STYLE = {"planned": "-", "uncompensated_full_insertion": ":", "compensated_full_insertion": "--"}
_COLOUR = {"prostate": "tab:red", "urethra": "tab:orange", "rectum": "tab:brown"}


def plot_dvh(dose: Any, prescription_Gy: float, path: Path) -> Path:
    """Cumulative DVHs of every structure (colour) and case (line style)."""
    from needleplan.dosimetry.dvh import cumulative_dvh

    bins = np.linspace(0.0, 2.5 * prescription_Gy, 500)
    fig = _new_figure((7.0, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    for case, d in dose.doses.items():
        for name, m in dose.masks.items():
            ax.plot(
                bins,
                cumulative_dvh(d[m], bins),
                _STYLE.get(case, "-."),
                color=_COLOUR.get(name, "k"),
                label=f"{name}, {LABELS.get(case, case)}",
            )
    ax.axvline(prescription_Gy, color="0.5", lw=0.8)
    ax.set_xlabel("dose (Gy)")
    ax.set_ylabel("volume receiving at least the dose (%)")
    ax.set_ylim(0, 101)
    ax.set_xlim(0, bins[-1])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6.5, loc="upper right")
    ax.set_title(f"Dose-volume histograms (prescription {prescription_Gy:g} Gy, grey)")
    fig.tight_layout()
    return _save(fig, path)


def plot_template_errors(data: dict[str, Any], path: Path) -> Path:
    """Template grid (x, z) with each needle's mean seed landing error, per mode."""
    modes = [m for m in ("uncompensated_full_insertion", "compensated_full_insertion")]
    fig = _new_figure((10.0, 4.4))
    errs = [[float(np.mean(n[m]["seed_errors_mm"])) for n in data["needles"]] for m in modes]
    vmax = max(max(e) for e in errs) or 1.0
    plan = data["plan"]
    sc = plan["scenario"]["mesh"]
    sp = plan["template"]["spacing_mm"]
    for i, (mode, e) in enumerate(zip(modes, errs, strict=True)):
        ax = fig.add_subplot(1, 2, i + 1)
        holes = np.array([n["hole_mm"] for n in data["needles"]])
        if sc.get("kind") == "phantom":
            from matplotlib.patches import Ellipse

            c, a = sc["prostate_centre_mm"], sc["prostate_semi_axes_mm"]
            ax.add_patch(
                Ellipse(
                    (c[0], c[2]),
                    2 * a[0],
                    2 * a[2],
                    fill=False,
                    color="tab:red",
                    lw=1,
                    label="prostate (widest section)",
                )
            )
            xs = np.arange(0, sc["size_mm"][0] + 1e-9, sp)
            zs = np.arange(0, sc["size_mm"][2] + 1e-9, sp)
            gx, gz = np.meshgrid(xs, zs)
            ax.plot(gx.ravel(), gz.ravel(), ".", color="0.8", ms=2)
        sca = ax.scatter(
            holes[:, 0],
            holes[:, 1],
            c=e,
            cmap="viridis",
            vmin=0,
            vmax=vmax,
            s=60,
            edgecolors="k",
            zorder=3,
        )
        for (x, z), v in zip(holes, e, strict=True):
            ax.annotate(
                f"{v:.1f}",
                (x, z),
                textcoords="offset points",
                xytext=(0, 6),
                ha="center",
                fontsize=6,
            )
        all_e = np.concatenate([n[mode]["seed_errors_mm"] for n in data["needles"]])
        ax.set_title(
            f"{LABELS[mode]}\nseed errors: mean {all_e.mean():.2f}, max {all_e.max():.2f} mm",
            fontsize=9,
        )
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("z (mm)")
        ax.set_aspect("equal")
        fig.colorbar(sca, ax=ax, label="mean seed error of the needle (mm)", shrink=0.8)
    fig.suptitle("Template holes (front face) and seed landing errors", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def _fmt(v: Any, digits: int = 1) -> str:
    return "n/a" if v is None else f"{round(float(v), digits) + 0.0:.{digits}f}"


def report_markdown(data: dict[str, Any]) -> str:
    """The Markdown report: dose metrics per case, seed errors, needles."""
    rx = data["prescription_Gy"]
    lines = [
        "# Implant report",
        "",
        f"{data['n_needles']} needles, {data['n_seeds']} seeds (model {data['seed_model']['name']}"
        f", TG-43U1 {data['seed_model']['formalism']} source), prescription {rx:g} Gy.",
        "",
        "| case | D90 Gy | D90 % Rx | V100 % | V150 % | urethra D10 Gy | rectum D2cc Gy |",
        "|---|---|---|---|---|---|---|",
    ]
    for case, m in data["dose"].items():
        if m is None:
            lines.append(f"| {LABELS[case]} | {data['not_computed'][case]} ||||||")
            continue
        lines.append(
            f"| {LABELS[case]} | {_fmt(m['D90_Gy'])} | {_fmt(m['D90_pct_of_prescription'])} "
            f"| {_fmt(m['V100_pct'])} | {_fmt(m['V150_pct'])} | {_fmt(m['urethra_D10_Gy'])} "
            f"| {_fmt(m['rectum_D2cc_Gy'])} |"
        )
    lines += [
        "",
        "## Seed landing errors (mm)",
        "",
        "| mode | mean | rms | max | simulations |",
        "|---|---|---|---|---|",
    ]
    for mode, e in data["seed_errors"].items():
        if e is None:
            continue
        lines.append(
            f"| {LABELS[mode]} | {_fmt(e['mean_mm'], 2)} | {_fmt(e['rms_mm'], 2)} "
            f"| {_fmt(e['max_mm'], 2)} | {data['simulations'][mode]} |"
        )
    lines += [
        "",
        "## Needles",
        "",
        "| needle | hole (x, z) mm | seeds | mean error, no compensation mm | mean error, "
        "compensated mm | compensated entry (x, z) mm | yaw, pitch deg |",
        "|---|---|---|---|---|---|---|",
    ]
    for n in data["needles"]:
        u, c = n["uncompensated_full_insertion"], n["compensated_full_insertion"]
        p = c["pose"]
        lines.append(
            f"| {n['index']} | ({_fmt(n['hole_mm'][0])}, {_fmt(n['hole_mm'][1])}) "
            f"| {len(n['seeds_planned_mm'])} | {_fmt(np.mean(u['seed_errors_mm']), 2)} "
            f"| {_fmt(np.mean(c['seed_errors_mm']), 2)} "
            f"| ({_fmt(p['insertion_point'][0], 2)}, {_fmt(p['insertion_point'][2], 2)}) "
            f"| ({_fmt(p['yaw_deg'], 2)}, {_fmt(p['pitch_deg'], 2)}) |"
        )
    if data["not_computed"]:
        lines += ["", "Withdrawal modes: " + next(iter(data["not_computed"].values())) + ".", ""]
    else:
        lines += [
            "",
            "Withdrawal modes: seeds released at the retracting tip as it reaches each seed's "
            "depth; compensated by moving the aim points by the landing error "
            "(needleplan.planning.release).",
            "",
        ]
    return "\n".join(lines)


def write_implant_outputs(data: dict[str, Any], dose: Any, directory: Path) -> list[Path]:
    """Write implant.json, dose.vti, dvh.png, template_errors.png and report.md."""
    directory.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {
        f"dose_{case}_Gy": d.astype(np.float32) for case, d in dose.doses.items()
    }
    arrays.update({f"structure_{k}": m for k, m in dose.masks.items()})
    paths = [
        write_json(directory / "implant.json", data),
        write_vti(directory / "dose.vti", dose.grid.origin_mm, dose.grid.spacing_mm, arrays),
        plot_dvh(dose, data["prescription_Gy"], directory / "dvh.png"),
        plot_template_errors(data, directory / "template_errors.png"),
    ]
    with atomic_path(directory / "report.md") as tmp:
        tmp.write_text(report_markdown(data), encoding="utf-8")
    paths.append(directory / "report.md")
    log.info("wrote %s", ", ".join(p.name for p in paths))
    return paths
