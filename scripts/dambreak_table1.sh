#!/usr/bin/env bash
# Table 1's DPI DamBreak half (issue 36), in one pass with one binary: evaluates
# the DamBreak models on the valid split of a `generate --dataset dpi-dambreak`
# set (errors in FleX's units, x 1.1, as DLF's evaluation.scale), times them in
# one `bench --scene dambreak` run beside PBF, rolls out one valid scene with every
# solver and renders the PNG strip; `scripts/dambreak_table1.py OUT` prints the
# tables and composes the strip.
# Usage: scripts/dambreak_table1.sh BIN DATA OUT [SEED]
#   DATA: `micelle generate --dataset dpi-dambreak --out data/dambreak30 --scenes 24
#   --valid 6 --seed 0`; SEED: the scene of the strip (default 24, the first valid
#   one). Models: models/cconv-dambreak.safetensors, models/micelle-dambreak.safetensors.
# A step whose output exists is skipped, so an interrupted run resumes.
set -euo pipefail
bin=$1 data=$2 out=$3 seed=${4:-24}
mkdir -p "$out"
run() { # OUTPUT COMMAND...: run COMMAND > OUTPUT unless OUTPUT exists
  local o=$1; shift
  [[ -s $o ]] || { echo "$(date +%T) $o" >&2; "$@" > "$o.tmp" && mv "$o.tmp" "$o"; }
}
cconv=models/cconv-dambreak.safetensors micelle=models/micelle-dambreak.safetensors
run "$out/eval_cconv.json" "$bin" eval --model "$cconv" --data "$data" --json
run "$out/eval_micelle.json" "$bin" eval --model "$micelle" --data "$data" --json
run "$out/eval_micelle_rk2.json" "$bin" eval --model "$micelle" --data "$data" --rk2 --json
run "$out/eval_micelle_rk2_relax2.json" "$bin" eval --model "$micelle" --data "$data" --rk2 --relax 2 --json
run "$out/bench.json" "$bin" bench --scene "dambreak:$seed" --sizes "" --dfsph-sizes "" \
  --pbf-sizes 3456 --surface-sizes "" --precisions f32 --train-batch 0 --json
# 5 s of the strip's scene with every solver (PBF: the scene's ground truth).
for s in pbf cconv micelle micelle+rk2; do
  flags=(--solver "${s%+rk2}")
  [[ $s == *+rk2 ]] && flags+=(--rk2)
  dir=$out/roll_${s/+/_}
  [[ -s $dir/done ]] || {
    "$bin" simulate "${flags[@]}" --scene "dambreak:$seed" --frames 300 --out "$dir" --overwrite --json > "$out/simulate_${s/+/_}.json"
    "$bin" render "$dir" --out "$out/png_${s/+/_}" --every 15 --fps 60 --max-speed 2.8 --overwrite > /dev/null
    touch "$dir/done"
  }
done
