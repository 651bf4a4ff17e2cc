#!/usr/bin/env python3
# The particles' forces of two field.json files (`depsim field --json`, serial and on MPI
# ranks): force_mst and force_pd of the second within BOUND of the first relative to the
# largest of that force over the particles (a particle where the field's gradient vanishes
# feels rounding alone, which its own size would magnify), torque_mst and torque_pd within
# BOUND of the largest |force| times its radius (a concentric sphere in a real field feels no
# torque: what the stress gives is rounding of the size F a). A run whose force_mst is null
# must say why ("mst_not_computed"), and then only its PD forces are compared.
# Usage: compare_forces.py REFERENCE_JSON RUN_JSON BOUND (.ci/mpi-test).
import json, math, sys
ref, run, bound = json.load(open(sys.argv[1])), json.load(open(sys.argv[2])), float(sys.argv[3])
pairs = list(zip(ref["particles"], run["particles"]))
assert len(ref["particles"]) == len(run["particles"]) > 0
def size(v):
    return math.sqrt(sum(x * x for x in v))
def diff(a, b):
    return size([x - y for x, y in zip(a, b)])
mst = all(b["force_mst"] is not None for _, b in pairs)
for _, b in pairs:
    if b["force_mst"] is None:
        assert b.get("mst_not_computed"), f"particle {b['id']}: force_mst null without a reason"
kinds = [("force_pd", "torque_pd")] + ([("force_mst", "torque_mst")] if mst else [])
worst = {}
for force, torque in kinds:
    f_scale = max(size(a[force]) for a, _ in pairs)
    t_scale = max(size(a[force]) * a["radius"] for a, _ in pairs)
    worst[force] = max(diff(a[force], b[force]) for a, b in pairs) / f_scale
    worst[torque] = max(diff(a[torque], b[torque]) for a, b in pairs) / t_scale
if mst:
    for a, b in pairs:
        assert a["mst_radius"] == b["mst_radius"], (a["mst_radius"], b["mst_radius"])
print(f"{sys.argv[2]}: {len(pairs)} particles: " + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()) + f" of the largest from the serial field's (bound {bound:.0e})")
assert all(v <= bound for v in worst.values()), worst
