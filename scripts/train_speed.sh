#!/usr/bin/env bash
# Seconds per training iteration of two builds, alternating on the same data
# (issue 18): `scripts/train_speed.sh OLD_BIN NEW_BIN DATA [ROUNDS] [BATCH]`.
# Each round trains each architecture a few iterations with each binary (same
# seed, same samples, the builds' order rotating) and prints
# `round arch build precision s/iteration`; the
# new binary also trains with `--precision bf16`. Iterations: 4 (micelle),
# 2 (cconv); the data loading is not counted (the recipe's seconds_per_iteration).
set -euo pipefail
OLD=$1; NEW=$2; DATA=$3; ROUNDS=${4:-2}; BATCH=${5:-8}
T=$(mktemp -d); trap 'rm -rf "$T"' EXIT
spi() { sed -n 's/.*"seconds_per_iteration":\([0-9.e-]*\).*/\1/p'; }
run() { # bin label precision arch iterations
  rm -f "$T"/m.*
  local extra=(); [ "$3" = bf16 ] && extra=(--precision bf16)
  local s; s=$("$1" train --arch "$4" --data "$DATA" --out "$T/m.safetensors" \
    --iterations "$5" --batch "$BATCH" --seed 1 "${extra[@]}" --json | spi)
  echo "$r $4 $2 $3 $s"
}
echo "# round arch build precision seconds_per_iteration (batch $BATCH, $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs))"
# The order of the builds rotates round by round: the first run after a pause
# was often the slowest, which a fixed order charges to one build.
builds=("$OLD old f32" "$NEW new f32")
if [ "${NEW_BF16:-1}" = 1 ]; then builds+=("$NEW new bf16"); fi
for r in $(seq 1 "$ROUNDS"); do
  for arch in micelle cconv; do
    its=4; [ $arch = cconv ] && its=2
    for k in $(seq 0 $((${#builds[@]} - 1))); do
      read -r bin label prec <<< "${builds[$(( (k + r) % ${#builds[@]} ))]}"
      run "$bin" "$label" "$prec" $arch $its
    done
  done
done
