#!/usr/bin/env bash
# The quick checks of a candidate model (issue 17), in a few minutes
# on 2 cores: how fast its own rollouts compress on the training scenes'
# first 0.8 s (`micelle onpolicy`, the published CConv labelling each state),
# and eval (a Micelle net with NN-RK2) on the 10 s and 2 s SPlisHSPlasH scenes (n+1 split at
# the walls, whole sequence, particles out of the box).
# Usage: scripts/candidate_checks.sh BIN MODEL DATA REF_DIR OUT
#   DATA: ground truth (e.g. data/long6k); REF_DIR: the folder with dfsph/ and dfsph_long/
# A step whose output exists is skipped, so an interrupted run resumes.
set -euo pipefail
bin=$1 model=$2 data=$3 ref=$4 out=$5
name=$(basename "$model" .safetensors)
mkdir -p "$out"
rk2=()
[[ $name == micelle* ]] && rk2=(--rk2) # a Micelle net as it is used: NN-RK2
run() { # OUTPUT COMMAND...: run COMMAND > OUTPUT unless OUTPUT exists
  local o=$1; shift
  [[ -s $o ]] || { "$@" > "$o.tmp" && mv "$o.tmp" "$o"; }
}
run "$out/compression_$name.json" "$bin" onpolicy --student "$model" "${rk2[@]}" --data "$data" \
  --out "$out/onpolicy_$name" --frames 40 --every 4 --label-frames 2 --json
run "$out/eval_splishsplash_long_$name.json" "$bin" eval --model "$model" "${rk2[@]}" --data "$ref/dfsph_long" --frame-skip 5 --json
run "$out/eval_reference_2s_$name.json" "$bin" eval --model "$model" "${rk2[@]}" --data "$ref/dfsph" --frame-skip 5 --json
python3 - "$out" "$name" <<'PY'
import json, sys
out, name = sys.argv[1], sys.argv[2]
c = json.load(open(f"{out}/compression_{name}.json"))
print(f"{name}: rollouts stopped (>5 % out) at", c["stopped"], f"; teacher blew up from {c['teacher_failed']} states")
print("  frame:", " ".join(f"{r['frame']:>6}" for r in c["compression_by_frame"]))
print("  p99 %:", " ".join(f"{r['median_p99_pct']:>6.1f}" for r in c["compression_by_frame"]))
for tag in ("splishsplash_long", "reference_2s"):
    e = json.load(open(f"{out}/eval_{tag}_{name}.json"))
    print(f"  {tag}: n+1 {e['err_n1_mm']:.2f} mm (walls {e['err_n1_near_walls_mm']:.2f}, inner {e['err_n1_interior_mm']:.2f}),"
          f" n+2 {e['err_n2_mm']:.2f}, whole {e['whole_seq_mm']:.1f} mm, out {100 * e['left_box_frac']:.1f} %, exploded {e['exploded']}")
PY
