#!/usr/bin/env bash
# usage: baseline.sh BIN OUTDIR  -- the issue-15 side-by-side outputs
set -euo pipefail
BIN=$1; O=$2; mkdir -p $O
cd /work/main
R=../shared/reference/dfsph
if [ ! -d /tmp/bdata ]; then $BIN generate --out /tmp/bdata --scenes 2 --frames 4 --seed 1 > /tmp/bdata.log; fi
$BIN eval --model models/cconv-dlf.safetensors --data $R --json > $O/eval_cconv_dlf.json
$BIN eval --model models/micelle-6k.safetensors --rk2 --data $R --json > $O/eval_micelle_rk2.json
rm -rf $O/sim; $BIN simulate --solver dfsph --init $R/sim_0001_00.msgpack.zst --frames 50 --out $O/sim --json > $O/sim.json
for a in cconv micelle; do rm -f $O/train_$a*; $BIN train --arch $a --data /tmp/bdata --out $O/train_$a.safetensors --iterations 2 --batch 4 --seed 3 --json > $O/train_$a.json; done
echo done
