#!/usr/bin/env bash
# Issue 17's consistent pass: every model-dependent figure of the README, measured
# with one binary on one machine. It retrains cconv-6k on the full-length data
# (the published weights + 200 x 16), trains the equal-budget pair and the
# ablations from scratch (200 x 16 each, one recipe), and measures every model on
# the valid split of the full-length data (4 x 16 s), the 4 s SPlisHSPlasH scenes
# and the 10 s one, plus the demo scene (10 s and 20 s, not projected unless
# named) and one bench run.
# Usage: scripts/retrain_tables.sh BIN DATA REF_DIR OUT
#   DATA: the full-length ground truth (data/long6k: `micelle generate --out
#   data/long6k --scenes 24 --valid 4 --seed 2000`); REF_DIR: the folder holding
#   dfsph/ and dfsph_long/; OUT: results (*.json, *.txt) and OUT/models/.
# The Micelle net measured is models/micelle-6k.safetensors (its recipe: models/README.md).
# A step whose output exists is skipped, so an interrupted run resumes.
set -euo pipefail
bin=$1 data=$2 ref=$3 out=$4
mkdir -p "$out/models"
run() { # OUTPUT COMMAND...: run COMMAND > OUTPUT unless OUTPUT exists
  local o=$1; shift
  [[ -s $o ]] || { echo "$(date +%T) $o" >&2; "$@" > "$o.tmp" && mv "$o.tmp" "$o"; }
}
train() { # NAME FLAGS...: train OUT/models/NAME.safetensors unless it exists
  local name=$1; shift
  local m=$out/models/$name.safetensors
  [[ -s $m ]] || run "$out/models/$name.train.json" "$bin" train --data "$data" --out "$m" --json "$@"
}
evals() { # NAME MODEL SETS FLAGS...: eval MODEL on each set (valid reference long)
  local name=$1 model=$2 sets=$3; shift 3
  for s in $sets; do
    local d
    case $s in
      valid) d=$data ;;
      reference) d=$ref/dfsph ;;
      long) d=$ref/dfsph_long ;;
    esac
    run "$out/eval_${name}_$s.json" "$bin" eval --model "$model" --data "$d" --frame-skip 5 --json "$@"
  done
}
all="valid reference long"

run "$out/bench.txt" "$bin" bench --sizes 6000 --cconv-sizes 6000 --dfsph-sizes "" --train-batch 0

mic=models/micelle-6k.safetensors
evals micelle-6k-rk2 "$mic" valid --rk2 --scales
evals micelle-6k-rk2 "$mic" "reference long" --rk2
evals micelle-6k-rk2-paper "$mic" "$all" --rk2 --rk2-paper
evals micelle-6k "$mic" "$all"
evals micelle-6k-rk2-accel "$mic" "$all" --rk2 --rk2-accel
evals cconv-dlf models/cconv-dlf.safetensors "$all"

train cconv-6k --arch cconv --iterations 200 --batch 16 --lr 1e-4 --seed 21 \
  --input-noise 0.001 --init models/cconv-dlf.safetensors
evals cconv-6k "$out/models/cconv-6k.safetensors" "$all"

# The demo scene: OUT/PREFIX_NAME.json is `micelle demo --frames FRAMES ...`'s
# summary (a rollout that explodes ends the demo with an error; its frames and
# summary stay, the error line in .err). Not projected unless named. 500
# frames: issue 17's t = 8-10 s figures (the last second); 1000: the long rollouts.
demo() { # PREFIX FRAMES NAME FLAGS...
  local prefix=$1 frames=$2 name=$3; shift 3
  local o=$out/${prefix}_$name
  [[ -s $o.json ]] || {
    echo "$(date +%T) $prefix $name" >&2
    "$bin" demo --frames "$frames" --compare-frames 0 --mesh-every 0 --overwrite --out "$o" --json "$@" \
      > "$o.json.tmp" 2> "$o.err" || true
    mv "$o.json.tmp" "$o.json"
  }
}
demo demo10 500 micelle-6k
demo demo10 500 micelle-6k-rk2 --rk2
demo demo10 500 micelle-6k-rk2-paper --rk2 --rk2-paper
demo demo10 500 micelle-6k-rk2-accel --rk2 --rk2-accel
demo demo10 500 micelle-6k-rk2_projected --rk2 --project
demo demo10 500 cconv-dlf --solver cconv --model models/cconv-dlf.safetensors
demo demo10 500 cconv-6k --solver cconv --model "$out/models/cconv-6k.safetensors"

# Equal budget from scratch and the ablations: one recipe, the shipped Micelle
# net's architecture (layer-0 fluid conv per particle).
recipe=(--iterations 200 --batch 16 --lr 1e-3 --seed 6 --input-noise 0.001)
train cconv-scratch --arch cconv "${recipe[@]}"
train micelle-scratch --arch micelle --fluid-conv0 particle "${recipe[@]}"
evals cconv-scratch "$out/models/cconv-scratch.safetensors" "valid reference"
evals micelle-scratch "$out/models/micelle-scratch.safetensors" "valid reference"
evals micelle-scratch-rk2 "$out/models/micelle-scratch.safetensors" "valid reference" --rk2

demo demo 1000 micelle-6k
demo demo 1000 micelle-6k-rk2 --rk2
demo demo 1000 cconv-dlf --solver cconv --model models/cconv-dlf.safetensors
demo demo 1000 cconv-6k --solver cconv --model "$out/models/cconv-6k.safetensors"
demo demo 500 dfsph --solver dfsph

# The ablations (Table 2: octree by density only; Table 3: Euler 2Δt).
train micelle-density --arch micelle --fluid-conv0 particle --split density-only "${recipe[@]}"
train micelle-stride2 --arch micelle --fluid-conv0 particle --stride 2 "${recipe[@]}"
evals micelle-density "$out/models/micelle-density.safetensors" valid
evals micelle-stride2 "$out/models/micelle-stride2.safetensors" valid
scripts/tables_md.py "$out" > "$out/tables.md"
echo "$(date +%T) done" >&2
