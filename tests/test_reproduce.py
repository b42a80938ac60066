"""A reduced run of the paper's experiment (coarse mesh, two sets) through the CLI."""

import json

import pytest
from typer.testing import CliRunner

from needleplan.cli import app
from needleplan.experiments.paper import PAPER_TABLE_II, set_targets, target_sets

runner = CliRunner()


def test_target_grid_numbering():
    sets = target_sets()
    assert sets[1] == (35.0, 40.0) and sets[5] == (45.0, 30.0) and sets[9] == (55.0, 20.0)
    t = set_targets(5)
    assert t.tolist() == [[45.0, 35.0, 30.0], [45.0, 25.0, 30.0], [45.0, 15.0, 30.0]]
    assert sorted(PAPER_TABLE_II) == list(range(1, 10))


@pytest.fixture(scope="module")
def reduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro") / "r"
    res = runner.invoke(
        app,
        [
            "reproduce",
            "--out",
            str(out),
            "--quiet",
            "--sets",
            "5,9",
            "--baseline-sets",
            "9",
            "--max-evaluations",
            "8",
            "--workers",
            "2",
            "--set",
            "mesh.preset=uniform",
            "--set",
            "mesh.element_size_mm=18",
            "--set",
            "simulation.step_mm=2",
            "--no-paper-resolution",
            "--no-robustness",
            "--set",
            "optimizer.adaptive_damping=true",  # the damped variant beside the paper's rule
        ],
    )
    assert res.exit_code == 0, res.output
    return out, res.output


def test_reduced_reproduce_writes_the_report(reduced):
    out, text = reduced
    data = json.loads((out / "reproduce.json").read_text())
    assert [s["set"] for s in data["sets"]] == [5, 9]
    for s in data["sets"]:
        for key in (
            "set",
            "targets",
            "iterations",
            "first_error_mm",
            "last_error_mm",
            "insertion_point",
            "yaw_deg",
            "pitch_deg",
            "depth_mm",
        ):
            assert key in s
        assert s["stop_reason"] in ("converged", "cycle", "stalled")
        # the plan's undamped residual and damped step, as recorded in its iteration
        plan_it = s["history"][[h["error_mm"] for h in s["history"]].index(s["last_error_mm"])]
        assert s["residual_ratio"] == plan_it["residual_ratio"]
        assert s["step_ratio"] == plan_it["step_ratio"]
        assert s["converged"] == (s["residual_ratio"] <= 1.0)
        assert s["robustness"] is None
        assert s["mesh_nodes"] > 0
        assert s["last_error_mm"] < s["first_error_mm"]
        assert s["iterations"] == len(s["history"])
        assert s["insertion_point"][1] == pytest.approx(70.0)
        # the plan is a simulated pose: the last one when converged, else the best one
        errors = [h["error_mm"] for h in s["history"]]
        plan_error = errors[-1] if s["converged"] else min(errors)
        assert s["last_error_mm"] == pytest.approx(plan_error)
    assert [s["set"] for s in data["linear"]] == [5, 9]
    assert [s["set"] for s in data["paper_rule"]] == [5, 9]  # the undamped comparison
    for p in data["paper_rule"]:
        # the paper's rule (the default) removes most of the error (a straight needle cannot
        # pass exactly through displaced targets that are not collinear: about 1 mm remains on
        # this coarse mesh); the damped variant above may stall before that
        assert p["converged"] and p["last_error_mm"] < 0.2 * p["first_error_mm"]
    assert "(d) The paper's exact update" in (out / "comparison.md").read_text()
    assert data["nelder_mead"][0]["n_simulations"] <= 9
    assert data["paper_resolution"] is None
    # the paper's rule (undamped) is what Table II compares with the paper's iteration counts
    table2 = (out / "table2.md").read_text()
    pr5 = next(p for p in data["paper_rule"] if p["set"] == 5)
    row = next(r for r in table2.splitlines() if r.startswith("| 5 |"))
    assert row.startswith(f"| 5 | {pr5['n_simulations']} | 3 | {pr5['stop_reason']} |")
    assert "Robustness of the plans" not in table2
    # Table III lists the paper's targets in the paper's order (y = 15, 25, 35)
    t3 = (out / "table3.md").read_text().splitlines()
    assert [r.split("|")[1].strip() for r in t3[2:5]] == [
        "1st target location (mm)",
        "2nd target location (mm)",
        "3rd target location (mm)",
    ]
    assert [r.split("|")[3].strip() for r in t3[2:5]] == [
        "(45, 15, 30)",
        "(45, 25, 30)",
        "(45, 35, 30)",
    ]
    assert "yaw in y-z toward +z" in (out / "yaw_pitch.md").read_text()
    for name in (
        "table2.md",
        "table3.md",
        "comparison.md",
        "yaw_pitch.md",
        "fig5_target_grid.png",
        "error_history.png",
        "fig4_set5.png",
    ):
        assert (out / name).stat().st_size > 100
    assert "| 5 |" in (out / "table2.md").read_text()
    assert "Table II" in text and "| 9 |" in text


def _tiny(element_size_mm):
    from needleplan.scenario import load_scenario

    # the damped variant, so that the paper's rule runs as a separate comparison
    return load_scenario(
        None,
        [
            "mesh.preset=uniform",
            f"mesh.element_size_mm={element_size_mm}",
            "simulation.step_mm=2",
            "optimizer.adaptive_damping=true",
        ],
    )


def test_paper_preset_is_the_13_mm_phantom_whatever_the_element_size():
    from needleplan.scenario import MESH_PRESETS, load_scenario

    assert MESH_PRESETS["paper"] == {
        "element_size_mm": 13.0,
        "refinement": 1.0,
        "band": None,
        "axial_element_size_mm": None,
    }
    sc = load_scenario(None, ["mesh.element_size_mm=8", "mesh.preset=paper"])
    assert sc.mesh.element_size_mm == 13.0 and sc.mesh.preset == "paper"
    mesh = sc.mesh.load()
    ref = load_scenario(None, ["mesh.preset=uniform", "mesh.element_size_mm=13"]).mesh.load()
    assert mesh.n_nodes == ref.n_nodes == 653 and mesh.n_elements == 2480
    # with the bottom face held, 570 free nodes: the paper's node count
    fixed, _ = sc.supports.build(mesh)
    assert mesh.n_nodes - fixed.size == 570


def test_second_resolution_is_skipped_when_it_simulates_the_same():
    from needleplan.experiments.reproduce import second_resolution_tasks

    a = _tiny(18)
    assert second_resolution_tasks(a, None, [5]) == []
    assert second_resolution_tasks(a, a, [5]) == []
    same = a.model_copy(update={"mesh": a.mesh.model_copy(update={"preset": "paper"})})
    assert second_resolution_tasks(a, same, [5]) == []  # the preset's name alone changes nothing
    b = _tiny(20)
    tasks = second_resolution_tasks(a, b, [5, 9], robustness=True)
    assert sorted((t.set_id, t.method, t.companions) for t in tasks) == [
        (5, "linefit", ("paper-rule",)),
        (9, "linefit", ("paper-rule",)),
    ]
    assert all(t.scenario["mesh"]["element_size_mm"] == 20 for t in tasks)
    assert [t.robustness for t in tasks if t.method == "linefit"] == [True, True]


def test_reproduce_tabulates_table_ii_at_two_resolutions():
    from needleplan.experiments.reproduce import run_reproduction, table2_markdown

    main, paper = _tiny(22), _tiny(25)
    data = run_reproduction(
        main,
        paper_scenario=paper,
        sets=[5],
        baseline_sets=[],
        compare_linear=False,
        robustness=True,
        workers=2,  # the same set and method at two resolutions: distinct task keys
    )
    for s in (data["sets"][0], data["paper_resolution"]["sets"][0]):
        rob = s["robustness"]
        assert [(p["parameter"], p["delta"]) for p in rob["perturbations"]] == [
            ("depth_mm", -0.5),
            ("depth_mm", 0.5),
            ("yaw_deg", -0.5),
            ("yaw_deg", 0.5),
            ("pitch_deg", -0.5),
            ("pitch_deg", 0.5),
        ]
        assert rob["plan_error_mm"] == pytest.approx(s["last_error_mm"])
        assert rob["max_error_mm"] == max(p["error_mm"] for p in rob["perturbations"])
    pr = data["paper_resolution"]
    assert not pr["same_as_default"]
    n_main, n_paper = data["sets"][0]["mesh_nodes"], pr["sets"][0]["mesh_nodes"]
    assert n_paper < n_main  # the coarser mesh
    assert [e["set"] for e in pr["paper_rule"]] == [5]
    text = table2_markdown(data)
    assert f"paper's resolution ({n_paper} nodes" in text
    assert f"default resolution ({n_main} nodes" in text
    # paper's rule, damped and robustness rows, at each resolution
    assert text.count("| 5 |") == 6 and text.count("Robustness of the plans") == 2


def test_reproduce_runs_a_second_resolution_that_simulates_the_same_only_once():
    from needleplan.experiments.reproduce import run_reproduction, table2_markdown

    main = _tiny(25)
    data = run_reproduction(
        main,
        paper_scenario=main,
        sets=[9],
        baseline_sets=[],
        compare_linear=False,
        robustness=False,
        workers=1,
    )
    pr = data["paper_resolution"]
    assert pr["same_as_default"] and pr["sets"] == [] and pr["paper_rule"] == []
    assert [e["set"] for e in data["sets"]] == [9] and len(data["paper_rule"]) == 1
    text = table2_markdown(data)
    assert "default resolution, which is the paper's resolution" in text
    assert text.count("### Table II") == 1


def test_paper_rule_runs_separately_unless_the_scenario_is_the_paper_rule(tmp_path):
    """The default's tighter stop is not the paper's: the paper's rule is run too, with the
    paper's 1 % stop, in its set's linefit task (sharing the poses both simulate: the same
    results as a task of its own); a scenario that is the paper's rule runs it once."""
    from needleplan.experiments.paper import Task, run_task
    from needleplan.experiments.reproduce import build_tasks, follows_paper_rule
    from needleplan.planning.linefit import PAPER_STOP_RULE
    from needleplan.scenario import load_scenario

    sc = load_scenario(None, ["mesh.preset=uniform", "mesh.element_size_mm=25"])
    assert sc.optimizer.adaptive_damping is False and not follows_paper_rule(sc)
    tasks = build_tasks(sc, [5, 9], [], False, 8)
    assert sorted((t.set_id, t.method, t.companions) for t in tasks) == [
        (5, "linefit", ("paper-rule",)),
        (9, "linefit", ("paper-rule",)),
    ]
    rule = [
        f"optimizer.{k}={v}"
        for k, v in zip(
            ("tolerance_rel", "min_step_mm", "min_step_deg"), PAPER_STOP_RULE, strict=True
        )
    ]
    paper = load_scenario(None, ["mesh.preset=uniform", "mesh.element_size_mm=25", *rule])
    assert follows_paper_rule(paper)
    tasks = build_tasks(paper, [5, 9], [], False, 8)
    assert sorted((t.set_id, t.method, t.companions) for t in tasks) == [
        (5, "linefit", ()),
        (9, "linefit", ()),
    ]
    # the paper-rule task stops by the paper's rule whatever the scenario's: on a coarse mesh
    # with 5 mm steps it takes no more simulations than the tight scenario's own method
    coarse = ["mesh.preset=uniform", "mesh.element_size_mm=25", "simulation.step_mm=5"]
    raw = load_scenario(None, coarse).model_dump(mode="json")
    tight = run_task(Task(5, "linefit", raw))
    loose = run_task(Task(5, "paper-rule", raw))
    same = run_task(Task(5, "linefit", load_scenario(None, [*coarse, *rule]).model_dump()))
    assert loose["n_simulations"] == same["n_simulations"] <= tight["n_simulations"]
    assert loose["last_error_mm"] == pytest.approx(same["last_error_mm"], abs=1e-9)
    # in one task, the paper's rule after linefit: both results as in tasks of their own (a
    # simulation is a pure function of its inputs), the poses they share simulated once
    both = run_task(Task(5, "linefit", raw, companions=("paper-rule",)))
    (shared,) = both.pop("companions")
    timeless = ("wall_time_s", "shared_simulations")
    assert {k: v for k, v in both.items() if k not in timeless} == {
        k: v for k, v in tight.items() if k not in timeless
    }
    assert {k: v for k, v in shared.items() if k not in timeless} == {
        k: v for k, v in loose.items() if k not in timeless
    }
    common = 0
    for a, b in zip(tight["iterations"], loose["iterations"], strict=False):
        if a["parameters"] != b["parameters"]:
            break
        common += 1
    assert shared["shared_simulations"] == common >= 1
    with pytest.raises(ValueError, match="companion"):
        run_task(Task(5, "linear", raw, companions=("paper-rule",)))
