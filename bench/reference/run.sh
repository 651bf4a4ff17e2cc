#!/bin/sh
# Body-fitted NGSolve reference for the electric (DEP) force on dielectric spheres in the DEP cage
# (see README.md beside this script): curved tetrahedral meshes that follow the spheres, hp
# refinement at the electrode edges, Maxwell stress in the weighted-volume form. Writes
# bench/reference/forces.json (merged case by case, so a partial run keeps what it finished).
#
# It is never needed to build or test depsim: it only produces the reference numbers that
# forces.json records. NGSolve comes from PyPI into bench/peers/.venv (shared with bench/peers/run.sh;
# created here when missing). One thread, niced.
#
# Usage: bench/reference/run.sh [--cases 4,1,2] [--only-a | --variants-only] [--skip-d0] [--out FILE]
#   (default: every case, variants A-D and D0; 2-5 minutes a case on one core, 15-20 for the
#   tight cases 6, 7, 14: 1.5-2 h in all)
set -eu
cd "$(dirname "$0")/../.."
VENV=bench/peers/.venv
if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
if ! "$VENV/bin/python" -c "import ngsolve" 2>/dev/null; then
    "$VENV/bin/pip" install --quiet ngsolve
fi
export OMP_NUM_THREADS=1
exec nice -n 19 "$VENV/bin/python" bench/reference/ngsolve_forces.py "$@"
