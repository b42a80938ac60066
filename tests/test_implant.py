"""Implant plans: validation, seed landing, needle independence, Dask runs equal to serial."""

import json
import os
import signal
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from dask_cluster import SubprocessCluster
from needleplan.implant import build_tasks, load_plan, run_implant
from needleplan.implant.deposition import needle_task, rest_positions
from needleplan.implant.plan import ImplantPlan, PlanError
from needleplan.output.vti import read_vti, write_vti

SMALL = Path(__file__).parent / "data" / "implant_small.toml"


def strip(data):
    """implant.json data as JSON text would hold it (everything must agree)."""
    return json.loads(json.dumps(data))


@pytest.fixture(scope="module")
def small_plan():
    return load_plan(SMALL)


@pytest.fixture(scope="module")
def serial(small_plan, tmp_path_factory):
    data, dose = run_implant(small_plan, tmp_path_factory.mktemp("serial"), workers=0)
    return data, dose


def test_plan_validation_names_the_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "[[needles]]\nhole_mm = [42, 30]\nseed_depths_mm = [30, 40]\n"
        "[[needles]]\nhole_mm = [45, 30]\nseed_depths_mm = [30]\n"
        "[[needles]]\nhole_mm = [45, 30]\nseed_depths_mm = [30, 80]\n"
    )
    with pytest.raises(PlanError) as info:
        load_plan(bad)
    text = str(info.value)
    assert "bad.toml: invalid implant plan" in text
    assert "needles.1: Value error, a needle needs at least 2 seeds" in text
    with pytest.raises(PlanError, match=r"needles.0.hole_mm: \[42.0, 30.0\] is not a template"):
        load_plan(bad, ["needles.1.seed_depths_mm=[30, 40]", "needles.2.seed_depths_mm=[30,40]"])
    with pytest.raises(PlanError, match=r"needles.2: seed 1 at \[45.0, -10.0, 30.0\]"):
        load_plan(bad, ["needles.0.hole_mm=[40, 30]", "needles.1.seed_depths_mm=[30, 40]"])
    ok = load_plan(
        bad,
        [
            "needles.0.hole_mm=[40, 30]",
            "needles.1.seed_depths_mm=[30, 40]",
            "needles.2.seed_depths_mm=[30,40]",
            "scenario.mesh.preset=uniform",
            "scenario.mesh.element_size_mm=18",
        ],
    )
    np.testing.assert_allclose(ok.planned_seeds(0), [[40, 40, 30], [40, 30, 30]])
    assert ok.scenario.mesh.element_size_mm == 18 and ok.prescription_Gy == 145
    with pytest.raises(PlanError, match=r"needles.0.hole_mm: \[95.0, 30.0\] is outside the front"):
        load_plan(bad, ["needles.0.hole_mm=[95, 30]", "needles.1.seed_depths_mm=[30, 40]"])
    with pytest.raises(PlanError, match="not an index"):
        load_plan(bad, ["needles.7.hole_mm=[40, 30]"])


def test_rest_positions_invert_an_affine_deformation(cube, rng):
    A = np.array([[1.1, 0.05, 0.0], [0.02, 0.95, 0.1], [0.0, -0.03, 1.05]])
    b = np.array([0.1, -0.2, 0.05])
    X = cube.nodes
    res = SimpleNamespace(reference_nodes=X, displacement=X @ A.T + b - X)
    ref = rng.uniform(0.05, 0.95, (20, 3))
    np.testing.assert_allclose(rest_positions(res, cube.tets, ref @ A.T + b), ref, atol=1e-12)


def test_seeds_land_where_planned_without_friction_and_tip_forces(small_plan):
    sc = small_plan.scenario.model_dump(mode="json")
    sc["interaction"] = dict.fromkeys(
        (
            "static_friction_N_per_mm",
            "kinetic_friction_N_per_mm",
            "puncture_force_N",
            "cutting_force_N",
        ),
        0.0,
    )
    seeds = small_plan.planned_seeds(0)
    spec = {
        "scenario": sc,
        "hole_mm": small_plan.hole_point(0).tolist(),
        "seeds_mm": seeds.tolist(),
        "front_y_mm": 70.0,
        "mode": "uncompensated",
    }
    out = needle_task(spec)
    np.testing.assert_allclose(out["seeds_displaced_mm"], seeds, atol=1e-9)
    np.testing.assert_allclose(out["seeds_landed_mm"], seeds, atol=1e-9)
    assert max(out["seed_errors_mm"]) < 1e-9


def test_needles_are_independent(small_plan, serial, tmp_path):
    # needle 1 alone gives exactly what it gives inside the two-needle plan
    raw = small_plan.model_dump(mode="json")
    raw["needles"] = raw["needles"][1:]
    alone, _ = run_implant(ImplantPlan.model_validate(raw), tmp_path, workers=0)
    both = serial[0]["needles"][1]
    for mode in ("uncompensated_full_insertion", "compensated_full_insertion"):
        assert alone["needles"][0][mode] == both[mode]


def test_serial_results_are_consistent(small_plan, serial):
    data, dose = serial
    assert set(data["dose"]) == {
        "planned",
        "uncompensated_full_insertion",
        "compensated_full_insertion",
        "uncompensated_withdrawal",
        "compensated_withdrawal",
    }
    # mode (b), seeds released on withdrawal, is computed
    assert data["not_computed"] == {}
    assert data["dose"]["uncompensated_withdrawal"]["D90_Gy"] > 0
    n0 = data["needles"][0]
    assert n0["hole_mm"] == [35.0, 30.0]
    assert (
        data["seed_errors"]["compensated_withdrawal"]["max_mm"]
        < data["seed_errors"]["uncompensated_withdrawal"]["max_mm"]
    )
    modes = ("uncompensated_full_insertion", "compensated_full_insertion")
    for mode in (*modes, "uncompensated_withdrawal", "compensated_withdrawal"):
        e = np.linalg.norm(np.subtract(n0[mode]["seeds_landed_mm"], n0["seeds_planned_mm"]), axis=1)
        np.testing.assert_allclose(n0[mode]["seed_errors_mm"], e)
    # the optimizer lands the seeds much closer than the straight needle
    assert (
        data["seed_errors"]["compensated_full_insertion"]["mean_mm"]
        < 0.5 * data["seed_errors"]["uncompensated_full_insertion"]["mean_mm"]
    )
    # metrics recomputed from the grid independently of implant_metrics
    d, m = dose.doses["planned"], dose.masks["prostate"]
    v100 = 100 * np.mean(d[m] >= data["prescription_Gy"])
    assert data["dose"]["planned"]["V100_pct"] == pytest.approx(v100, rel=1e-12)
    assert data["dose"]["planned"]["D90_Gy"] == pytest.approx(np.percentile(d[m], 10), rel=0.02)


def test_embedded_default_cluster_equals_serial(small_plan, serial, tmp_path):
    data, _ = run_implant(small_plan, tmp_path)  # workers=None: sized to the machine
    assert strip(data) == strip(serial[0])


def test_interrupted_run_resumes_to_the_same_results(small_plan, serial, tmp_path):
    def stop(done, total, key):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_implant(small_plan, tmp_path, workers=0, progress=stop)
    assert len(list((tmp_path / "tasks").glob("*.json"))) == 2
    seen = []
    data, _ = run_implant(small_plan, tmp_path, workers=0, progress=lambda *a: seen.append(a))
    from needleplan.implant.run import build_tasks

    n = len(build_tasks(small_plan))  # 2 needles x 4 modes (a: compensated or not; b: the same)
    assert n == 8
    assert seen[0] == (2, n, None) and len(seen) == n - 1
    assert strip(data) == strip(serial[0])


@pytest.fixture
def cluster(tmp_path):
    c = SubprocessCluster(tmp_path, n_workers=2)
    try:
        yield c
    finally:
        c.close()


def test_real_scheduler_two_worker_processes_and_a_killed_worker(
    small_plan, serial, cluster, tmp_path
):
    from distributed import Client

    with Client(cluster.address) as client:
        client.wait_for_workers(2, timeout=60)
        data, _ = run_implant(small_plan, tmp_path / "a", scheduler=cluster.address)
        assert strip(data) == strip(serial[0])
        # again, killing a busy worker once the first task has finished
        killed = []
        pids = {p.pid: p for p in cluster.workers}
        pid_of = client.run(os.getpid)  # worker address -> pid

        def kill_one(done, total, key):
            if key is None or killed:
                return
            busy = [a for a, ks in client.processing().items() if ks] or list(pid_of)
            pid = pid_of[busy[0]]
            assert pid in pids
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

        data, _ = run_implant(
            small_plan, tmp_path / "b", scheduler=cluster.address, progress=kill_one
        )
        assert killed and sum(p.poll() is None for p in cluster.workers) == 1
        assert strip(data) == strip(serial[0])


def test_cli_writes_every_output(tmp_path):
    from typer.testing import CliRunner

    from needleplan.cli import app

    r = CliRunner().invoke(
        app,
        [
            "implant",
            str(SMALL),
            "--out",
            str(tmp_path),
            "--workers",
            "0",
            "--quiet",
            "--set",
            "dose.grid_mm=5",
        ],
    )
    assert r.exit_code == 0, r.output
    for name in ("implant.json", "dose.vti", "dvh.png", "template_errors.png", "report.md"):
        assert (tmp_path / name).is_file()
    data = json.loads((tmp_path / "implant.json").read_text())
    assert data["prescription_Gy"] == 145 and len(data["needles"]) == 2
    vti = read_vti(tmp_path / "dose.vti")
    assert vti["arrays"]["dose_planned_Gy"].shape == tuple(data["grid"]["shape"])
    r = CliRunner().invoke(
        app, ["implant", str(SMALL), "--out", str(tmp_path), "--set", "needles.0.hole_mm=[1,2]"]
    )
    assert r.exit_code == 2 and "needles.0.hole_mm" in r.output
    # the same command again resumes: every task is read back, same implant.json
    before = (tmp_path / "implant.json").read_text()
    r = CliRunner().invoke(
        app,
        [
            "implant",
            str(SMALL),
            "--out",
            str(tmp_path),
            "--workers",
            "0",
            "--set",
            "dose.grid_mm=5",
        ],
    )
    # 2 needles x 4 modes (full insertion and withdrawal, each compensated or not)
    assert r.exit_code == 0 and "(done before: 8)" in r.output
    assert (tmp_path / "implant.json").read_text() == before
    assert len(build_tasks(load_plan(SMALL))) == 8
    r = CliRunner().invoke(app, ["schema", "--implant"])
    assert r.exit_code == 0 and "needles" in json.loads(r.output)["properties"]


def test_vti_round_trip_in_vtk_order(tmp_path):
    i, j, k = np.meshgrid(np.arange(3), np.arange(4), np.arange(5), indexing="ij")
    a = (i + 10 * j + 100 * k).astype(np.float64)
    write_vti(tmp_path / "a.vti", (1.0, 2.0, 3.0), 0.5, {"a": a, "m": a > 50})
    back = read_vti(tmp_path / "a.vti")
    np.testing.assert_array_equal(back["arrays"]["a"], a)
    np.testing.assert_array_equal(back["arrays"]["m"], (a > 50).astype(np.uint8))
    assert back["origin_mm"] == (1.0, 2.0, 3.0) and back["spacing_mm"] == 0.5
    flat = back["arrays"]["a"].ravel(order="F")
    assert flat[:4].tolist() == [0.0, 1.0, 2.0, 10.0]  # x varies fastest


def test_yaml_plan_with_scenario_file_and_explicit_seed_points(tmp_path, small_plan):
    import yaml

    (tmp_path / "tissue.toml").write_text(
        '[mesh]\nkind = "phantom"\npreset = "uniform"\nelement_size_mm = 18\n'
        "[simulation]\nstep_mm = 10\n"
    )
    seeds = small_plan.planned_seeds(1).tolist()
    (tmp_path / "plan.yaml").write_text(
        yaml.safe_dump(
            {
                "scenario": "tissue.toml",
                "seeds": {"air_kerma_strength_U": 0.4},
                "needles": [
                    {"hole_mm": [55, 25], "seeds_mm": seeds, "air_kerma_strength_U": 0.6},
                    {"hole_mm": [35, 30], "seed_depths_mm": [35, 45]},
                ],
            }
        )
    )
    plan = load_plan(tmp_path / "plan.yaml")
    assert plan.scenario.mesh.element_size_mm == 18 and plan.scenario.simulation.step_mm == 10
    np.testing.assert_allclose(plan.planned_seeds(0), seeds)
    assert plan.strength_U(0) == 0.6 and plan.strength_U(1) == 0.4
    np.testing.assert_allclose(plan.planned_seeds(1), [[35, 35, 30], [35, 25, 30]])
    (tmp_path / "both.yaml").write_text(
        yaml.safe_dump(
            {"needles": [{"hole_mm": [55, 25], "seeds_mm": seeds, "seed_depths_mm": [30, 40]}]}
        )
    )
    with pytest.raises(PlanError, match="exactly one of seed_depths_mm and seeds_mm"):
        load_plan(tmp_path / "both.yaml")


def test_dose_scales_with_each_needles_strength(small_plan):
    from needleplan.implant.run import compute_dose

    raw = small_plan.model_dump(mode="json")
    raw["dose"]["grid_mm"] = 6.0
    a = ImplantPlan.model_validate(raw)
    raw["needles"][1]["air_kerma_strength_U"] = 3 * a.strength_U(1)
    b = ImplantPlan.model_validate(raw)
    axis = [np.array([0.0, -1.0, 0.0])]
    one = {"c": ([a.planned_seeds(0), a.planned_seeds(1)], axis * 2)}
    only0 = {"c": ([a.planned_seeds(0), np.zeros((0, 3))], axis * 2)}
    only1 = {"c": ([np.zeros((0, 3)), a.planned_seeds(1)], axis * 2)}
    d0 = compute_dose(a, only0).doses["c"]
    d1 = compute_dose(a, only1).doses["c"]
    np.testing.assert_allclose(compute_dose(a, one).doses["c"], d0 + d1, rtol=1e-12)
    np.testing.assert_allclose(compute_dose(b, one).doses["c"], d0 + 3 * d1, rtol=1e-12)


def test_compensating_needle_stops_inside_the_tissue():
    """A plan deeper than the 70 mm block is clamped 2 mm before the exit (the back face)."""
    from needleplan.implant.deposition import EXIT_MARGIN_MM, within_tissue
    from needleplan.needle.pose import NeedlePose
    from needleplan.scenario import load_scenario

    problem = load_scenario(None, ["mesh.preset=uniform", "mesh.element_size_mm=18"]).build()
    deep = NeedlePose(np.array([45.0, 70.0, 30.0]), np.array([0.0, -1.0, 0.0]), 100.0)
    assert within_tissue(problem, deep).depth_mm == pytest.approx(70.0 - EXIT_MARGIN_MM)
    inside = NeedlePose(np.array([45.0, 70.0, 30.0]), np.array([0.0, -1.0, 0.0]), 40.0)
    assert within_tissue(problem, inside) is inside
