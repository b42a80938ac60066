"""Probe of docs/convergence.md section 5: one insertion, one JSON line.

    python docs/convergence/probe.py TAG field=value ...   (scenario overrides, as --set)

Prints the error, each target's error and displacement (and its z part), the final axial force
and ``line_normal_max``: how far (mm) the material that started on the needle's reference line
(5 to 55 mm deep, mesh nodes only) ended off the needle in its normal directions. The runs of
section 5 are in band_probes_split.jsonl.
"""

import json
import sys
import time

import numpy as np

import needleplan.embedded as em

keep = {}
orig = em.EmbeddedInsertion.step


def step(self, depth, delta):
    keep["run"] = self
    return orig(self, depth, delta)


em.EmbeddedInsertion.step = step
from needleplan.api import simulate
from needleplan.scenario import load_scenario

tag, args = sys.argv[1], sys.argv[2:]
sc = load_scenario(None, args)
t = time.perf_counter()
try:
    res, pb = simulate(sc)
except Exception as e:
    print(json.dumps(dict(tag=tag, args=args, failed=str(e)[:300])), flush=True)
    sys.exit()
r = keep["run"]
X, u, p, v = r.X, r.u, r.p, r.v
rn = X - p
an = rn @ v
radn = np.linalg.norm(rn - an[:, None] * v, axis=1)
line = (radn < 1e-6) & (an > 5) & (an < 55)
un = u[line] - (u[line] @ v)[:, None] * v
d = res.targets_final - res.targets_initial
print(
    json.dumps(
        dict(
            tag=tag,
            args=args,
            nodes=len(X),
            err=round(res.error_mm, 4),
            target_err=[round(e, 3) for e in res.target_errors_mm],
            disp=[round(float(x), 3) for x in np.linalg.norm(d, axis=1)],
            dz=[round(float(x), 3) for x in d[:, 2]],
            force=round(res.steps[-1].axial_force_N, 3),
            line_normal_max=round(float(np.linalg.norm(un, axis=1).max()), 3)
            if line.any()
            else None,
            t=round(time.perf_counter() - t, 1),
        )
    ),
    flush=True,
)
