#!/usr/bin/env bash
# Screenshots of `micelle serve` in headless Chromium, for docs/serve/:
# starts the server on a free port (6,000 particles, random 6K-box scene 1, the
# Micelle net with NN-RK2, real time), drives the page with playwright-core
# (scripts/serve_screenshot/), then stops the server with Ctrl-C (SIGINT).
#
#   scripts/serve_screenshot.sh [BIN] [OUT_DIR]
# Needs Debian's chromium (apt-get install chromium) and npm.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bin=${1:-$root/target/release/micelle}
out=${2:-$root/docs/serve}
mkdir -p "$out"
(cd "$root/scripts/serve_screenshot" && npm install --silent --no-audit --no-fund >/dev/null)
log=$(mktemp)
"$bin" serve --random 1 --port 0 >"$log" 2>&1 &
pid=$!
trap 'kill -INT $pid 2>/dev/null || true' EXIT
for _ in $(seq 100); do grep -q 'http://' "$log" && break; sleep 0.1; done
url=$(grep -o 'http://127.0.0.1:[0-9]*/[?a-z=0-9]*' "$log")
echo "serving $url"
node "$root/scripts/serve_screenshot/screenshot.mjs" "$url" "$out"
kill -INT $pid
wait $pid
trap - EXIT
cat "$log"
