#!/usr/bin/env bash
# bivo bench on a GPU box (issue 4, item 2): float32 rows at 10^3 … 10^6 trials, a
# float64 row, the oracle on the same trials and the planning table; no end-to-end part
# (the end-to-end target is stated for 2 CPU cores).
#
#   bash sweeps/gpu_bench.sh [more bivo bench options, given to both runs]
#
# Run it from the repository root. The package need not be installed: `python -m
# bivo_jax.cli bench` works from the root, or with bivo_jax, planners and their
# dependencies (jax with CUDA, ompl, pandas, pyarrow, tqdm) importable from PYTHONPATH,
# e.g. wheels unpacked into a --target folder. `bivo` need not be on PATH.
#
# Environment:
#   PYTHON        interpreter (default python3)
#   OUT_DIR       where reports go (default $OUT if set, else runs/bench)
#   SIZES32       float32 batch sizes (default 1000,10000,100000,1000000)
#   SIZES64       float64 batch sizes (default 10000,100000,1000000)
#   FULL_RUN_MAX  run batches up to this size to their end for a measured trials/s
#                 (default 1000000: the "10^6 trials in <= 60 s" target)
#   ALLOW_CPU=1   run even where JAX sees no accelerator (to try the script out)
#
# Writes into OUT_DIR: gpu_float32.json, gpu_float64.json, their logs, and benchmarks.md,
# a copy of docs/benchmarks.md with this machine's GPU section filled in. Bring the
# numbers home with either
#   cp OUT_DIR/benchmarks.md docs/benchmarks.md
# or, keeping whatever changed in docs/benchmarks.md meanwhile,
#   python -m bivo_jax.cli bench --from-json OUT_DIR/gpu_float32.json --markdown
#   python -m bivo_jax.cli bench --from-json OUT_DIR/gpu_float64.json --markdown
set -euo pipefail

PYTHON=${PYTHON:-python3}
OUT_DIR=${OUT_DIR:-${OUT:-runs/bench}}
SIZES32=${SIZES32:-1000,10000,100000,1000000}
SIZES64=${SIZES64:-10000,100000,1000000}
FULL_RUN_MAX=${FULL_RUN_MAX:-1000000}
export PYTHONUNBUFFERED=1

mkdir -p "$OUT_DIR"
DOC="$OUT_DIR/benchmarks.md"
if [ ! -f "$DOC" ] && [ -f docs/benchmarks.md ]; then cp docs/benchmarks.md "$DOC"; fi

"$PYTHON" -c 'import jax; print("jax", jax.__version__, jax.devices())'
if [ "${ALLOW_CPU:-0}" != 1 ] && [ "$("$PYTHON" -c 'import jax; print(jax.default_backend())')" = cpu ]; then
    echo "gpu_bench.sh: JAX sees no accelerator; install JAX's CUDA build (or use bivo bench on the CPU)" >&2
    exit 1
fi

"$PYTHON" -m bivo_jax.cli bench --sizes "$SIZES32" --precision float32 --skip-e2e \
    --full-run-max "$FULL_RUN_MAX" --out "$OUT_DIR/gpu_float32.json" --markdown "$DOC" "$@" \
    2>&1 | tee "$OUT_DIR/gpu_float32.log"

# The float64 row: same trials, same oracle; planning is host-only and already measured.
"$PYTHON" -m bivo_jax.cli bench --sizes "$SIZES64" --precision float64 --skip-e2e --skip-planning \
    --full-run-max "$FULL_RUN_MAX" --out "$OUT_DIR/gpu_float64.json" --markdown "$DOC" "$@" \
    2>&1 | tee "$OUT_DIR/gpu_float64.log"
