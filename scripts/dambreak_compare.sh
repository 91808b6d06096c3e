#!/usr/bin/env bash
# Issue 36: our PBF on the DPI DamBreak scene against our DFSPH and SPlisHSPlasH's
# PBF on the same block and box (docs/pbf.md, "Against DFSPH and SPlisHSPlasH").
# All three start from dambreak:SEED's block without its jitter, on the 2r lattice,
# r farther from the near walls and 2r above the floor (DFSPH turns the jitter's
# close pairs, and a lattice r from its walls, into a burst of pressure), under FleX's
# gravity 9.8 scaled to the records' units (8.909), 60 frames a second; DFSPH and
# SPlisHSPlasH get a closed box whose walls are r - collisionDistance outside
# FleX's planes (where our DFSPH's own DamBreak container is).
# Usage: scripts/dambreak_compare.sh OUT [SEED] [FRAMES]
#   needs /tmp/sphvenv as scripts/splishsplash_run.py says (pysplishsplash 2.19).
set -euo pipefail
O=$1; SEED=${2:-0}; F=${3:-360}
BIN=${MICELLE_BIN:-target/release/micelle}
PY=${SPH_PYTHON:-/tmp/sphvenv/bin/python}
mkdir -p "$O"
rm -rf "$O/scene" && "$BIN" scene --scene "dambreak:$SEED" --out "$O/scene" --format records > /dev/null
id=sim_$(printf %04d "$SEED")
"$PY" scripts/dambreak_compare.py prepare "$O/scene/${id}_00.msgpack.zst" "$O" "$O/scene/$id.info.json"
for s in pbf dfsph; do
  extra=()
  [ $s = dfsph ] && extra=(--container "$O/box.obj" --dt 0.00083333333)
  rm -rf "$O/$s"
  "$BIN" simulate --solver $s --init "$O/start_00.msgpack.zst" --frames "$F" --fps 60 \
    --gravity 0,-8.90909,0 "${extra[@]}" --out "$O/$s" --json > "$O/$s.json"
done
rm -rf "$O/splishsplash_pbf"
LD_PRELOAD=/lib/x86_64-linux-gnu/libGLdispatch.so.0 OMP_NUM_THREADS=2 "$PY" scripts/splishsplash_run.py \
  "$O/start_00.msgpack.zst" --method pbf --gravity -8.90909 --dt 0.00083333333 --steps-per-frame 20 \
  --frames "$F" --box "$O/box.obj" --out "$O/splishsplash_pbf"
"$PY" scripts/dambreak_compare.py compare "$O"
