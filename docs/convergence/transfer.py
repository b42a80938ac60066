"""Insert the plans of one convergence study into the meshes of another (docs/convergence.md).

    python docs/convergence/transfer.py PLANS.json MESHES.json REFINEMENT [--workers 2]

Takes each set's plan made at refinement 1 in PLANS.json (``needleplan convergence`` output)
and inserts it, as a ``coarse_plan`` task, with the scenario of MESHES.json at REFINEMENT.
Prints one JSON line per set (error, target displacements) and writes nothing else. Section 6
uses it to insert the uniform default's plans into the finest band mesh.
"""

import argparse
import json
from concurrent.futures import ProcessPoolExecutor

from needleplan.experiments.convergence import StudyTask, run_study_task

parser = argparse.ArgumentParser()
parser.add_argument("plans")
parser.add_argument("meshes")
parser.add_argument("refinement", type=float)
parser.add_argument("--workers", type=int, default=2)
args = parser.parse_args()
plans = json.load(open(args.plans))
scenario = json.load(open(args.meshes))["scenario"]
tasks = [
    StudyTask(t["set"], args.refinement, "coarse_plan", scenario, tuple(t["parameters"]))
    for t in plans["tasks"]
    if t["kind"] == "plan" and t["refinement"] == 1.0
]
if __name__ == "__main__":
    with ProcessPoolExecutor(args.workers) as pool:
        for out in pool.map(run_study_task, tasks):
            keep = ("set", "refinement", "nodes", "error_mm", "displacement_norm_mm", "wall_time_s")
            print(json.dumps({k: out[k] for k in keep} | {"plan_from": args.plans}), flush=True)
