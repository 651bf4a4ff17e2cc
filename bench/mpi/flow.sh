#!/usr/bin/env bash
# The step measurements of docs/SCALING.md: `depsim run` of the particle-free through-flow
# channel (channel_flow.toml without its particles) on 64x16x16 cells (140,481 P2 nodes), 5
# steps, on 1 and 2 MPI ranks (RAYON_NUM_THREADS=1 each) against the serial binary on 1 and 2
# threads, in alternated rounds; then 4 ranks once (memory and bytes). Time per step and per
# phase from each summary.json, peak resident memory per rank (serial: /usr/bin/time), bytes
# sent per rank per step. Needs the MPI build (cargo build --release -p depsim-cli --features mpi).
# Usage: bench/mpi/flow.sh [ROUNDS] [CELLS] [DT] [END] [MODE]   (defaults 3, 64,16,16, 1e-3,
# 0.005 s, empty); results in bench/mpi/flow_out/. MODE pd: the channel with its two particles
# and solver.force = "pd" (the particles replicated on the ranks); MODE mst: the same with the
# channel's Maxwell-stress force (the potential with the particles on rank 0); one rank is then
# the serial run (mpirun -n 1 runs the serial code with particles), so the ranks are 2 (and 4
# once).
set -euo pipefail
cd "$(dirname "$0")/../.."
ROUNDS=${1:-3}
CELLS=${2:-64,16,16}
DT=${3:-1.0e-3}
END=${4:-0.005}
MODE=${5:-empty}
export OMPI_MCA_btl_vader_single_copy_mechanism=none
BIN=target/release/depsim
MPIRUN=(mpirun --allow-run-as-root --oversubscribe --bind-to none)
OUT=bench/mpi/flow_out
rm -rf "$OUT" && mkdir -p "$OUT"
SC="$OUT/channel_${MODE}_${CELLS//,/x}.toml"
python3 - scenarios/channel_flow.toml "$SC" "${CELLS//,/, }" "$DT" "$END" "$MODE" <<'PY'
import sys
s = open(sys.argv[1]).read()
if sys.argv[6] == "pd":
    s = s.replace('force = "mst"', 'force = "pd"')
elif sys.argv[6] != "mst":
    s = s[:s.index("[[particles]]")] + s[s.index("[time]"):]
s = s.replace("cells = [32, 8, 8]", f"cells = [{sys.argv[3]}]")
s = s.replace("dt = 1.0e-3 ", f"dt = {sys.argv[4]} ").replace("end = 0.1 ", f"end = {sys.argv[5]} ")
open(sys.argv[2], "w").write(s.replace("every = 20", "every = 1000"))
PY
grep -q "cells = \[${CELLS//,/, }\]" "$SC"
report() {
    python3 - "$1" "$2" <<'PY'
import json, sys
j = json.load(open(sys.argv[1] + "/summary.json"))
s = j["seconds"]
if "ranks" in j:
    r = j["ranks"]
    ph = {k: max(x["seconds_by_phase"][k] for x in r) / j["steps"] for k in ("stokes", "advection", "output")}
    kern = [{k: round(v / j["steps"], 4) for k, v in x["stokes_seconds_by_kernel"].items()} for x in r]
    print(f"{sys.argv[2]}: {s['per_step']:.3f} s a step (set-up {s['setup']:.2f} s), per step: "
          f"stokes {ph['stokes']:.3f} advection {ph['advection']:.4f} output {ph['output']:.3f}; "
          f"GMRES {j['iterations']['stokes_gmres']} iterations; peak RSS MB {[round(x['peak_rss_bytes'] / 1e6) for x in r]}; "
          f"bytes a step halo {[round(x['halo_bytes_per_step']) for x in r]} reduce {[round(x['reduce_bytes_per_step']) for x in r]}; "
          f"owned / local nodes {[(x['owned_nodes'], x['local_nodes']) for x in r]}; Stokes kernels a step {kern}")
    if j.get("particle_steps"):
        ps = j["particle_steps"]
        print(f"  particles (rank 0): DLM {ps['seconds']['dlm'] / j['steps']:.4f} s a step, forces "
              f"{ps['seconds']['forces'] / j['steps']:.5f} s a step (of which the potential "
              f"{ps['seconds']['potential'] / j['steps']:.5f}), replica spread {ps['replica_spread']}")
else:
    p = s["phases"]
    n = j["steps"]
    rss = open(sys.argv[1] + ".rss").read().strip()
    print(f"{sys.argv[2]}: {s['per_step']:.3f} s a step (set-up {s['setup']:.2f} s), per step: "
          f"stokes {p['stokes'] / n:.3f} advection {p['advection'] / n:.4f} output {p['output'] / n:.3f}; "
          f"GMRES {j['iterations']['stokes_outer']} iterations; peak RSS {int(rss) / 1e3:.0f} MB")
PY
}
for round in $(seq 1 "$ROUNDS"); do
    for threads in 1 2; do
        D="$OUT/serial_t${threads}_r$round"
        /usr/bin/time -f "%M" -o "$D.rss" env RAYON_NUM_THREADS=$threads \
            $BIN run "$SC" --out "$D" --quiet > "$D.log" 2>&1
        report "$D" "round $round serial $threads threads"
    done
    RANKS="1 2"
    [ "$MODE" != empty ] && RANKS=2
    for ranks in $RANKS; do
        D="$OUT/mpi_n${ranks}_r$round"
        RAYON_NUM_THREADS=1 "${MPIRUN[@]}" -n $ranks $BIN run "$SC" --out "$D" --quiet > "$D.log" 2>&1
        report "$D" "round $round $ranks ranks"
    done
done
D="$OUT/mpi_n4"
RAYON_NUM_THREADS=1 "${MPIRUN[@]}" -n 4 $BIN run "$SC" --out "$D" --quiet > "$D.log" 2>&1
report "$D" "4 ranks"
