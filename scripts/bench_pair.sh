#!/usr/bin/env bash
# Speed before and after a change, in one run (issue 35: "micelle bench within noise
# in the same run before/after"): ROUNDS rounds, each one `micelle bench` of the
# solvers at 6K particles in f32 with BEFORE then AFTER, tables into OUT.
# Pause background jobs first (kill -STOP) so that both binaries see a quiet machine.
# Usage: scripts/bench_pair.sh BEFORE_BIN AFTER_BIN ROUNDS OUT
set -euo pipefail
BEFORE=$1; AFTER=$2; ROUNDS=$3; OUT=$4
: > "$OUT"
for r in $(seq 1 "$ROUNDS"); do
  for side in before after; do
    bin=$BEFORE; [ "$side" = after ] && bin=$AFTER
    echo "=== round $r: $side ($bin)" >> "$OUT"
    "$bin" bench --sizes 6000 --cconv-sizes 6000 --dfsph-sizes 6000 --surface-sizes "" \
      --precisions f32 --train-batch 16 --train-iterations 2 --seconds 2 >> "$OUT"
  done
done
