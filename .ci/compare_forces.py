#!/usr/bin/env python3
# The particles' forces of two field.json files (`depsim field --json`, serial and on MPI
# ranks): force_mst and force_pd of the second within BOUND of the first relative to its
# size, torque_mst within BOUND of |force_mst| times the radius (a concentric sphere in a
# real field feels no torque: what the stress gives is rounding of the size F a, so its own
# size would measure the solves' tolerance, not the difference); torque_pd likewise against
# |force_pd| a. A run whose force_mst is null must say why ("mst_not_computed") and then only
# its PD forces are compared.
# Usage: compare_forces.py REFERENCE_JSON RUN_JSON BOUND (.ci/mpi-test).
import json, math, sys
ref, run, bound = json.load(open(sys.argv[1])), json.load(open(sys.argv[2])), float(sys.argv[3])
assert len(ref["particles"]) == len(run["particles"]) > 0
def size(v):
    return math.sqrt(sum(x * x for x in v))
def diff(a, b):
    return size([x - y for x, y in zip(a, b)])
worst = {}
for a, b in zip(ref["particles"], run["particles"]):
    rel = {"force_pd": diff(a["force_pd"], b["force_pd"]) / size(a["force_pd"]),
           "torque_pd": diff(a["torque_pd"], b["torque_pd"]) / (size(a["force_pd"]) * a["radius"])}
    if b["force_mst"] is None:
        assert b.get("mst_not_computed"), f"particle {b['id']}: force_mst null without a reason"
    else:
        rel["force_mst"] = diff(a["force_mst"], b["force_mst"]) / size(a["force_mst"])
        rel["torque_mst"] = diff(a["torque_mst"], b["torque_mst"]) / (size(a["force_mst"]) * a["radius"])
        assert a["mst_radius"] == b["mst_radius"], (a["mst_radius"], b["mst_radius"])
    for k, v in rel.items():
        worst[k] = max(worst.get(k, 0.0), v)
print(f"{sys.argv[2]}: {len(ref['particles'])} particles: " + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()) + f" from the serial field's (bound {bound:.0e})")
assert all(v <= bound for v in worst.values()), worst
