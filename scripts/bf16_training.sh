#!/usr/bin/env bash
# bf16 against f32 training (issue 18): each architecture trained ITERATIONS
# iterations from the same random initialisation and seed in both precisions,
# the loss curves side by side (PNG + the CSVs) and the n+1 error of each
# model on one validation scene.
#   scripts/bf16_training.sh BIN DATA OUT [ITERATIONS=300] [BATCH=4]
# DATA is a `micelle generate` folder (train/ and valid/); OUT gets
# <arch>-<precision>.{safetensors,loss.csv,loss.png,eval.json} and
# <arch>-bf16-vs-f32.loss.png. A finished model is kept (rerun to resume).
set -euo pipefail
BIN=$1; DATA=$2; O=$3; IT=${4:-300}; B=${5:-4}
mkdir -p "$O/valid1"
first=$(ls "$DATA/valid" | grep msgpack | head -1); scene=${first%_*}
ln -sf "$(cd "$DATA/valid" && pwd)"/"$scene"_* "$O/valid1/"
for arch in cconv micelle; do
  for p in f32 bf16; do
    m="$O/$arch-$p.safetensors"
    if [ ! -f "$m" ]; then
      resume=(); [ -f "$O/$arch-$p.ckpt.safetensors" ] && resume=(--resume)
      "$BIN" train --arch $arch --data "$DATA" --out "$m" --iterations "$IT" --batch "$B" \
        --seed 7 --precision $p "${resume[@]}" --json > "$O/$arch-$p.train.json"
    fi
    rk2=(); [ $arch = micelle ] && rk2=(--rk2)
    "$BIN" eval --model "$m" --data "$O/valid1" "${rk2[@]}" --json > "$O/$arch-$p.eval.json"
  done
  "$BIN" plot-loss "$O/$arch-f32.loss.csv" "$O/$arch-bf16.loss.csv" --labels f32,bf16 \
    --out "$O/$arch-bf16-vs-f32.loss.png"
done
