"""Held-out body-fitted reference forces, computed with ngsolve_forces.py's own functions.

Same geometry (DEP cage at +-1 V, eps_c = 1), mesh parameters (MESH_A), solver (order 4, static
condensation + sparse Cholesky / CG + BDDC) and force integral as that script's reference
variant A, plus its variant C (same solution, second stress radius) as the "radius2" convergence
check: this driver only supplies a different case list and output file.

Usage: OMP_NUM_THREADS=1 nice -n 19 bench/peers/.venv/bin/python bench/reference/heldout.py
           [--cases "scan z=0.2369,H1"] [--out heldout.json] [--budget SECONDS]
  Cases run in the order below; results are merged into the JSON file after every case.
  --budget: no new case is started once this much wall time has passed (default: no limit).
"""

import argparse
import hashlib
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import ngsolve_forces as nf  # noqa: E402  (sets SetNumThreads(1); no TaskManager is used)

nf.ngs.SetNumThreads(1)

# (name, note, spheres): spheres as ((cx, cy, cz) mm, a mm, eps_p)
SCAN_X, SCAN_Y, SCAN_A, SCAN_EPS = 0.06545, 0.25, 0.05, 1.5
CASES = [
    (f"scan z={zc}",
     f"a=0.05 eps_p=1.5 ({SCAN_X},{SCAN_Y},{zc}): z-scan along the wall x=0 past the lower "
     f"edge of the x- electrode (z=0.25), gap {SCAN_X - SCAN_A:.5f} = "
     f"{(SCAN_X - SCAN_A) / SCAN_A:.3f}a to x=0",
     [((SCAN_X, SCAN_Y, zc), SCAN_A, SCAN_EPS)])
    for zc in (0.2369, 0.2584, 0.2475, 0.225, 0.27)
] + [
    ("H1", "a=0.05 eps_p=1.5 (0.075,0.25,0.30)", [((0.075, 0.25, 0.30), 0.05, 1.5)]),
    ("H2", "a=0.05 eps_p=1.5 (0.12,0.25,0.18)", [((0.12, 0.25, 0.18), 0.05, 1.5)]),
    ("H3", "a=0.05 eps_p=0.5 (0.30,0.25,0.10): negative DEP", [((0.30, 0.25, 0.10), 0.05, 0.5)]),
    ("H4", "a=0.05 eps_p=1.5 (0.16,0.25,0.09)", [((0.16, 0.25, 0.09), 0.05, 1.5)]),
    ("H5", "a=0.075 eps_p=1.5 (0.12,0.25,0.70)", [((0.12, 0.25, 0.70), 0.075, 1.5)]),
    ("H6", "a=0.05 eps_p=1.5 (0.45,0.15,0.35)", [((0.45, 0.15, 0.35), 0.05, 1.5)]),
]
ORDER = [c[0] for c in CASES]


def script_hash():
    with open(nf.__file__, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


def load(path):
    if os.path.exists(path):
        with open(path) as fh:
            return json.load(fh)
    return {"units": "eps0 V^2 (V = 1 V, eps_c = 1, lengths in mm)", "method": nf.METHOD,
            "cases": []}


def store(path, data, res, sha):
    data["method"] = (nf.METHOD + ". Held-out cases: variant A (reference) and C (radius2) only, "
                      "computed by heldout.py with ngsolve_forces.py's functions")
    data["script_sha256"] = sha
    cases = [c for c in data["cases"] if c["name"] != res["name"]]
    cases.append(res)
    cases.sort(key=lambda c: ORDER.index(c["name"]) if c["name"] in ORDER else len(ORDER))
    data["cases"] = cases
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(data, fh, indent=1)
    os.replace(tmp, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default="", help="comma-separated case names (default: all)")
    ap.add_argument("--out", default=os.path.join(HERE, "heldout.json"))
    ap.add_argument("--budget", type=float, default=0.0,
                    help="start no new case after this many seconds (0: no limit)")
    args = ap.parse_args()
    want = [c.strip() for c in args.cases.split(",") if c.strip()] or ORDER
    byname = {c[0]: c for c in CASES}
    sha = script_hash()
    nf.log(f"ngsolve_forces.py sha256 {sha}")
    t0 = time.time()
    for name in want:
        if args.budget and time.time() - t0 > args.budget:
            nf.log(f"budget of {args.budget:.0f} s spent: {name} and later cases not started")
            break
        _, note, spheres = byname[name]
        res = nf.stage_a(name, note, spheres)   # variants A and C, exactly as the script does
        res["name"] = name
        store(args.out, load(args.out), res, sha)
        nf.log(f"  [{time.time() - t0:.0f} s so far]")


if __name__ == "__main__":
    main()
