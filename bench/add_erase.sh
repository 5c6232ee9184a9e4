#!/bin/sh
# Issue 27: the time of an add against analysing the scan alone and against a full analysis of
# the model with the scan, through mps-server and the mps CLI (the --json "seconds" each call
# reports: the server's own time, upload excluded).
#   bench/add_erase.sh BUILD_DIR MODEL_POINTS SCAN_POINTS
set -eu
build=${1:-build}
model_points=${2:-1000000}
scan_points=${3:-50000}
dir=$(mktemp -d)
port=$((50000 + $$ % 10000))
"$build/server/mps-server" --listen "127.0.0.1:$port" --store memory \
    --max-upload-points 20000000 >"$dir/server.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null; rm -rf "$dir"' EXIT
sleep 1
mps() { "$build/client/mps" --server "127.0.0.1:$port" --timeout 3600 --json "$@"; }
seconds() { sed -n 's/.*"seconds":\([0-9.e+-]*\).*/\1/p' | tail -1; }
mps generate --shape bumps --points "$model_points" --out "$dir/model.ply" >/dev/null
mps generate --shape blob --points "$scan_points" --out "$dir/scan.ply" >/dev/null
model=$(mps upload "$dir/model.ply" | sed -n 's/.*"id":"\([^"]*\)".*/\1/p')
scan=$(mps upload "$dir/scan.ply" | sed -n 's/.*"id":"\([^"]*\)".*/\1/p')
t_model=$(mps analyze "$model" | seconds)
t_scan=$(mps analyze "$scan" | seconds)
t_add=$(mps add "$model" "$dir/scan.ply" | seconds)
t_erase=$(mps erase "$model" --sphere 0,0,0,0.05 | seconds)
echo "model_points=$model_points scan_points=$scan_points"
echo "analyse model: $t_model s"
echo "analyse scan alone: $t_scan s"
echo "add scan: $t_add s"
echo "erase sphere r=0.05: $t_erase s"
