#!/usr/bin/env bash
# Issue 37, the 6K half of Table 1's baselines at one equal budget: CConv's network
# from scratch in its own convolutions and in each baseline's (docs/baselines.md),
# 300 x 16 iterations each, lr 1e-3 (halved at 50-90 % of the run), seed 37, on the
# first 12 training scenes of data/long6k (seeds 2000-2011; the same files as
# issue 34's long training, docs/training/long34/data.sha256).
# Each run resumes bit for bit from its checkpoint, committed at the end of a
# session (Adam's moments kept in bf16 every 25 iterations: 5.6 MB); a finished
# run is skipped. Usage: scripts/issue37_train.sh [ARCH...]
set -euo pipefail
BIN=${MICELLE_BIN:-target/release/micelle}
DIR=docs/training/baselines
DATA=${MICELLE_BASELINES_DATA:-data/long12}
if [ ! -f "$DATA/train/sim_2011.info.json" ]; then
  "$BIN" generate --out "$DATA" --scenes 12 --valid 0 --seed 2000
fi
( cd "$DATA/train" && sha256sum sim_20*.msgpack.zst ) | diff -q - docs/training/long34/data.sha256 \
  || echo "warning: $DATA differs from the files the runs started on (docs/training/long34/data.sha256)" >&2
archs=("$@")
[ ${#archs[@]} -eq 0 ] && archs=(cconv splinecnn kpconv convsp splinecnn3 pcnn dpi)
for arch in "${archs[@]}"; do
  out=$DIR/$arch-300.safetensors
  [ -f "$out" ] && continue
  resume=()
  [ -f "$DIR/$arch-300.ckpt.safetensors" ] && resume=(--resume)
  "$BIN" train --arch "$arch" --data "$DATA" --iterations 300 --batch 16 --lr 1e-3 --seed 37 \
    --bf16-moments-every 25 --checkpoint-every 25 --out "$out" --json "${resume[@]}"
done
