#!/bin/sh
# Peer comparison of issue 6: depsim against NGSolve on the same two sub-problems, same mesh
# (NX x NY x NZ hexahedra of the 1 x 0.5 x 1 mm box, six tetrahedra each), same tolerance
# (1e-8), same threads, in one run, interleaved, fastest of REPEAT:
#   (A) the P2 potential of the DEP cage with one particle, cold, set-up included;
#   (B) one generalised Stokes solve (alpha h^2/nu = 10, Taylor-Hood P2-P1), cold, set-up
#       included.
# NGSolve comes from PyPI into bench/peers/.venv (never needed to build or test depsim).
# DOLFINx has no PyPI distribution ("fenics-dolfinx": no matching distribution), so it is not
# compared here.
#
# Usage: bench/peers/run.sh [NX NY NZ [THREADS [REPEAT]]]    (default 32 16 32 2 3)
# Prints a markdown table; docs/BENCHMARKS.md records it with the machine and date.
set -eu
cd "$(dirname "$0")/../.."
NX=${1:-32}; NY=${2:-16}; NZ=${3:-32}; THREADS=${4:-2}; REPEAT=${5:-3}
VENV=bench/peers/.venv
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet ngsolve
fi
cargo build --release --quiet
OUT=$(mktemp -d)
export RAYON_NUM_THREADS="$THREADS"
i=1
while [ "$i" -le "$REPEAT" ]; do
    target/release/depsim bench --cells "${NX}x${NY}x${NZ}" --repeat 1 --json > "$OUT/depsim_potential_$i.json"
    target/release/depsim bench --stokes-cold --cells "${NX}x${NY}x${NZ}" --repeat 1 --json > "$OUT/depsim_stokes_$i.json"
    "$VENV/bin/python" bench/peers/ngsolve_peer.py "$NX" "$NY" "$NZ" "$THREADS" > "$OUT/ngsolve_$i.json"
    i=$((i + 1))
done
"$VENV/bin/python" - "$OUT" "$REPEAT" <<'EOF'
import json, sys, platform, datetime, os
out, rep = sys.argv[1], int(sys.argv[2])
pot = [json.load(open(f"{out}/depsim_potential_{i}.json"))[0] for i in range(1, rep + 1)]
sto = [json.load(open(f"{out}/depsim_stokes_{i}.json")) for i in range(1, rep + 1)]
ngs = [json.load(open(f"{out}/ngsolve_{i}.json")) for i in range(1, rep + 1)]
best = lambda xs: min(xs)
dp = best(p["cold_total"] for p in pot)
dm = best(next(r["total_s"] for r in s if r["method"] == "Minres") for s in sto)
du = best(next(r["total_s"] for r in s if r["method"] == "Uzawa") for s in sto)
np_ = best(n["potential"]["total_s"] for n in ngs)
ns = best(n["stokes"]["total_s"] for n in ngs)
cells = "x".join(str(c) for c in ngs[0]["cells"])
print(f"peer comparison, {cells} cells, {ngs[0]['threads']} threads, fastest of {rep}, "
      f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, {datetime.date.today()}")
print("| sub-problem | dofs | depsim [s] (iterations) | NGSolve [s] (iterations) | depsim / NGSolve |")
print("|---|---|---|---|---|")
print(f"| (A) potential, cold, set-up included | {pot[0]['dofs']} | {dp:.3f} ({pot[0]['cold_iterations']}) | "
      f"{np_:.3f} ({ngs[0]['potential']['iterations']}) | {dp / np_:.2f} |")
s0 = {r["method"]: r for r in sto[0]}
print(f"| (B) generalised Stokes, MINRES, cold, set-up included | {s0['Minres']['dofs']} | {dm:.3f} "
      f"({s0['Minres']['outer_iterations']}) | {ns:.3f} ({ngs[0]['stokes']['iterations']}) | {dm / ns:.2f} |")
print(f"| (B) generalised Stokes, depsim's Uzawa | {s0['Uzawa']['dofs']} | {du:.3f} "
      f"({s0['Uzawa']['outer_iterations']} / {s0['Uzawa']['inner_iterations']}) | {ns:.3f} | {du / ns:.2f} |")
print(f"check: phi at (0.2, 0.25, 0.7) mm, NGSolve {ngs[0]['potential']['phi_at_0.2_0.25_0.7_mm']:.3f} V "
      f"(depsim: `depsim field` with --probe 2e-4,2.5e-4,7e-4)")
EOF
rm -rf "$OUT"
