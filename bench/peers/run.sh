#!/bin/sh
# Peer comparison of issue 6: depsim against NGSolve and DOLFINx on the same two sub-problems, same mesh
# (NX x NY x NZ hexahedra of the 1 x 0.5 x 1 mm box, six tetrahedra each), same tolerance
# (1e-8), same threads, in one run, interleaved, fastest of REPEAT:
#   (A) the P2 potential of the DEP cage with one particle, cold, set-up included;
#   (B) one generalised Stokes solve (alpha h^2/nu = 10, Taylor-Hood P2-P1), cold, set-up
#       included.
# NGSolve comes from PyPI into bench/peers/.venv; DOLFINx 0.5.2 with PETSc 3.18 from Debian
# (python3-dolfinx: it has no PyPI distribution), installed here with apt-get when it is missing
# and this script runs as root, else left out of the table. Neither is ever needed to build or
# test depsim. DOLFINx runs as THREADS MPI processes (it parallelises by processes), NGSolve
# and depsim with THREADS threads.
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
DOLFINX=yes
if ! /usr/bin/python3 -c "import dolfinx" 2>/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
            python3-dolfinx python3-petsc4py >/dev/null || DOLFINX=no
    else
        DOLFINX=no
    fi
fi
if [ "$DOLFINX" = no ]; then
    echo "DOLFINx not available (needs Debian's python3-dolfinx): left out" >&2
fi
# Open MPI refuses root without these; one thread per MPI process.
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMP_NUM_THREADS=1
cargo build --release --quiet
OUT=$(mktemp -d)
export RAYON_NUM_THREADS="$THREADS"
i=1
while [ "$i" -le "$REPEAT" ]; do
    target/release/depsim bench --cells "${NX}x${NY}x${NZ}" --repeat 1 --json > "$OUT/depsim_potential_$i.json"
    target/release/depsim bench --stokes-cold --cells "${NX}x${NY}x${NZ}" --repeat 1 --json > "$OUT/depsim_stokes_$i.json"
    "$VENV/bin/python" bench/peers/ngsolve_peer.py "$NX" "$NY" "$NZ" "$THREADS" > "$OUT/ngsolve_$i.json"
    if [ "$DOLFINX" = yes ]; then
        mpirun -n "$THREADS" /usr/bin/python3 bench/peers/dolfinx_peer.py "$NX" "$NY" "$NZ" \
            2>/dev/null | grep '^{' > "$OUT/dolfinx_$i.json"
    fi
    i=$((i + 1))
done
"$VENV/bin/python" - "$OUT" "$REPEAT" "$DOLFINX" <<'EOF'
import json, sys, platform, datetime, os
out, rep, with_dx = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "yes"
runs = range(1, rep + 1)
pot = [json.load(open(f"{out}/depsim_potential_{i}.json"))[0] for i in runs]
sto = [json.load(open(f"{out}/depsim_stokes_{i}.json")) for i in runs]
ngs = [json.load(open(f"{out}/ngsolve_{i}.json")) for i in runs]
dxs = [json.load(open(f"{out}/dolfinx_{i}.json")) for i in runs] if with_dx else []
dp = min(p["cold_total"] for p in pot)
dm = min(next(r["total_s"] for r in s if r["method"] == "Minres") for s in sto)
du = min(next(r["total_s"] for r in s if r["method"] == "Uzawa") for s in sto)
# Each peer's fastest variant (NGSolve: one; DOLFINx: every preconditioner / velocity layout).
peers_a = {"NGSolve": [(n["potential"]["total_s"], n["potential"]["iterations"], "CG + h1amg")
                       for n in ngs]}
peers_b = {"NGSolve": [(n["stokes"]["total_s"], n["stokes"]["iterations"], "MINRES") for n in ngs]}
if dxs:
    peers_a["DOLFINx"] = [(v["total_s"], v["iterations"], f"CG + {k}")
                          for d in dxs for k, v in d["potential"].items()]
    peers_b["DOLFINx"] = [(v["total_s"], v["iterations"], f"MINRES, {k} velocity")
                          for d in dxs for k, v in d["stokes"].items()]
best_a = {k: min(v) for k, v in peers_a.items()}
best_b = {k: min(v) for k, v in peers_b.items()}
cells = "x".join(str(c) for c in ngs[0]["cells"])
print(f"peer comparison, {cells} cells, {ngs[0]['threads']} threads (DOLFINx: processes), "
      f"fastest of {rep}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
      f"{datetime.date.today()}")
print("| sub-problem | dofs | depsim [s] (iterations) | peer, fastest variant | peer [s] (iterations) | depsim / peer |")
print("|---|---|---|---|---|---|")
s0 = {r["method"]: r for r in sto[0]}
for name, (t, its, how) in best_a.items():
    print(f"| (A) potential, cold, set-up included | {pot[0]['dofs']} | {dp:.3f} ({pot[0]['cold_iterations']}) | "
          f"{name}, {how} | {t:.3f} ({its}) | {dp / t:.2f} |")
for name, (t, its, how) in best_b.items():
    print(f"| (B) generalised Stokes, depsim MINRES, cold, set-up included | {s0['Minres']['dofs']} | {dm:.3f} "
          f"({s0['Minres']['outer_iterations']}) | {name}, {how} | {t:.3f} ({its}) | {dm / t:.2f} |")
    print(f"| (B) generalised Stokes, depsim Uzawa | {s0['Uzawa']['dofs']} | {du:.3f} "
          f"({s0['Uzawa']['outer_iterations']} / {s0['Uzawa']['inner_iterations']}) | {name}, {how} | {t:.3f} | {du / t:.2f} |")
ta = min(best_a.values())
tb = min(best_b.values())
print(f"best peer: (A) {ta[0]:.3f} s, depsim / best = {dp / ta[0]:.2f}; (B) {tb[0]:.3f} s, "
      f"depsim MINRES / best = {dm / tb[0]:.2f} (target <= 0.5)")
print(f"check: phi at (0.2, 0.25, 0.7) mm, NGSolve {ngs[0]['potential']['phi_at_0.2_0.25_0.7_mm']:.4f} V"
      + (f", DOLFINx {min(dxs[0]['potential'].values(), key=lambda v: v['total_s'])['phi_at_0.2_0.25_0.7_mm']:.4f} V" if dxs else "")
      + " (depsim: `depsim field` with --probe 2e-4,2.5e-4,7e-4)")
EOF
rm -rf "$OUT"
