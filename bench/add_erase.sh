#!/bin/sh
# Issue 27: the time of an add against analysing the scan alone and against a full analysis of
# the model with the scan, through mps-server and the mps CLI (the --json "seconds" each call
# reports: the server's own time, upload excluded). The model is analysed in tiles of
# TILE_POINTS; the first add after the analysis computes every tile job (that version's finest
# level is the synthesized one), the second add and the erase take the outputs of the tiles
# they do not touch (tile_jobs_reused).
#   bench/add_erase.sh BUILD_DIR MODEL_POINTS SCAN_POINTS TILE_POINTS
set -eu
build=${1:-build}
model_points=${2:-1000000}
scan_points=${3:-50000}
tile_points=${4:-100000}
dir=$(mktemp -d)
port=$((50000 + $$ % 10000))
"$build/server/mps-server" --listen "127.0.0.1:$port" --store memory --prepare-streams none \
    --max-upload-points 40000000 --memory-budget-mb 20000 --tile-cache-mb 8000 \
    >"$dir/server.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null; rm -rf "$dir"' EXIT
sleep 1
mps() { "$build/client/mps" --server "127.0.0.1:$port" --timeout 7200 --json "$@"; }
seconds() { sed -n 's/.*"seconds":\([0-9.e+-]*\).*/\1/p' | tail -1; }
jobs() { sed -n 's/.*"tile_jobs":\([0-9]*\),"tile_jobs_reused":\([0-9]*\).*/\2 of \1/p' | tail -1; }
mps generate --shape bumps --points "$model_points" --out "$dir/model.ply" >/dev/null
mps generate --shape blob --points "$scan_points" --out "$dir/scan.ply" >/dev/null
mps generate --shape blob --points "$((scan_points * 4 / 5))" --out "$dir/scan2.ply" >/dev/null
model=$(mps upload "$dir/model.ply" | sed -n 's/.*"id":"\([^"]*\)".*/\1/p')
scan=$(mps upload "$dir/scan.ply" | sed -n 's/.*"id":"\([^"]*\)".*/\1/p')
out=$(mps analyze "$model" --tile-points "$tile_points")
t_model=$(echo "$out" | seconds)
t_scan=$(mps analyze "$scan" | seconds)
out=$(mps add "$model" "$dir/scan.ply")
t_add=$(echo "$out" | seconds); j_add=$(mps info "$model" | jobs)
out=$(mps add "$model" "$dir/scan2.ply")
t_add2=$(echo "$out" | seconds); j_add2=$(mps info "$model" | jobs)
out=$(mps erase "$model" --sphere 0.5,0.5,0,0.05)
t_erase=$(echo "$out" | seconds); j_erase=$(mps info "$model" | jobs)
echo "model_points=$model_points scan_points=$scan_points tile_points=$tile_points"
echo "analyse model: $t_model s"
echo "analyse scan alone: $t_scan s"
echo "first add (every job computed): $t_add s, reused $j_add jobs"
echo "second add: $t_add2 s, reused $j_add2 jobs"
echo "erase sphere r=0.05: $t_erase s, reused $j_erase jobs"
