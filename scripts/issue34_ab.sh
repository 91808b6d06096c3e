#!/usr/bin/env bash
# Issue 34, one A/B round: three fine-tunes of the bundled paper-form candidate
# (docs/training/bundle/micelle-6k-bundle-p.safetensors) from the same seed on
# the same data, that differ in one setting each, then each evaluated two frames
# per network call on the SPlisHSPlasH reference scenes with the scale report:
#   control   the candidate's own settings
#   r0075     layer 0's particle-level fluid conv at radius 0.075 m (CConv's: 0.1125)
#   margin05  the inference gridding's mean-scale rule with margin 0.5, in training too
# Usage: scripts/issue34_ab.sh DATA OUT_DIR [ITERATIONS [TAG...]]  (TAGs: which of the
# three to run; all when none is given)
# Resumes: a finished model is not trained again, an unfinished one resumes
# from its checkpoint.
set -euo pipefail
DATA=$1; OUT=$2; ITERS=${3:-400}; shift $(( $# < 3 ? $# : 3 ))
TAGS=("$@"); [ ${#TAGS[@]} -gt 0 ] || TAGS=(control r0075 margin05)
BIN=${MICELLE_BIN:-target/release/micelle}
INIT=docs/training/bundle/micelle-6k-bundle-p.safetensors
REF=${MICELLE_REFERENCE:-../shared/reference}
mkdir -p "$OUT"
run() {
  local tag=$1; shift
  [[ " ${TAGS[*]} " == *" $tag "* ]] || return 0
  local m="$OUT/$tag.safetensors"
  if [ ! -f "$m" ]; then
    local resume=()
    [ -f "$OUT/$tag.ckpt.safetensors" ] && resume=(--resume)
    "$BIN" train --arch micelle --data "$DATA" --init "$INIT" --iterations "$ITERS" \
      --batch 16 --lr 1e-4 --seed 40 --input-noise 0.001 --out "$m" --json "${resume[@]}" "$@" \
      > "$OUT/$tag.train.out.json"
  fi
  for d in dfsph dfsph_long; do
    [ -f "$OUT/eval_${tag}_rk2_$d.json" ] || "$BIN" eval --model "$m" --rk2 --scales \
      --data "$REF/$d" --json > "$OUT/eval_${tag}_rk2_$d.json"
  done
}
run control
run r0075 --fluid-conv0-radius 0.075
run margin05 --mean-margin 0.5
