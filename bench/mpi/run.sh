#!/usr/bin/env bash
# The measurements of docs/SCALING.md: `depsim field` of the particle-free DEP cage on
# 64x32x64 cells (1,081,665 P2 nodes) on 1, 2, 4 and 8 MPI ranks (peak resident memory per rank,
# bytes sent, iterations, solve seconds) and the serial binary on 1 and 2 threads, in
# alternated rounds. Needs the MPI build (cargo build --release -p depsim-cli --features mpi).
# Usage: bench/mpi/run.sh [ROUNDS] [CELLS]   (defaults 3, 64,32,64); results in bench/mpi/out/.
set -euo pipefail
cd "$(dirname "$0")/../.."
ROUNDS=${1:-3}
CELLS=${2:-64,32,64}
export OMPI_MCA_btl_vader_single_copy_mechanism=none
BIN=target/release/depsim
MPIRUN=(mpirun --allow-run-as-root --oversubscribe --bind-to none)
OUT=bench/mpi/out
rm -rf "$OUT" && mkdir -p "$OUT"
SC="$OUT/cage_empty_${CELLS//,/x}.toml"
sed "s/^cells = \[32, 16, 32\]/cells = [${CELLS//,/, }]/" scenarios/cage_empty.toml > "$SC"
grep -q "cells = \[${CELLS//,/, }\]" "$SC"
PROBE=2.5e-4,2.5e-4,3e-4
for round in $(seq 1 "$ROUNDS"); do
    for threads in 1 2; do
        /usr/bin/time -f "%M" -o "$OUT/serial_t${threads}_r$round.rss" env RAYON_NUM_THREADS=$threads \
            $BIN field "$SC" --out "$OUT/serial_t${threads}_r$round" --probe $PROBE > "$OUT/serial_t${threads}_r$round.log"
        echo "round $round serial $threads threads: $(grep -o 'solve [0-9.]* s' "$OUT/serial_t${threads}_r$round.log" | head -1), peak $(cat "$OUT/serial_t${threads}_r$round.rss") kB"
    done
    for ranks in 1 2 4 8; do
        RAYON_NUM_THREADS=1 "${MPIRUN[@]}" -n $ranks $BIN field "$SC" --out "$OUT/mpi_n${ranks}_r$round" \
            --probe $PROBE > "$OUT/mpi_n${ranks}_r$round.log"
        python3 - "$OUT/mpi_n${ranks}_r$round/field.json" $round <<'PY'
import json, sys
j = json.load(open(sys.argv[1]))
r = j["ranks"]
print(f"round {sys.argv[2]} {j['mpi_ranks']} ranks: {j['solver']['iterations']} iterations, "
      f"solve {max(x['solve_seconds'] for x in r):.3f} s, set-up {max(x['setup_seconds'] for x in r):.3f} s, "
      f"peak RSS MB {[round(x['peak_rss_bytes'] / 1e6, 1) for x in r]}, "
      f"halo bytes {[x['halo_bytes_sent'] for x in r]}, reduce bytes {[x['reduce_bytes_sent'] for x in r]}, "
      f"owned nodes {[x['owned_nodes'] for x in r]}, local nodes {[x['local_nodes'] for x in r]}, "
      f"exchanges {j['solver']['halo_exchanges']}, allreduces {j['solver']['allreduces']}, "
      f"setup bytes {[x['setup_bytes_sent'] for x in r]}, "
      f"kernel seconds {[{k: round(v, 3) for k, v in x['solve_seconds_by_kernel'].items()} for x in r]}")
PY
    done
done
