#!/usr/bin/env bash
# Issue 26, streams with colour: bytes of whole streams (every level) of a coloured scan, with and
# without its colour, beside `draco_encoder -point_cloud -qp 14 -cl 7` of the same input, its
# colour included (one shot of the finest level alone). Starts its own mps-server (in memory) on a
# free loopback port; prints one Markdown row per stream.
#
#   bench/attribute_streams.sh BUILD_DIR SCAN.ply...
set -euo pipefail
build=${1:?BUILD_DIR}
shift
mps_bin="$build/client/mps"
tmp=$(mktemp -d)
"$build/server/mps-server" --listen 127.0.0.1:0 >"$tmp/server.log" 2>&1 &
server_pid=$!
trap 'kill -TERM $server_pid 2>/dev/null || true; wait $server_pid 2>/dev/null || true; rm -rf "$tmp"' EXIT
for _ in $(seq 200); do grep -q '^listening on ' "$tmp/server.log" && break; sleep 0.05; done
address=$(sed -n 's/^listening on //p' "$tmp/server.log" | head -1)
mps() { "$mps_bin" --server "$address" --timeout 600 "$@"; }
# Bytes of a whole stream: the sum of its levels' payloads (mps --json stream's "bytes").
stream_bytes() {
  mps --json stream "$id" --out "$tmp/levels" --no-write "$@" | python3 -c \
    'import json,sys; print(sum(l["bytes"] for l in json.load(sys.stdin)["levels"]))'
}
for scan in "$@"; do
  name=$(basename "$scan" .ply)
  draco_encoder -point_cloud -qp 14 -cl 7 -i "$scan" -o "$tmp/$name.drc" >/dev/null
  single=$(stat -c %s "$tmp/$name.drc")
  id=$(mps upload "$scan")
  mps analyze "$id" >/dev/null
  points=$(mps --json info "$id" | python3 -c \
    'import json,sys; print(json.load(sys.stdin)["input_points"])')
  echo "| $name | $points | draco_encoder -qp 14 -cl 7 (positions + colour) | $single | $(python3 -c "print(f'{$single / $points:.3f}')") | 1.00x |"
  while read -r label args; do
    # shellcheck disable=SC2086
    bytes=$(stream_bytes $args)
    python3 -c "print(f'| $name | $points | $label | {$bytes} | {$bytes / $points:.3f} | {$bytes / $single:.2f}x |')"
  done <<'STREAMS'
points,any-order,positions --any-order --attributes positions
points,any-order,positions+colour --any-order --attributes positions,colors
points,positions+colour --attributes positions,colors
details,positions+normals --mode details
details,positions+normals+colour --mode details --attributes all
STREAMS
done
