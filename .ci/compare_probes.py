#!/usr/bin/env python3
# The probes of two field.json files (`depsim field --json`, serial and on MPI ranks): at
# every probe phi, E, |E|, grad|E|^2 (and an AC field's phi_im, E_im) of the second within
# BOUND of the first, each relative to its largest size over the probes (the complex
# modulus for phi and E of an AC field): where grad|E|^2 is small a probe's own size would
# measure the potential's tolerance amplified by two derivatives, not the difference.
# Usage: compare_probes.py REFERENCE_JSON RUN_JSON BOUND (.ci/mpi-test).
import json, math, sys
ref, run, bound = json.load(open(sys.argv[1])), json.load(open(sys.argv[2])), float(sys.argv[3])
assert len(ref["probes"]) == len(run["probes"]) > 0
def vec(p, k):
    v = p.get(k)
    return None if v is None else (v if isinstance(v, list) else [v])
def size(v):
    return math.sqrt(sum(x * x for x in v))
complex_field = ref["probes"][0].get("phi_im") is not None
keys = ["phi", "E", "abs_e", "grad_e2"] + (["phi_im", "E_im"] if complex_field else [])
pair = {"phi": "phi_im", "phi_im": "phi", "E": "E_im", "E_im": "E"}
for a, b in zip(ref["probes"], run["probes"]):
    assert a["point"] == b["point"], (a["point"], b["point"])
    for k in keys:
        assert vec(b, k) is not None, f"{sys.argv[2]}: probe {b['point']} lacks {k}"
worst = {}
for k in keys:
    def magnitude(p):
        m = size(vec(p, k))
        if complex_field and k in pair:
            m = math.sqrt(m * m + size(vec(p, pair[k])) ** 2)
        return m
    scale = max(magnitude(p) for p in ref["probes"])
    d = max(size([x - y for x, y in zip(vec(a, k), vec(b, k))]) for a, b in zip(ref["probes"], run["probes"]))
    worst[k] = d / scale if scale > 0 else d
print(f"{sys.argv[2]}: {len(ref['probes'])} probes: " + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()) + f" of their largest from the serial field's (bound {bound:.0e})")
assert all(v <= bound for v in worst.values()), worst
