#!/usr/bin/env bash
# ctest's entry to the web tests. Exits 77 (skipped) when node >= 20, npm or protoc is missing,
# the npm packages cannot be installed, or (for the browser test) chromium is missing; else
# installs (cached), builds the page and runs
#   test/run.sh --bridge        node --test test/bridge.test.mjs (the bridge, no browser)
#   test/run.sh [ARGS...]       test/viewer.test.mjs ARGS (the page in chromium, a real server)
# With $MPS_WEB_STAGE (ctest sets build/clients/web/stage) everything is built and run from
# there (scripts/npm-install.sh STAGE), nothing written into the source tree; else in clients/web.
set -uo pipefail
cd "$(dirname "$0")/.."
repo=$(cd ../.. && pwd)
export MPS_SERVER_BIN=${MPS_SERVER_BIN:-$repo/build/server/mps-server}
export MPS_CLIENT_BIN=${MPS_CLIENT_BIN:-$repo/build/client/mps}
export MPS_SOURCE_DIR=$repo
stage=${MPS_WEB_STAGE:-$PWD}
skip() { echo "SKIP: $*"; exit 77; }
command -v node >/dev/null || skip "node not installed (scripts/install-deps.sh --web)"
command -v npm >/dev/null || skip "npm not installed"
command -v protoc >/dev/null || skip "protoc not installed"
major=$(node -p 'process.versions.node.split(".")[0]')
((major >= 20)) || skip "node $(node --version) is older than 20 (@connectrpc/connect-node 2.1.2 needs 20)"
if [[ ${1:-} != --bridge ]]; then
  command -v "${CHROMIUM:-chromium}" >/dev/null || skip "chromium not installed (scripts/install-deps.sh --web)"
fi
bash scripts/npm-install.sh "$stage" || skip "npm packages could not be installed"
cd "$stage"
if [[ ${1:-} == --bridge ]]; then exec node --test test/bridge.test.mjs; fi
exec node test/viewer.test.mjs "$@"
