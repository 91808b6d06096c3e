#!/usr/bin/env bash
# Issue 34, the long training, stage L1: the bundled paper-form candidate
# (docs/training/bundle/micelle-6k-bundle-p.safetensors, 3,300 x 16 iterations in
# all so far) trained 6,700 x 16 more, so that the model has 10,000 x 16 in all, on
# the first 12 training scenes of data/long6k (seeds 2000-2011), with the inference
# gridding's mean-scale margin 0.25 in its second unrolled step (docs/results/scales).
# It resumes (bit for bit, on the same data) from its checkpoint, which is committed
# at the end of each session: the trainer keeps Adam's moments in bf16 every 25
# iterations, so the checkpoint taken then is exact at 5.6 MB (docs/training/long34).
# Usage: scripts/issue34_long.sh [STOP_AFTER]
set -euo pipefail
BIN=${MICELLE_BIN:-target/release/micelle}
DIR=docs/training/long34
OUT=$DIR/micelle-6k-long34.safetensors
DATA=${MICELLE_LONG34_DATA:-data/long12}
# The 12 scenes: the same seeds and settings as the first 12 of
# `micelle generate --out data/long6k --scenes 24 --valid 4 --seed 2000`.
if [ ! -f "$DATA/train/sim_2011.info.json" ]; then
  "$BIN" generate --out "$DATA" --scenes 12 --valid 0 --seed 2000
fi
( cd "$DATA/train" && sha256sum sim_20*.msgpack.zst ) | diff -q - "$DIR/data.sha256" \
  || echo "warning: $DATA differs from the files the run started on ($DIR/data.sha256)" >&2
resume=()
[ -f "$DIR/micelle-6k-long34.ckpt.safetensors" ] && resume=(--resume)
stop=()
[ $# -gt 0 ] && stop=(--stop-after "$1")
"$BIN" train --arch micelle --data "$DATA" --init docs/training/bundle/micelle-6k-bundle-p.safetensors \
  --iterations 6700 --batch 16 --lr 1e-4 --seed 41 --input-noise 0.001 --mean-margin 0.25 \
  --bf16-moments-every 25 --checkpoint-every 25 --out "$OUT" --json "${resume[@]}" "${stop[@]}"
