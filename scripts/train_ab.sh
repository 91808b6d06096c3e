#!/usr/bin/env bash
# Seconds per training iteration of two commits in ONE process, iteration by
# iteration (issue 18): `scripts/train_ab.sh OLD_COMMIT DATA [ARCH] [ITERATIONS] [BATCH]`.
#
# The old commit's learning crate (a worktree, renamed `micelle-learn-old`)
# and the working tree's are linked into one scratch binary; it trains the
# same network from the same seed with both, alternating which goes first each
# iteration, and prints the ratio old/new of the summed seconds and the median
# of the per-iteration ratios (the first two iterations of each, the pools'
# warm-up, are left out). On the shared 2-core machines the speed drifts by
# ±10 % within minutes, which `train_speed.sh`'s separate processes see as
# noise between rounds; adjacent iterations see the same phase, so the ratio
# resolves about 1 % (the same commit against itself: 1.002 over 10 Micelle-net
# iterations each). Both builds must share `micelle-core` (the old
# crate is compiled against the working tree's), so OLD_COMMIT must not
# change `crates/core` in a way the old learning crate cannot build against.
set -euo pipefail
OLD=$1; DATA=$(realpath "$2"); ARCH=${3:-micelle}; ITERS=${4:-16}; BATCH=${5:-8}
if [ "$ITERS" -le 2 ]; then echo "train_ab.sh: ITERATIONS must be more than the 2 warm-up ones" >&2; exit 1; fi
ROOT=$(git rev-parse --show-toplevel)
T=$(mktemp -d)
cleanup() { git -C "$ROOT" worktree remove --force "$T/old" 2>/dev/null || true; rm -rf "$T"; }
trap cleanup EXIT
git -C "$ROOT" worktree add --detach "$T/old" "$OLD" > /dev/null
# The two lines the renaming rewrites must read as expected: otherwise stop
# here rather than build the wrong crates.
need() { grep -q "$1" "$2" || { echo "train_ab.sh: no line $1 in $2 ($OLD)" >&2; exit 1; }; }
need '^name = "micelle-learn"$' "$T/old/crates/learn/Cargo.toml"
need '^micelle-core = { path = "crates/core"' "$T/old/Cargo.toml"
sed -i 's/^name = "micelle-learn"$/name = "micelle-learn-old"/' "$T/old/crates/learn/Cargo.toml"
sed -i "s#^micelle-core = { path = \"crates/core\"#micelle-core = { path = \"$ROOT/crates/core\"#" "$T/old/Cargo.toml"
mkdir -p "$T/ab/src"
cat > "$T/ab/Cargo.toml" <<EOF
[package]
name = "train-ab"
version = "0.1.0"
edition = "2024"
[dependencies]
micelle-learn = { path = "$ROOT/crates/learn" }
micelle-learn-old = { path = "$T/old/crates/learn" }
micelle-sim = { path = "$ROOT/crates/sim" }
serde_json = "1"
[workspace]
EOF
cat > "$T/ab/src/main.rs" <<'EOF'
use std::time::Instant;
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (data, arch, iters, batch) = (&a[1], a[2].as_str(), a[3].parse::<u64>().unwrap(), &a[4]);
    let files = micelle_sim::training::load_train_files(std::path::Path::new(data), 1).unwrap();
    let cfg = format!(r#"{{"iterations": {iters}, "batch": {batch}, "lr": 0.001, "seed": 1, "random_rotation": true}}"#);
    let co: micelle_learn_old::train::TrainConfig = serde_json::from_str(&cfg).unwrap();
    let cn: micelle_learn::train::TrainConfig = serde_json::from_str(&cfg).unwrap();
    let (mut to, mut tn) = (Vec::new(), Vec::new());
    macro_rules! alternate {
        ($old:expr, $new:expr) => {{
            let (mut so, mut sn) = (micelle_learn_old::train::TrainState::new($old), micelle_learn::train::TrainState::new($new));
            for i in 0..iters {
                for old_now in [i % 2 == 0, i % 2 == 1] {
                    let t = Instant::now();
                    if old_now {
                        std::hint::black_box(so.iterate(&files, &co));
                        to.push(t.elapsed().as_secs_f64());
                    } else {
                        std::hint::black_box(sn.iterate(&files, &cn));
                        tn.push(t.elapsed().as_secs_f64());
                    }
                }
            }
        }};
    }
    match arch {
        "micelle" => alternate!(micelle_learn_old::MicelleNet::init(1), micelle_learn::MicelleNet::init(1)),
        _ => alternate!(micelle_learn_old::CConvNet::init(1), micelle_learn::CConvNet::init(1)),
    }
    let (to, tn) = (&to[2..], &tn[2..]);
    let mut r: Vec<f64> = to.iter().zip(tn).map(|(o, n)| o / n).collect();
    r.sort_by(|x, y| x.total_cmp(y));
    let (so, sn): (f64, f64) = (to.iter().sum(), tn.iter().sum());
    let k = to.len() as f64;
    println!(
        "{arch} (batch {batch}, {} iterations each): old {:.3} s, new {:.3} s per iteration; old/new {:.3} (sums), median {:.3}, range {:.3}-{:.3}",
        to.len(), so / k, sn / k, so / sn, r[r.len() / 2], r[0], r[r.len() - 1]
    );
}
EOF
cargo build --release --quiet --manifest-path "$T/ab/Cargo.toml" --target-dir "$T/target"
"$T/target/release/train-ab" "$DATA" "$ARCH" "$ITERS" "$BATCH"
