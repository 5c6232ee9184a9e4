#!/usr/bin/env bash
# Prepares the viewer to run: npm packages exactly as package-lock.json pins them, the JavaScript
# descriptors of mps.proto and the bundled page.
#
#   npm-install.sh [STAGE]
#
# Without STAGE it works in clients/web itself (node_modules/, gen/, dist/ there, all ignored by
# git). With STAGE (a build or cache folder) it writes nothing into the source tree, so that a
# read-only checkout runs: it copies package*.json, src/, bridge/, scripts/ and test/ into STAGE and
# builds there. STAGE's node_modules is, in this order of preference, $MPS_WEB_NODE_MODULES or
# clients/web/node_modules when its stamp matches the lockfile (a link, no copy), or STAGE's own
# `npm ci`. A stamp in node_modules holds the lockfile's hash, so later runs (ctest, viewer.sh)
# cost a sha256sum and about a second of protoc and esbuild.
set -euo pipefail
web=$(cd "$(dirname "$0")/.." && pwd)
stage=${1:-$web}
want=$(sha256sum "$web/package-lock.json" | cut -d' ' -f1)
stamped() { [[ -f $1/.mps-package-lock.sha256 && $(cat "$1/.mps-package-lock.sha256") == "$want" ]]; }

mkdir -p "$stage"
stage=$(cd "$stage" && pwd)
if [[ $stage != "$web" ]]; then
  for d in src bridge scripts test; do
    rm -rf "${stage:?}/$d"
    cp -R "$web/$d" "$stage/$d"
  done
  cp "$web/package.json" "$web/package-lock.json" "$stage/"
  if ! stamped "$stage/node_modules"; then
    for shared in "${MPS_WEB_NODE_MODULES:-}" "$web/node_modules"; do
      if [[ -n $shared ]] && stamped "$shared"; then
        rm -rf "$stage/node_modules"
        ln -s "$(cd "$shared" && pwd)" "$stage/node_modules"
        break
      fi
    done
  fi
fi
if ! stamped "$stage/node_modules"; then
  echo "npm-install: npm ci in $stage (package-lock.json changed or node_modules absent)"
  [[ -L $stage/node_modules ]] && rm "$stage/node_modules"
  (cd "$stage" && npm ci --no-audit --no-fund --loglevel=error)
  echo "$want" >"$stage/node_modules/.mps-package-lock.sha256"
fi
MPS_PROTO_ROOT=$(cd "$web/../../proto" && pwd) node "$stage/scripts/gen.mjs"
node "$stage/scripts/bundle.mjs"
