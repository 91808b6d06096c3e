#!/usr/bin/env bash
# Every number unchanged (issue 35): runs the same commands with two binaries and
# checks that their outputs are byte-equal, timings aside.
#   - eval --json of the published CConv, cconv-6k, micelle-6k (one call per frame and
#     --rk2) and the bundled paper-form candidate (--rk2) on the reference scenes,
#     with the keys that hold times removed;
#   - a demo rollout's records (DFSPH and the Micelle net, 50 frames);
#   - the weights and checkpoint after 4 training iterations of CConv, the Micelle net
#     and the bundled Micelle net (tensor bytes; the metadata records the commit and
#     the seconds).
# Usage: scripts/check_unchanged.sh BEFORE_BIN AFTER_BIN [WORK_DIR]
# Reference scenes: $MICELLE_REFERENCE/dfsph (default ../shared/reference/dfsph).
set -euo pipefail
BEFORE=$1; AFTER=$2; WORK=${3:-$(mktemp -d)}
REF=${MICELLE_REFERENCE:-../shared/reference}/dfsph
mkdir -p "$WORK"
echo "work: $WORK"
# A tiny training set, made once by the first binary (generate is checked by its own
# byte-for-byte resume test).
DATA=$WORK/data
[ -d "$DATA" ] || "$BEFORE" generate --out "$DATA" --scenes 2 --frames 6 --seed 1 > /dev/null

run_all() {  # BIN OUT
  local bin=$1 o=$2
  mkdir -p "$o"
  local evals=(
    "cconv-dlf|models/cconv-dlf.safetensors|"
    "cconv-6k|models/cconv-6k.safetensors|"
    "micelle-6k|models/micelle-6k.safetensors|"
    "micelle-6k-rk2|models/micelle-6k.safetensors|--rk2"
    "bundle-p-rk2|docs/training/bundle/micelle-6k-bundle-p.safetensors|--rk2 --scales"
  )
  for e in "${evals[@]}"; do
    IFS='|' read -r name model flags <<< "$e"
    # shellcheck disable=SC2086
    "$bin" eval --model "$model" --data "$REF" $flags --json > "$o/eval_$name.json"
  done
  for s in dfsph micelle; do
    "$bin" demo --solver "$s" --frames 50 --out "$o/demo_$s" --overwrite > /dev/null
  done
  for a in "cconv|" "micelle|" "bundle|--bundle paper --init models/micelle-6k.safetensors"; do
    IFS='|' read -r name flags <<< "$a"
    local arch=$name; [ "$arch" = bundle ] && arch=micelle
    rm -f "$o/train_$name".*
    # shellcheck disable=SC2086
    "$bin" train --arch "$arch" --data "$DATA" --out "$o/train_$name.safetensors" \
      --iterations 4 --batch 4 --seed 3 $flags --json > "$o/train_$name.json"
  done
}

run_all "$BEFORE" "$WORK/before"
run_all "$AFTER" "$WORK/after"

python3 - "$WORK/before" "$WORK/after" <<'PY'
import hashlib, json, os, struct, sys
before, after = sys.argv[1], sys.argv[2]
TIMING = ("ms_per_frame", "seconds", "seconds_per_iteration", "_s", "wall", "elapsed",
          "git_commit", "commit")
PATHS = ("out", "checkpoint", "log", "plot")  # the run's own folder

def strip(x):
    if isinstance(x, dict):
        return {k: strip(v) for k, v in x.items()
                if k not in PATHS and not any(k == t or k.endswith(t) for t in TIMING)}
    if isinstance(x, list):
        return [strip(v) for v in x]
    return x

def tensors(path):
    # safetensors: 8-byte header length, JSON header, data; compare the header's
    # tensor entries (not __metadata__) and the data bytes.
    b = open(path, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    head = json.loads(b[8:8 + n])
    head.pop("__metadata__", None)
    return head, hashlib.sha256(b[8 + n:]).hexdigest()

bad = 0
def check(what, a, b):
    global bad
    ok = a == b
    bad += not ok
    print(f"{'equal  ' if ok else 'DIFFERS'} {what}")

for f in sorted(os.listdir(before)):
    p, q = os.path.join(before, f), os.path.join(after, f)
    if f.startswith("eval_"):
        check(f, strip(json.load(open(p))), strip(json.load(open(q))))
    elif f.startswith("demo_"):
        for r in sorted(os.listdir(p)):
            if r.endswith(".msgpack.zst"):
                check(f"{f}/{r}", open(os.path.join(p, r), "rb").read(),
                      open(os.path.join(q, r), "rb").read())
    elif f.endswith(".safetensors"):
        check(f, tensors(p), tensors(q))
    elif f.startswith("train_") and f.endswith(".json"):
        check(f, strip(json.load(open(p))), strip(json.load(open(q))))
print("all equal" if bad == 0 else f"{bad} outputs differ")
sys.exit(1 if bad else 0)
PY
