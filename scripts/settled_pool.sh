#!/usr/bin/env bash
# Does a pool that DFSPH has settled stay settled? Each model rolls out the pool of
# tests/fixtures/settled_pool (100 frames, no projection), one call per frame and
# two frames per call (--rk2), and `micelle compare` measures it against DFSPH's own
# 100 frames from the same state: distance per frame, compression, particles out.
# Usage: scripts/settled_pool.sh OUT_DIR MODEL...   (a model named cconv* runs as
# CConv; writes OUT_DIR/<name>.json and OUT_DIR/table.md)
set -euo pipefail
OUT=$1; shift
BIN=${MICELLE_BIN:-target/release/micelle}
POOL=tests/fixtures/settled_pool/pool.msgpack.zst
mkdir -p "$OUT"
WORK=$(mktemp -d); trap 'rm -rf "$WORK"' EXIT
"$BIN" simulate --solver dfsph --init "$POOL" --frames 100 --out "$WORK/dfsph" --json > /dev/null 2>&1
roll() {  # name solver model [flags]
  local name=$1 solver=$2 model=$3; shift 3
  "$BIN" simulate --solver "$solver" --model "$model" --init "$POOL" --frames 100 \
    --out "$WORK/$name" "$@" --json > /dev/null 2>&1
  "$BIN" compare "$WORK/dfsph/scene" "$WORK/$name/scene" --json > "$OUT/$name.json"
}
for m in "$@"; do
  n=$(basename "$m" .safetensors)
  if [[ "$n" == cconv* ]]; then
    roll "$n" cconv "$m"
  else
    roll "$n" micelle "$m"
    roll "$n+rk2" micelle "$m" --rk2
  fi
done
python3 - "$OUT" <<'PY'
import json, os, sys
out = sys.argv[1]
rows = ["| model | frame 100: same-particle distance to DFSPH's (mm) | nearest distance (mm) | "
        "compression last s | particles out (max) | kinetic energy last s (J/kg) |",
        "|---|---:|---:|---:|---:|---:|"]
for f in sorted(os.listdir(out)):
    if not f.endswith(".json"):
        continue
    d = json.load(open(os.path.join(out, f)))
    c = d["plausibility"]["candidate"]["summary"]
    rows.append(f"| {f[:-5]} | {d['per_frame_matched_mm'][-1]:.1f} | {d['per_frame_mm'][-1]:.1f} | "
                f"{c['compression_late_pct']:.2f} % | {c['outside_max']} | "
                f"{c['kinetic_energy_late']:.1e} |")
open(os.path.join(out, "table.md"), "w").write("\n".join(rows) + "\n")
print("\n".join(rows))
PY
