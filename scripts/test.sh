#!/usr/bin/env bash
# Installs the Debian packages, builds everything (core, service, benchmark) and runs every
# test with ctest: core algorithms, wire codec, end-to-end service tests against a real
# mps-server on loopback (started by the tests themselves), the browser viewer in headless
# chromium (ctest -L web; skipped without node 20 or chromium), and the benchmark smoke run.
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/install-deps.sh --web  # chromium and node for ctest -L web
BUILD_DIR=${BUILD_DIR:-build}
cmake -S . -B "$BUILD_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release
cmake --build "$BUILD_DIR" -j"$(nproc)"
ctest --test-dir "$BUILD_DIR" --output-on-failure -j"$(nproc)" --timeout 900
