#!/usr/bin/env bash
# Plausibility of the published CConv and the shipped models (issue 16): eval on
# the 10 s SPlisHSPlasH scene (shared/reference/dfsph_long) and on our DFSPH's
# 10 s rollout from its frame 0, and 10 s demo rollouts with and without
# projection. Usage: scripts/plausibility_table.sh BIN LONG_REF OURS_LONG OUT
# (LONG_REF: the dfsph_long folder; OURS_LONG: the folder of
# `micelle simulate --solver dfsph --init LONG_REF/sim_0003_00.msgpack.zst --frames 500`).
set -euo pipefail
bin=$1 ref=$2 ours=$3 out=$4
mkdir -p "$out"
models=(cconv-dlf cconv-6k micelle-6k)
for m in "${models[@]}"; do
  extra=()
  [[ $m == micelle-* ]] && extra=(--rk2)
  "$bin" eval --model "models/$m.safetensors" --data "$ref" --frame-skip 5 "${extra[@]}" --json > "$out/eval_splishsplash_long_$m.json"
  "$bin" eval --model "models/$m.safetensors" --data "$ours" --frame-skip 5 "${extra[@]}" --json > "$out/eval_ours_long_$m.json"
done
"$bin" demo --solver dfsph --frames 500 --compare-frames 0 --out "$out/demo_dfsph" --json > "$out/demo_dfsph.json"
for m in "${models[@]}"; do
  solver=cconv
  [[ $m == micelle-* ]] && solver=micelle
  for proj in project no-project; do
    flag=()
    [[ $proj == no-project ]] && flag=(--no-project)
    # A rollout that explodes ends the demo with an error; its summary is kept.
    "$bin" demo --solver $solver --model "models/$m.safetensors" --precision f32 --frames 500 \
      --compare-frames 0 --out "$out/demo_${m}_$proj" "${flag[@]}" --json \
      > "$out/demo_${m}_$proj.json" 2> "$out/demo_${m}_$proj.err" || true
  done
done
