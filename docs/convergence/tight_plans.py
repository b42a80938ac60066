"""Band plans with a tighter optimizer stop, inserted at refinement 2 (docs/convergence.md s. 6).

    python docs/convergence/tight_plans.py docs/convergence/sets1_5_9_band.json 5,9

Re-plans each set on the study's base mesh with ``optimizer.tolerance_rel = 0.001`` and 0.01
mm / 0.01 deg minimum steps (20 iterations at most), then inserts the plan at refinement 2.
Prints one JSON line per set.
"""

import copy
import json
import sys
from concurrent.futures import ProcessPoolExecutor

from needleplan.experiments.convergence import StudyTask, run_study_task


def plan_and_transfer(job):
    """Plan set ``job[0]`` with scenario ``job[1]`` at refinement 1, insert it at 2."""
    set_id, scenario = job
    plan = run_study_task(StudyTask(set_id, 1.0, "plan", scenario))
    moved = run_study_task(
        StudyTask(set_id, 2.0, "coarse_plan", scenario, tuple(plan["parameters"]))
    )
    return {
        "set": set_id,
        "plan_error_mm": plan["error_mm"],
        "simulations": plan["simulations"],
        "stop_reason": plan["stop_reason"],
        "parameters": plan["parameters"],
        "error_at_r2_mm": moved["error_mm"],
        "nodes_r2": moved["nodes"],
    }


if __name__ == "__main__":
    scenario = copy.deepcopy(json.load(open(sys.argv[1]))["scenario"])
    scenario["optimizer"].update(
        tolerance_rel=0.001, min_step_mm=0.01, min_step_deg=0.01, max_iterations=20
    )
    sets = [int(s) for s in sys.argv[2].split(",")]
    with ProcessPoolExecutor(2) as pool:
        for out in pool.map(plan_and_transfer, [(s, scenario) for s in sets]):
            print(json.dumps(out), flush=True)
