#!/usr/bin/env bash
# Installs the Debian packages, builds everything (core, service, benchmark) and runs every
# test with ctest: core algorithms, wire codec, end-to-end service tests against a real
# mps-server on loopback (started by the tests themselves), the browser viewer in headless
# chromium (ctest -L web; skipped without node 20 or chromium), the scale-out cluster on loopback
# (ctest -L cluster: PostgreSQL, three replicas and nginx from scripts/cluster.sh), and the
# benchmark smoke run.
# Then a second build with AddressSanitizer and UBSan (-DMPS_SANITIZE=ON, in build-asan/) runs
# the fuzz corpus replay, the core tests and the service tests again (mps-server, mps, mps-load
# and the Python client's stubs built there too); any sanitizer finding fails the run.
# Then the server library alone is built with clang++ and -DMPS_THREAD_SAFETY=ON (in build-tsa/,
# no tests run there): -Wthread-safety -Werror checks every MPS_GUARDED_BY / MPS_REQUIRES
# annotation of server/src (thread_annotations.h), so a member read without its mutex fails the
# run (about 7 minutes on 2 loaded cores from an empty ccache, 1 minute after a change).
#   BUILD_DIR            main build folder (default build)
#   SANITIZE_DIR         sanitizer build folder (default build-asan); SANITIZE=0 skips that stage
#   SANITIZE_TARGETS     what the sanitizer build builds (default: core_tests mps-fuzz-replay
#                        mps-fuzz-stages-replay mps-fuzz-attributes-replay service_tests; service_tests builds the servers,
#                        clients and stubs)
#   SANITIZE_LABELS      ctest label regex run there (default: core|fuzz|service)
#   SANITIZE_EXCLUDE     ctest name regex left out there (default: HappyBuddhaFull, the 1.1M-point
#                        scan, minutes under ASan, its every-8th subset runs; and CrashLoop, 25
#                        kill -9 restarts, 100 s under ASan, a durability check the first stage
#                        makes, whose restore paths the other store tests run under ASan)
#   THREAD_SAFETY=0      skips the clang thread-safety stage; TSA_DIR its build folder (build-tsa)
#   MPS_REQUIRE_SHARED_DATA=1   scan tests fail instead of skipping when ../shared/data exists
#                        (.ci/run sets it)
#   MPS_REQUIRE_CLUSTER=1       the cluster tests fail instead of skipping when postgresql or
#                        nginx is missing (.ci/run sets it)
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/install-deps.sh --web  # chromium and node for ctest -L web
BUILD_DIR=${BUILD_DIR:-build}
cmake -S . -B "$BUILD_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release
cmake --build "$BUILD_DIR" -j"$(nproc)"
ctest --test-dir "$BUILD_DIR" --output-on-failure -j"$(nproc)" --timeout 900

if [[ "${SANITIZE:-1}" != 0 ]]; then
  SANITIZE_DIR=${SANITIZE_DIR:-build-asan}
  SANITIZE_TARGETS=${SANITIZE_TARGETS:-core_tests mps-fuzz-replay mps-fuzz-stages-replay mps-fuzz-attributes-replay service_tests}
  SANITIZE_LABELS=${SANITIZE_LABELS:-core|fuzz|service}
  SANITIZE_EXCLUDE=${SANITIZE_EXCLUDE-HappyBuddhaFull|CrashLoop}
  cmake -S . -B "$SANITIZE_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release -DMPS_SANITIZE=ON \
    -DMPS_BUILD_BENCH=OFF
  # shellcheck disable=SC2086  # a list of targets
  cmake --build "$SANITIZE_DIR" -j"$(nproc)" --target $SANITIZE_TARGETS
  # UBSan stops at its first report (-fno-sanitize-recover, see CMakeLists.txt): a failure.
  ASAN_OPTIONS=${ASAN_OPTIONS:-detect_leaks=1} UBSAN_OPTIONS=${UBSAN_OPTIONS:-print_stacktrace=1} \
    ctest --test-dir "$SANITIZE_DIR" --output-on-failure -j"$(nproc)" --timeout 900 \
      -L "$SANITIZE_LABELS" ${SANITIZE_EXCLUDE:+-E "$SANITIZE_EXCLUDE"}
fi

if [[ "${THREAD_SAFETY:-1}" != 0 ]]; then
  # Only mps_server_lib (and what it links): the annotations are there, and nothing else is
  # needed to check them.
  TSA_DIR=${TSA_DIR:-build-tsa}
  cmake -S . -B "$TSA_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release -DCMAKE_C_COMPILER=clang \
    -DCMAKE_CXX_COMPILER=clang++ -DMPS_THREAD_SAFETY=ON -DMPS_BUILD_TESTS=OFF -DMPS_BUILD_BENCH=OFF
  cmake --build "$TSA_DIR" -j"$(nproc)" --target mps_server_lib
fi
