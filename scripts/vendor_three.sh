#!/usr/bin/env bash
# Vendors three.js and its OrbitControls as the one ES module that `micelle serve`
# builds into the binary (crates/serve/web/three.module.min.js), from the npm
# registry: the names the page imports, tree-shaken and minified by esbuild, with
# three.js's MIT licence header kept.
#
#   scripts/vendor_three.sh [THREE_VERSION]   (default 0.182.0)
set -euo pipefail
version=${1:-0.182.0}
root=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"
npm init -y >/dev/null
npm install --silent --no-audit --no-fund "three@$version" esbuild@0.25 >/dev/null
# Every name viewer.js imports from three.
names=$(sed -n "/^import {/,/} from '.\/three.module.min.js'/p" "$root/crates/serve/web/viewer.js" \
  | tr -d '\n' | sed -e 's/.*import {//' -e "s/} from.*//" | tr -d ' ')
cat > entry.js <<JS
export { ${names//OrbitControls,/} } from 'three';
export { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
JS
npx esbuild entry.js --bundle --minify --format=esm --legal-comments=inline \
  --outfile="$root/crates/serve/web/three.module.min.js"
echo "three.js $version -> crates/serve/web/three.module.min.js ($(wc -c < "$root/crates/serve/web/three.module.min.js") bytes)"
