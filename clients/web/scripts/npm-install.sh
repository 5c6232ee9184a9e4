#!/usr/bin/env bash
# Installs clients/web's npm packages exactly as package-lock.json pins them, once: a stamp in
# node_modules holds the lockfile's hash, so later runs (ctest, viewer.sh) cost a sha256sum.
# Then generates the descriptors and bundles the page (about a second).
set -euo pipefail
cd "$(dirname "$0")/.."
stamp=node_modules/.mps-package-lock.sha256
want=$(sha256sum package-lock.json | cut -d' ' -f1)
if [[ ! -f $stamp || $(cat "$stamp") != "$want" ]]; then
  echo "npm-install: npm ci (package-lock.json changed or node_modules absent)"
  npm ci --no-audit --no-fund --loglevel=error
  echo "$want" >"$stamp"
fi
node scripts/gen.mjs
node scripts/bundle.mjs
