#!/usr/bin/env python3
# trajectories.csv of a `depsim run` on MPI ranks against the serial run's: the same rows
# (time, particle), and per column group the largest difference over the rows relative to
# the group's scale over the reference rows: the centres to the largest distance a particle
# travelled from its first row, the velocities to the largest speed, the angular velocities to
# the largest |omega|, the applied forces to the largest |f|; each within BOUND. Then every
# particle's last state in summary.json (centre, velocity, angular velocity, in full double
# precision where the csv prints 10 digits) relative to the same scales over the summaries,
# within FINAL_BOUND (BOUND if not given). The fates and the injections' counts in both
# summary.json files the same.
# Usage: compare_trajectories.py REFERENCE_DIR RUN_DIR BOUND [FINAL_BOUND] (.ci/mpi-test).
import csv, json, math, os, sys
ref_dir, run_dir, bound = sys.argv[1], sys.argv[2], float(sys.argv[3])
final_bound = float(sys.argv[4]) if len(sys.argv) > 4 else bound
def rows(d):
    with open(os.path.join(d, "trajectories.csv")) as f:
        return {(r["t"], r["id"]): [float(r[k]) for k in r if k not in ("t", "id")] for r in csv.DictReader(f)}
ref, run = rows(ref_dir), rows(run_dir)
assert set(ref) == set(run), f"rows differ: {sorted(set(ref) ^ set(run))[:5]}"
# Each particle's first row (t = 0, or when it entered through an injection).
start = {}
for (t, i), v in sorted(ref.items(), key=lambda kv: float(kv[0][0])):
    start.setdefault(i, v[:3])
groups = {"centres": range(0, 3), "velocities": range(3, 6), "angular velocities": range(6, 9), "forces": range(9, 12)}
def norm(v):
    return math.sqrt(sum(x * x for x in v))
worst = {}
for name, g in groups.items():
    if name == "centres":
        scale = max(norm([v[k] - start[i][k] for k in g]) for (t, i), v in ref.items())
    else:
        scale = max(norm([v[k] for k in g]) for v in ref.values())
    diff = max(norm([run[key][k] - v[k] for k in g]) for key, v in ref.items())
    worst[name] = diff / scale if scale > 0 else diff
    print(f"{run_dir}: {name} within {worst[name]:.2e} of their scale {scale:.3e} over {len(ref)} rows (bound {bound:.0e})")
assert all(w <= bound for w in worst.values()), worst
sa = json.load(open(os.path.join(ref_dir, "summary.json")))
sb = json.load(open(os.path.join(run_dir, "summary.json")))
pa = {p["id"]: p for p in sa["particles"]}
pb = {p["id"]: p for p in sb["particles"]}
assert set(pa) == set(pb), f"particles differ: {sorted(set(pa) ^ set(pb))}"
final = {}
for name, key in (("centres", "center"), ("velocities", "velocity"), ("angular velocities", "omega")):
    if name == "centres":
        scale = max(p["distance_travelled"] for p in pa.values())
    else:
        scale = max(norm(p[key]) for p in pa.values())
    diff = max(norm([x - y for x, y in zip(pa[i][key], pb[i][key])]) for i in pa)
    final[name] = diff / scale if scale > 0 else diff
    print(f"{run_dir}: last {name} (summary.json) within {final[name]:.2e} of their scale {scale:.3e} over {len(pa)} particles (bound {final_bound:.0e})")
assert all(w <= final_bound for w in final.values()), final
fa, fb = [p["fate"] for p in sa["particles"]], [p["fate"] for p in sb["particles"]]
assert fa == fb, (fa, fb)
assert sa.get("injections") == sb.get("injections"), (sa.get("injections"), sb.get("injections"))
