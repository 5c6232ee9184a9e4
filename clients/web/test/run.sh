#!/usr/bin/env bash
# ctest's entry to the browser test: exits 77 (skipped) when node >= 20, npm, protoc or chromium
# is missing or the npm registry cannot be reached; else installs (cached), builds the page and
# runs test/viewer.test.mjs with the given arguments.
set -uo pipefail
cd "$(dirname "$0")/.."
skip() { echo "SKIP: $*"; exit 77; }
command -v node >/dev/null || skip "node not installed (scripts/install-deps.sh --web)"
command -v npm >/dev/null || skip "npm not installed"
command -v protoc >/dev/null || skip "protoc not installed"
command -v "${CHROMIUM:-chromium}" >/dev/null || skip "chromium not installed (scripts/install-deps.sh --web)"
major=$(node -p 'process.versions.node.split(".")[0]')
((major >= 20)) || skip "node $(node --version) is older than 20 (@connectrpc/connect-node 2.1.2 needs 20)"
bash scripts/npm-install.sh || skip "npm packages could not be installed"
exec node test/viewer.test.mjs "$@"
