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
seconds() { python3 -c 'import json, sys; print(json.loads(sys.stdin.read().splitlines()[-1])["seconds"])'; }
jobs() { sed -n 's/.*"tile_jobs":\([0-9]*\),"tile_jobs_reused":\([0-9]*\).*/\2 of \1/p' | tail -1; }
mps generate --shape bumps --points "$model_points" --out "$dir/model.ply" >/dev/null
# A scan is a blob a tenth of the model's size over one spot of it (the built-in blob is about
# the model's size and would cover all of it): positions scaled by 0.1 and moved to (x, y, 0).
local_scan() {  # POINTS X Y OUT
  mps generate --shape blob --points "$1" --out "$dir/blob.ply" >/dev/null
  python3 - "$dir/blob.ply" "$2" "$3" "$4" <<'PY'
import struct, sys
src, x, y, out = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
data = open(src, 'rb').read()
end = data.index(b'end_header\n') + len(b'end_header\n')
header = data[:end].decode()
assert 'property double x' in header and 'property double nz' in header
body = bytearray(data[end:])
for at in range(0, len(body), 48):
    px, py, pz = struct.unpack_from('<3d', body, at)
    struct.pack_into('<3d', body, at, 0.1 * px + x, 0.1 * py + y, 0.1 * pz)
open(out, 'wb').write(data[:end] + bytes(body))
PY
}
local_scan "$scan_points" 0.5 0.5 "$dir/scan.ply"
local_scan "$((scan_points * 4 / 5))" -0.5 -0.5 "$dir/scan2.ply"
model=$(mps upload "$dir/model.ply" | sed -n 's/.*"id":"\([^"]*\)".*/\1/p')
scan=$(mps upload "$dir/scan.ply" | sed -n 's/.*"id":"\([^"]*\)".*/\1/p')
out=$(mps analyze "$model" --tile-points "$tile_points")
t_model=$(echo "$out" | seconds)
t_scan=$(mps analyze "$scan" | seconds)
out=$(mps add "$model" "$dir/scan.ply")
t_add=$(echo "$out" | seconds); j_add=$(echo "$out" | jobs)
out=$(mps add "$model" "$dir/scan2.ply")
t_add2=$(echo "$out" | seconds); j_add2=$(echo "$out" | jobs)
stages2=$(echo "$out" | python3 -c "import json,sys; d=json.load(sys.stdin); a=d; print(\", \".join(\"%s %.2f\" % (s[\"stage\"], s[\"seconds\"]) for s in a.get(\"stages\",[])))" 2>/dev/null || true)
out=$(mps erase "$model" --sphere 0.6,0.5,0,0.05)
t_erase=$(echo "$out" | seconds); j_erase=$(echo "$out" | jobs)
echo "model_points=$model_points scan_points=$scan_points tile_points=$tile_points"
echo "analyse model: $t_model s"
echo "analyse scan alone: $t_scan s"
echo "first add (every job computed): $t_add s, reused $j_add jobs"
echo "second add: $t_add2 s, reused $j_add2 jobs; stages: $stages2"
echo "erase sphere r=0.05: $t_erase s, reused $j_erase jobs"
