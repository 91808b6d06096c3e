#!/usr/bin/env bash
# Plausibility of the published CConv and the shipped models (issue 16):
# eval on the 10 s SPlisHSPlasH scene (LONG_REF = shared/reference/dfsph_long)
# and on our DFSPH's 10 s rollout from its frame 0 (OURS_LONG, made by
# `micelle simulate --solver dfsph --init LONG_REF/sim_0003_00.msgpack.zst
# --frames 500 --out OURS_LONG`), and 10 s demo rollouts with and without
# projection, each compared with DFSPH on the demo scene.
# Usage: scripts/plausibility_table.sh BIN LONG_REF OURS_LONG OUT
# A step whose output exists is skipped, so an interrupted run resumes.
# MODELS (names, default "cconv-dlf cconv-6k micelle-6k") and MODEL_DIR (default
# models) choose the models, e.g. a candidate beside the shipped ones' results.
set -euo pipefail
bin=$1 ref=$2 ours=$3 out=$4
mkdir -p "$out"
read -r -a models <<< "${MODELS:-cconv-dlf cconv-6k micelle-6k}"
dir=${MODEL_DIR:-models}
run() { # OUTPUT COMMAND...: run COMMAND > OUTPUT unless OUTPUT exists
  local o=$1; shift
  [[ -s $o ]] || { "$@" > "$o.tmp" && mv "$o.tmp" "$o"; }
}
for m in "${models[@]}"; do
  extra=()
  [[ $m == micelle-* ]] && extra=(--rk2)
  run "$out/eval_splishsplash_long_$m.json" "$bin" eval --model "$dir/$m.safetensors" --data "$ref" --frame-skip 5 "${extra[@]}" --json
  run "$out/eval_ours_long_$m.json" "$bin" eval --model "$dir/$m.safetensors" --data "$ours" --frame-skip 5 "${extra[@]}" --json
  if [[ $m == micelle-* ]]; then
    run "$out/eval_splishsplash_long_${m}_rk2-paper.json" "$bin" eval --model "$dir/$m.safetensors" --data "$ref" --frame-skip 5 --rk2 --rk2-paper --json
  fi
done
[[ -s $out/demo_dfsph/default_box.simulate.json ]] ||
  "$bin" demo --solver dfsph --frames 500 --compare-frames 0 --out "$out/demo_dfsph" --json > /dev/null
for m in "${models[@]}"; do
  solver=cconv
  [[ $m == micelle-* ]] && solver=micelle
  for proj in project no-project; do
    flag=()
    [[ $proj == no-project ]] && flag=(--no-project)
    d="$out/demo_${m}_$proj"
    # A rollout that explodes ends the demo with an error; its frames and summary are kept.
    [[ -s $d/default_box.simulate.json ]] ||
      "$bin" demo --solver $solver --model "$dir/$m.safetensors" --precision f32 --frames 500 \
        --compare-frames 0 --out "$d" "${flag[@]}" --json > /dev/null 2> "$d.err" || true
    run "$out/compare_demo_${m}_$proj.json" "$bin" compare "$out/demo_dfsph/default_box" "$d/default_box" \
      --plot "$out/compare_demo_${m}_$proj.png" --energy-from 400 --json
  done
done
