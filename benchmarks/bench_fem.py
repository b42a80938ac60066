"""Benchmark of the FEM core: assembly, sparse factorization and one Newton iteration.

Not a test: it measures wall-clock times on the built-in phantom (box with an ellipsoidal
prostate, Table I neo-Hookean parameters, bottom face fixed, needle-like prescribed drag) at a
few mesh sizes, compares the package's assembly with a naive ``np.einsum`` reference written
here, and writes ``fem.json`` and ``fem.md`` to the output folder.

Usage::

    python benchmarks/bench_fem.py [--sizes paper,5k,50k] [--repeats N]
                                   [--solve-timeout-s S] [--out benchmarks/results]

Units: mm, N, MPa; times in ms unless a name says otherwise. See benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import scipy
import scipy.sparse as sp
from numpy.typing import NDArray

import needleplan
from needleplan.fem import (
    Assembler,
    NeoHookean,
    NodalConstraints,
    available_linear_solvers,
    factorize,
    solve_equilibrium,
    table1_preset,
)
from needleplan.mesh import phantom

Array = NDArray[np.float64]

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "results"

#: Needle line x = 45, z = 30 mm, for 30 < y < 70 mm; nodes within this many element sizes move.
NEEDLE_X, NEEDLE_Z, NEEDLE_Y0, NEEDLE_Y1 = 45.0, 30.0, 30.0, 70.0
NEEDLE_RADIUS_ELEMENTS = 1.0
#: Prescribed displacement (mm) of the needle nodes.
NEEDLE_DRAG_MM = (0.0, -2.0, 0.5)
#: A sample shorter than this (s) is preceded by one untimed warm-up call.
WARMUP_BELOW_S = 1.0
#: Relative max-abs difference allowed between the package's tangent and the naive reference.
MATCH_RTOL = 1e-10


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------- set-up
def parse_sizes(text: str) -> list[tuple[str, int | None]]:
    """'paper,5k,50k' -> [('paper', None), ('5k', 5000), ('50k', 50000)]; ints also accepted."""
    out: list[tuple[str, int | None]] = []
    for raw in text.split(","):
        label = raw.strip().lower()
        if not label:
            continue
        if label == "paper":
            out.append((label, None))
            continue
        mult = 1000 if label.endswith("k") else 1
        try:
            target = int(float(label.rstrip("k")) * mult)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"size {raw!r}: use 'paper', a node count like 5000, or 5k / 50k"
            ) from None
        if target < 15:
            raise argparse.ArgumentTypeError(f"size {raw!r}: at least 15 nodes")
        out.append((label, target))
    if not out:
        raise argparse.ArgumentTypeError("no sizes given")
    return out


def build_case(target: int | None) -> dict[str, Any]:
    """Mesh, material, constraints and assembler-independent data of one size."""
    if target is None:
        h = phantom.DEFAULT_ELEMENT_SIZE_MM
    else:
        h = phantom.element_size_for_nodes(target)
    t0 = time.perf_counter()
    mesh = phantom.box_with_ellipsoid(element_size_mm=h)
    t_mesh = time.perf_counter() - t0
    preset = table1_preset()
    prostate = mesh.regions == phantom.PROSTATE
    lam = np.where(prostate, preset["prostate"]["lam"], preset["surrounding"]["lam"])
    mu = np.where(prostate, preset["prostate"]["mu"], preset["surrounding"]["mu"])
    material = NeoHookean(lam=lam, mu=mu)

    x = mesh.nodes
    r = np.hypot(x[:, 0] - NEEDLE_X, x[:, 2] - NEEDLE_Z)
    needle = np.flatnonzero(
        (r <= NEEDLE_RADIUS_ELEMENTS * h) & (x[:, 1] > NEEDLE_Y0) & (x[:, 1] < NEEDLE_Y1)
    )
    bottom = np.asarray(mesh.node_sets["bottom"], dtype=np.int64)
    needle = np.setdiff1d(needle, bottom)
    nodes = np.concatenate([bottom, needle])
    values = np.zeros((nodes.size, 3))
    values[bottom.size :] = NEEDLE_DRAG_MM
    constraints = NodalConstraints.fixed(nodes, values)
    pd = constraints.prescribed_dofs()
    mask = np.ones(3 * x.shape[0], dtype=bool)
    mask[pd] = False
    return {
        "mesh": mesh,
        "h": h,
        "material": material,
        "constraints": constraints,
        "pd": pd,
        "pv": constraints.prescribed_values(),
        "free": np.flatnonzero(mask),
        "n_needle": int(needle.size),
        "n_bottom": int(bottom.size),
        "t_mesh_s": t_mesh,
    }


def smooth_state(nodes: Array) -> Array:
    """A cheap smooth displacement (3n,) mm resembling the needle drag, zero at the bottom."""
    x, y, z = nodes[:, 0], nodes[:, 1], nodes[:, 2]
    g_r = np.exp(-((x - NEEDLE_X) ** 2 + (z - NEEDLE_Z) ** 2) / (2 * 8.0**2))
    g_y = 0.5 * (1 + np.tanh((y - NEEDLE_Y0) / 6.0))
    g_z = 1 - np.exp(-((z / 15.0) ** 2))
    w = g_r * g_y * g_z
    return (w[:, None] * np.asarray(NEEDLE_DRAG_MM)).reshape(-1)


# --------------------------------------------------------------------------------- timing
def sample(fn: Callable[[], object], repeats: int) -> list[float]:
    """Wall times (s) of ``repeats`` calls; one untimed warm-up first if a call is quick."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    times = [] if first < WARMUP_BELOW_S else [first]
    while len(times) < repeats:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def stats(times_s: list[float]) -> dict[str, Any]:
    ms = [1e3 * t for t in times_s]
    return {"median_ms": statistics.median(ms), "min_ms": min(ms), "n": len(ms), "samples_ms": ms}


# --------------------------------------------------------------------------------- reference
_EYE = np.eye(3)
_II = np.einsum("ik,JL->iJkL", _EYE, _EYE)  # d_ik d_JL


def naive_element_arrays(asm: Assembler, u: Array) -> tuple[Array, Array]:
    """Element forces V P G (m, 4, 3) N and stiffnesses V G A G (m, 4, 3, 4, 3) N/mm.

    The obvious vectorized way: F, P, the generic 81-component A = dP/dF, then einsum.
    Uses only the reference data of ``asm`` (tets, G, V, lam, mu), none of its kernels.
    """
    tets, G, V, lam, mu = asm.tets, asm.G, asm.V, asm.lam, asm.mu
    ue = u.reshape(-1, 3)[tets]  # (m, 4, 3)
    F = _EYE + np.einsum("mai,maJ->miJ", ue, G)
    J = np.linalg.det(F)
    H = np.linalg.inv(F).transpose(0, 2, 1)  # F^-T
    coef = lam * J * (J - 1)
    P = mu[:, None, None] * (F - H) + coef[:, None, None] * H
    c1 = mu - coef
    c2 = lam * J * (2 * J - 1)
    A = (
        mu[:, None, None, None, None] * _II
        + c1[:, None, None, None, None] * np.einsum("miL,mkJ->miJkL", H, H)
        + c2[:, None, None, None, None] * np.einsum("miJ,mkL->miJkL", H, H)
    )  # (m, 3, 3, 3, 3)
    fe = V[:, None, None] * np.einsum("miJ,maJ->mai", P, G)
    Ke = V[:, None, None, None, None] * np.einsum(
        "maJ,miJkL,mbL->maibk", G, A, G, optimize=True
    )  # (m, 4, 3, 4, 3)
    return fe, Ke


def naive_force_and_tangent(asm: Assembler, u: Array) -> tuple[Array, sp.csr_matrix]:
    """Naive element arrays, then global force by bincount and K from COO triplets every call."""
    fe, Ke = naive_element_arrays(asm, u)
    tets, n = asm.tets, asm.n_dofs
    dofs = (3 * tets[:, :, None] + np.arange(3)).reshape(-1, 12)
    force = np.bincount(dofs.ravel(), weights=fe.ravel(), minlength=n)
    rows = np.repeat(dofs, 12, axis=1).ravel()
    cols = np.tile(dofs, (1, 12)).ravel()
    K = sp.coo_matrix((Ke.ravel(), (rows, cols)), shape=(n, n)).tocsr()
    return force, K


def compare(asm: Assembler, u: Array) -> dict[str, float]:
    """Max abs differences between the package's force/tangent and the naive reference."""
    f1, K1 = asm.force_and_tangent(u)
    f2, K2 = naive_force_and_tangent(asm, u)
    k_scale = float(abs(K1).max())
    f_scale = float(np.abs(f1).max()) or 1.0
    k_diff = float(abs(K1 - K2).max())
    f_diff = float(np.abs(f1 - f2).max())
    out = {
        "max_abs_diff_K": k_diff,
        "max_abs_K": k_scale,
        "rel_diff_K": k_diff / k_scale,
        "max_abs_diff_f": f_diff,
        "max_abs_f": f_scale,
        "nnz_ours": int(K1.nnz),
        "nnz_naive": int(K2.nnz),
        "asymmetry_K": float(abs(K1 - K1.T).max()) / k_scale,
    }
    if out["rel_diff_K"] > MATCH_RTOL or f_diff > MATCH_RTOL * max(f_scale, k_scale):
        raise RuntimeError(f"package assembly and naive reference disagree: {out}")
    return out


# --------------------------------------------------------------------------------- solves
def newton_iteration(
    asm: Assembler,
    u: Array,
    free: NDArray[np.int64],
    pd: NDArray[np.int64],
    pv: Array,
    name: str,
    on_phase: Callable[[dict[str, float]], None] | None = None,
) -> dict[str, float]:
    """One Newton iteration as in needleplan.fem.newton (no line search), with phase times (s).

    assembly: force_and_tangent; extract: free-dof residual, prescribed-gap term and K_free;
    factor: factorize(name, K_free); solve: one back-substitution. ``on_phase`` gets the
    assembly and extraction times before the factorization starts.
    """
    t0 = time.perf_counter()
    f_int, K = asm.force_and_tangent(u)
    t1 = time.perf_counter()
    gap = pv - u[pd]
    K_f = K[free]
    rhs = -f_int[free]
    if pd.size:
        rhs = rhs - K_f[:, pd] @ gap
    K_ff = K_f[:, free]
    t2 = time.perf_counter()
    if on_phase is not None:
        on_phase({"assembly": t1 - t0, "extract": t2 - t1})
    solve = factorize(name, K_ff)
    t3 = time.perf_counter()
    d = solve(rhs)
    t4 = time.perf_counter()
    res = float(np.linalg.norm(K_ff @ d - rhs)) / max(float(np.linalg.norm(rhs)), 1e-300)
    return {
        "assembly": t1 - t0,
        "extract": t2 - t1,
        "factor": t3 - t2,
        "solve": t4 - t3,
        "factor_solve": t4 - t2,
        "total": t4 - t0,
        "relative_residual": res,
    }


def _vm_kib(pid: int | str = "self", key: str = "VmRSS") -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _solve_child(
    conn: Any,
    asm: Assembler,
    u: Array,
    free: NDArray[np.int64],
    pd: NDArray[np.int64],
    pv: Array,
    name: str,
    repeats: int,
    budget_s: float,
) -> None:
    """Child process: time Newton iterations, sending each as it ends (so timeouts keep data)."""
    try:
        rss0 = _vm_kib()
        conn.send(("start", {"rss_start_kib": rss0}))
        start = time.perf_counter()

        def report(phases: dict[str, float]) -> None:
            conn.send(("phase", phases))

        warm = newton_iteration(asm, u, free, pd, pv, name, report)
        kept = 0
        if warm["total"] >= WARMUP_BELOW_S:
            conn.send(("sample", warm | {"peak_rss_kib": _peak_rss_kib()}))
            kept = 1
        last = warm["total"]
        while kept < repeats and time.perf_counter() - start + last < budget_s:
            it = newton_iteration(asm, u, free, pd, pv, name, report)
            conn.send(("sample", it | {"peak_rss_kib": _peak_rss_kib()}))
            last = it["total"]
            kept += 1
        conn.send(("done", None))
    except BaseException as exc:  # report anything, including MemoryError, to the parent
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def _peak_rss_kib() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)  # KiB on Linux


def _limit_memory() -> None:
    """Cap the child's address space growth at ~80 % of the available memory (Linux)."""
    avail = _vm_kib("self", "VmSize")
    try:
        with open("/proc/meminfo") as fh:
            info = {ln.split(":")[0]: int(ln.split()[1]) for ln in fh if ln.strip()}
        budget = int(0.8 * info["MemAvailable"])
    except (OSError, KeyError, ValueError):
        return
    limit = 1024 * ((avail or 0) + budget)
    try:
        resource.setrlimit(resource.RLIMIT_AS, (limit, resource.RLIM_INFINITY))
    except (ValueError, OSError):
        pass


def _child_entry(*args: Any) -> None:
    _limit_memory()
    _solve_child(*args)


def run_solver(
    asm: Assembler,
    u: Array,
    case: dict[str, Any],
    name: str,
    repeats: int,
    timeout_s: float,
) -> dict[str, Any]:
    """Time Newton iterations with solver ``name`` in a subprocess killed after ``timeout_s``."""
    methods = mp.get_all_start_methods()
    ctx = mp.get_context("fork" if "fork" in methods else "spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(
        target=_child_entry,
        args=(send, asm, u, case["free"], case["pd"], case["pv"], name, repeats, timeout_s),
        daemon=True,
    )
    t_start = time.perf_counter()
    proc.start()
    send.close()
    deadline = t_start + timeout_s
    samples: list[dict[str, float]] = []
    status, error, rss_start = "timeout", None, None
    peak_at_kill = None
    pending: dict[str, float] | None = None  # phases of an iteration whose factor is running
    while True:
        remaining = deadline - time.perf_counter()
        if remaining <= 0 or not recv.poll(remaining):
            break
        try:
            kind, payload = recv.recv()
        except EOFError:
            status, error = "error", "solver subprocess died without a report"
            break
        if kind == "start":
            rss_start = payload["rss_start_kib"]
        elif kind == "phase":
            pending = payload
        elif kind == "sample":
            samples.append(payload)
            pending = None
        elif kind == "done":
            status = "ok"
            break
        elif kind == "error":
            status, error = "error", payload
            break
    if proc.is_alive():
        peak_at_kill = _vm_kib(proc.pid, "VmHWM")
        proc.kill()
    proc.join()
    recv.close()
    wall = time.perf_counter() - t_start
    out: dict[str, Any] = {
        "solver": name,
        "status": status,
        "timeout_s": timeout_s,
        "wall_s": wall,
        "error": error,
        "n_samples": len(samples),
        "child_rss_start_kib": rss_start,
    }
    if status == "timeout" and samples:
        status = out["status"] = "partial"
    peaks = [s["peak_rss_kib"] for s in samples] + ([peak_at_kill] if peak_at_kill else [])
    out["child_peak_rss_kib"] = max(peaks) if peaks else None
    for phase in ("assembly", "extract", "factor", "solve", "factor_solve", "total"):
        if samples:
            out[phase] = stats([s[phase] for s in samples])
    if not samples and pending is not None:
        # The phases that ended before the factorization that did not.
        out["unfinished_iteration"] = {k: stats([v]) for k, v in pending.items()}
    if samples:
        out["relative_residual_max"] = max(s["relative_residual"] for s in samples)
    return out


# --------------------------------------------------------------------------------- one size
def bench_size(
    label: str, target: int | None, args: argparse.Namespace, solvers: list[str]
) -> dict[str, Any]:
    log(f"[{label}] building mesh (target nodes: {target or 'default element size'})")
    load_start = _loadavg()
    case = build_case(target)
    mesh, material = case["mesh"], case["material"]
    n_nodes, n_el = mesh.nodes.shape[0], mesh.tets.shape[0]
    result: dict[str, Any] = {
        "size": label,
        "target_nodes": target,
        "element_size_mm": case["h"],
        "nodes": int(n_nodes),
        "elements": int(n_el),
        "prostate_elements": int(np.count_nonzero(mesh.regions == phantom.PROSTATE)),
        "dofs": int(3 * n_nodes),
        "free_dofs": int(case["free"].size),
        "needle_nodes": case["n_needle"],
        "bottom_nodes": case["n_bottom"],
        "mesh_generation_s": case["t_mesh_s"],
    }
    log(f"[{label}] {n_nodes} nodes, {n_el} elements; timing Assembler construction")
    result["pattern_build"] = stats(
        sample(lambda: Assembler(mesh.nodes, mesh.tets, material), args.repeats)
    )
    asm = Assembler(mesh.nodes, mesh.tets, material)

    if n_nodes <= args.equilibrium_max_nodes:
        log(f"[{label}] solving the loaded state (solve_equilibrium)")
        t0 = time.perf_counter()
        eq = solve_equilibrium(asm, case["constraints"])
        u = np.ascontiguousarray(eq.displacement.reshape(-1))
        result["state"] = {
            "kind": "converged",
            "solve_s": time.perf_counter() - t0,
            "iterations": eq.iterations,
            "increments": eq.increments,
            "cutbacks": eq.cutbacks,
            "final_residual_N": eq.residual_history[-1],
        }
    else:
        u = smooth_state(mesh.nodes)
        result["state"] = {"kind": "smooth"}
    J = asm.jacobians(u)
    result["state"].update(
        {"max_abs_u_mm": float(np.abs(u).max()), "min_J": float(J.min()), "max_J": float(J.max())}
    )

    log(f"[{label}] checking the assembly against the naive reference")
    result["reference_check"] = compare(asm, u)
    f, K = asm.force_and_tangent(u)
    result["nnz_K"] = int(K.nnz)
    result["nnz_K_free"] = int(K[case["free"]][:, case["free"]].nnz)
    del f, K

    log(f"[{label}] timing assembly")
    result["internal_force"] = stats(sample(lambda: asm.internal_force(u), args.repeats))
    result["force_and_tangent"] = stats(sample(lambda: asm.force_and_tangent(u), args.repeats))

    def kernel() -> None:
        F = asm.deformation_gradient(u)
        material.element_kernels(F, asm.G, asm.lam, asm.mu, want_tangent=True)

    result["element_kernel"] = stats(sample(kernel, args.repeats))
    result["naive_element_kernel"] = stats(
        sample(lambda: naive_element_arrays(asm, u), args.repeats)
    )
    result["naive_force_and_tangent"] = stats(
        sample(lambda: naive_force_and_tangent(asm, u), args.repeats)
    )
    per_el = 1e3 / n_el  # ms -> us per element
    result["us_per_element"] = {
        "internal_force": result["internal_force"]["median_ms"] * per_el,
        "force_and_tangent": result["force_and_tangent"]["median_ms"] * per_el,
        "element_kernel": result["element_kernel"]["median_ms"] * per_el,
        "naive_force_and_tangent": result["naive_force_and_tangent"]["median_ms"] * per_el,
        "naive_element_kernel": result["naive_element_kernel"]["median_ms"] * per_el,
    }
    result["ours_over_naive"] = (
        result["force_and_tangent"]["median_ms"] / result["naive_force_and_tangent"]["median_ms"]
    )

    result["solvers"] = {}
    for name in solvers:
        log(f"[{label}] Newton iteration with solver {name!r} (timeout {args.solve_timeout_s} s)")
        result["solvers"][name] = run_solver(asm, u, case, name, args.repeats, args.solve_timeout_s)
        log(f"[{label}]   {name}: {result['solvers'][name]['status']}")
    result["loadavg_1min"] = {"start": load_start, "end": _loadavg()}
    return result


def _loadavg() -> float | None:
    """1-minute load average: above the number of cores, other work competed for the CPUs."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


# --------------------------------------------------------------------------------- reporting
def machine_info() -> dict[str, Any]:
    info: dict[str, Any] = {
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "needleplan": needleplan.__version__,
    }
    try:
        with open("/proc/cpuinfo") as fh:
            models = [ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")]
        info["cpu_model"] = models[0] if models else platform.processor()
    except OSError:
        info["cpu_model"] = platform.processor()
    try:
        with open("/proc/meminfo") as fh:
            first = fh.readline().split()
        info["mem_total_gib"] = round(int(first[1]) / 2**20, 1)
    except (OSError, IndexError, ValueError):
        pass
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        info["numpy_blas"] = {k: blas.get(k) for k in ("name", "version")}
    except Exception:  # noqa: BLE001 - optional detail, older numpy
        pass
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        info["blas_threads"] = "threadpoolctl not importable"
    else:
        info["blas_threads"] = [
            {k: p.get(k) for k in ("user_api", "internal_api", "num_threads", "version")}
            for p in threadpool_info()
        ]
    info["thread_env"] = {
        k: os.environ[k]
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
        if k in os.environ
    }
    info["linear_solvers"] = available_linear_solvers()
    try:
        git = ["git", "-C", str(HERE.parent)]
        opts: dict[str, Any] = {"capture_output": True, "text": True, "timeout": 10, "check": True}
        rev = subprocess.run([*git, "rev-parse", "--short", "HEAD"], **opts).stdout.strip()
        dirty = subprocess.run(
            [*git, "status", "--porcelain", "--untracked-files=no"], **opts
        ).stdout.strip()
        info["git"] = rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def _mm(s: dict[str, Any] | None, digits: int = 3) -> str:
    """'median / min' in ms with ``digits`` significant figures."""
    if not s:
        return "-"
    return f"{_sig(s['median_ms'], digits)} / {_sig(s['min_ms'], digits)}"


def _sig(x: float, digits: int = 3) -> str:
    if x == 0 or not np.isfinite(x):
        return f"{x:g}"
    mag = int(np.floor(np.log10(abs(x))))
    decimals = max(0, digits - 1 - mag)
    return f"{x:,.{decimals}f}"


def _solver_cell(r: dict[str, Any], phase: str) -> str:
    if r["status"] in ("timeout", "error"):
        before = r.get("unfinished_iteration", {})
        if phase in before:  # a phase that ended before the factorization that did not
            return _mm(before[phase])
        if r["status"] == "timeout":
            return f"did not finish in {r['timeout_s']:g} s"
        return f"failed: {r['error']}"[:80]
    cell = _mm(r.get(phase))
    if r["status"] == "partial":
        cell += f" ({r['n_samples']} before the {r['timeout_s']:g} s timeout)"
    return cell


def markdown(report: dict[str, Any]) -> str:
    m = report["machine"]
    cases = report["cases"]
    lines = [
        "# FEM core benchmark",
        "",
        f"{report['created_utc']}, `{report['command']}`",
        "",
        f"Machine: {m.get('cpu_model', '?')}, {m['cpu_count']} CPUs "
        f"({m.get('cpu_affinity')} usable), {m.get('mem_total_gib', '?')} GiB; Python "
        f"{m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, needleplan {m['needleplan']}"
        + (f" ({m['git']})" if "git" in m else "")
        + f"; BLAS threads: {_threads(m['blas_threads'])}; linear solvers: "
        + ", ".join(m["linear_solvers"])
        + ".",
        "",
        "Times are **median / min in ms** over the repeats (count in the JSON). Phantom "
        "`box_with_ellipsoid`, Table I parameters in two regions, bottom face fixed, needle "
        "nodes (x=45, z=30, 30<y<70 mm, within one element size) displaced by (0, -2, 0.5) mm.",
        "",
        "## Meshes and states",
        "",
        "| size | h (mm) | nodes | elements | DOFs | free DOFs | nnz K | nnz K_free | state "
        "| load avg (start / end) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for c in cases:
        s = c["state"]
        if s["kind"] == "converged":
            state = (
                f"converged: {s['iterations']} Newton its, {s['solve_s']:.2f} s, "
                f"J in [{s['min_J']:.3f}, {s['max_J']:.3f}]"
            )
        else:
            state = f"smooth field, max abs u {s['max_abs_u_mm']:.2f} mm, min J {s['min_J']:.3f}"
        lines.append(
            f"| {c['size']} | {c['element_size_mm']:.2f} | {c['nodes']:,} | {c['elements']:,} | "
            f"{c['dofs']:,} | {c['free_dofs']:,} | {c['nnz_K']:,} | {c['nnz_K_free']:,} | "
            f"{state} | {c['loadavg_1min']['start']} / {c['loadavg_1min']['end']} |"
        )
    lines += [
        "",
        "## Assembly",
        "",
        "`ours` is `needleplan.fem.Assembler`; `naive` is the einsum reference in "
        "bench_fem.py (F, P, 81-component A = dP/dF, K_e = V G A G, COO -> CSR every call). "
        "ratio = ours / naive median of `force_and_tangent` (below 1: ours is faster).",
        "",
        "| size | pattern build | internal_force | force_and_tangent | us/element (f / f+K) "
        "| naive f+K | ratio ours/naive | element kernel: ours / naive (median) "
        "| max abs diff K (rel) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c in cases:
        pe = c["us_per_element"]
        rc = c["reference_check"]
        lines.append(
            f"| {c['size']} | {_mm(c['pattern_build'])} | {_mm(c['internal_force'])} | "
            f"{_mm(c['force_and_tangent'])} | "
            f"{_sig(pe['internal_force'])} / {_sig(pe['force_and_tangent'])} | "
            f"{_mm(c['naive_force_and_tangent'])} | {c['ours_over_naive']:.2f} "
            f"({1 / c['ours_over_naive']:.1f}x faster) | "
            f"{_sig(c['element_kernel']['median_ms'])} / "
            f"{_sig(c['naive_element_kernel']['median_ms'])} | "
            f"{rc['max_abs_diff_K']:.1e} ({rc['rel_diff_K']:.0e}) |"
        )
    lines += [
        "",
        "## Factorization and one Newton iteration",
        "",
        "Run in a subprocess with a timeout. Newton iteration = `force_and_tangent` + "
        "free-dof extraction (`K[free][:, free]`, gap term) + `factorize` + solve, as in "
        "`needleplan.fem.newton`. Peak RSS is the solver subprocess's (it starts as a copy "
        "of the parent).",
        "",
        "| size | solver | extract K_free | factor + solve | of which solve | Newton iteration "
        "| peak RSS (MiB) |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for c in cases:
        for name, r in c["solvers"].items():
            peak = r.get("child_peak_rss_kib")
            start = r.get("child_rss_start_kib")
            rss = "-" if not peak else f"{peak / 1024:,.0f}"
            if peak and start:
                rss += f" (start {start / 1024:,.0f})"
            lines.append(
                f"| {c['size']} | {name} | {_solver_cell(r, 'extract')} | "
                f"{_solver_cell(r, 'factor_solve')} | {_solver_cell(r, 'solve')} | "
                f"{_solver_cell(r, 'total')} | {rss} |"
            )
    lines.append("")
    return "\n".join(lines)


def _threads(value: Any) -> str:
    if isinstance(value, str):
        return value
    return ", ".join(f"{p.get('internal_api')} {p.get('num_threads')}" for p in value) or "-"


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# --------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--sizes",
        type=parse_sizes,
        default=parse_sizes("paper,5k,50k"),
        help="comma-separated: 'paper' (default element size), node targets like 5k, 50k, 20000",
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per figure (5)")
    parser.add_argument(
        "--solve-timeout-s",
        type=float,
        default=300.0,
        help="wall-clock limit of each solver subprocess, s (300)",
    )
    parser.add_argument(
        "--equilibrium-max-nodes",
        type=int,
        default=20_000,
        help="solve the loaded state with Newton up to this many nodes; above it use a "
        "smooth displacement field (20000)",
    )
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help="output folder (benchmarks/results)"
    )
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    if args.solve_timeout_s <= 0:
        parser.error("--solve-timeout-s must be > 0")

    solvers = ["scipy"] + (["pardiso"] if "pardiso" in available_linear_solvers() else [])
    t0 = time.perf_counter()
    report: dict[str, Any] = {
        "benchmark": "needleplan FEM core",
        "created_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "command": " ".join(["python", "benchmarks/bench_fem.py", *(argv or sys.argv[1:])]),
        "settings": {
            "sizes": [label for label, _ in args.sizes],
            "repeats": args.repeats,
            "solve_timeout_s": args.solve_timeout_s,
            "equilibrium_max_nodes": args.equilibrium_max_nodes,
            "warmup_below_s": WARMUP_BELOW_S,
            "solvers": solvers,
            "needle_drag_mm": NEEDLE_DRAG_MM,
            "needle_radius_elements": NEEDLE_RADIUS_ELEMENTS,
        },
        "machine": machine_info(),
        "cases": [],
    }
    for label, target in args.sizes:
        report["cases"].append(bench_size(label, target, args, solvers))
    report["total_wall_s"] = time.perf_counter() - t0

    args.out.mkdir(parents=True, exist_ok=True)
    md = markdown(report)
    write_atomic(args.out / "fem.json", json.dumps(report, indent=2) + "\n")
    write_atomic(args.out / "fem.md", md)
    print(md)
    log(
        f"wrote {args.out / 'fem.json'} and {args.out / 'fem.md'} in {report['total_wall_s']:.0f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
