#!/usr/bin/env bash
# Installs every Debian 12 package the project builds, tests and benchmarks with (postgresql and
# nginx-light for the scale-out topology the cluster tests start on loopback, scripts/cluster.sh).
# Idempotent: packages already present are skipped, so a second run costs a dpkg query.
# --web adds what the browser viewer needs (clients/web): chromium for its test, and Debian's
# nodejs and npm unless a node is already installed (the viewer needs node >= 20; Debian 12 has 18).
set -euo pipefail

packages=(
  build-essential cmake ninja-build pkg-config ccache
  libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler
  libeigen3-dev libnanoflann-dev libdraco-dev draco
  libgtest-dev libgmock-dev libbenchmark-dev
  libcli11-dev libpng-dev libsqlite3-dev libssl-dev openssl libpq-dev
  postgresql nginx-light
  python3-grpcio python3-numpy python3-protobuf
  gnuplot-nox jq
  clang libomp-dev  # scripts/test.sh's thread-safety stage (clang -Wthread-safety)
)

if [[ ${1:-} == --web ]]; then
  packages+=(chromium)
  command -v node >/dev/null || packages+=(nodejs npm)
fi

missing=()
for p in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done

if ((${#missing[@]} == 0)); then
  echo "install-deps: all ${#packages[@]} packages present"
  exit 0
fi

SUDO=""
if [[ $(id -u) -ne 0 ]]; then SUDO="sudo"; fi
echo "install-deps: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
