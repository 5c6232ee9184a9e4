#!/usr/bin/env bash
# The main job: start mps-server on a free loopback port, generate the two built-in models (a
# bumpy surface with a boundary, a closed detailed blob), upload, analyse, stream every level,
# deform one and band-scale the other, write the levels as PLY files, draw each as a PNG beside
# it (and one strip of levels per model and result), stream and draw a coloured model's levels
# in colour, and print a summary.
#
#   scripts/demo.sh [BUILD_DIR] [OUT_DIR]      (defaults: build, mps-demo-output)
#
# On a fresh Debian 12 machine it first installs the packages and builds the two programs it
# needs (set MPS_DEMO_SKIP_BUILD=1 to use an existing build as it is).
#
# At the end it starts the browser viewer's bridge (clients/web, when node >= 20 is there) on
# 127.0.0.1:${MPS_VIEWER_PORT:-8080} and prints the viewer's URL for each model; run from a terminal
# it keeps the server and the viewer up until Enter is pressed, else it stops at once.
set -euo pipefail
cd "$(dirname "$0")/.."

build=${1:-build}
out=${2:-mps-demo-output}
if [[ -z ${MPS_DEMO_SKIP_BUILD:-} ]]; then
  bash scripts/install-deps.sh --web
  cmake -S . -B "$build" -G Ninja -DCMAKE_BUILD_TYPE=Release >/dev/null
  cmake --build "$build" -j"$(nproc)" --target mps-server mps
fi
server_bin="$build/server/mps-server"
mps_bin="$build/client/mps"
for b in "$server_bin" "$mps_bin"; do
  [[ -x $b ]] || { echo "demo: $b not built (cmake --build $build)" >&2; exit 1; }
done
rm -rf "$out"
mkdir -p "$out"

# A durable store (mps.db in the output folder): what the demo makes survives a restart on it.
"$server_bin" --listen 127.0.0.1:0 --store "sqlite:$out/mps.db" >"$out/server.log" 2>&1 &
server_pid=$!
viewer_pid=
trap 'kill -TERM $server_pid $viewer_pid 2>/dev/null || true; wait $server_pid $viewer_pid 2>/dev/null || true' EXIT
for _ in $(seq 100); do
  grep -q '^listening on ' "$out/server.log" 2>/dev/null && break
  sleep 0.05
done
address=$(sed -n 's/^listening on //p' "$out/server.log" | head -1)
[[ -n $address ]] || { echo "demo: the server did not start" >&2; cat "$out/server.log" >&2; exit 1; }
mps() { "$mps_bin" --server "$address" --timeout 120 "$@"; }
echo "== server listening on $address"

"$mps_bin" generate --shape bumps --points 40000 --out "$out/bumps.ply" >/dev/null
"$mps_bin" generate --shape blob --points 40000 --out "$out/blob.ply" >/dev/null

declare -A ids strip_levels
for model in bumps blob; do
  ids[$model]=$(mps upload "$out/$model.ply" --name "$model" 2>/dev/null)
  echo "== $model: uploaded as ${ids[$model]}"
  mps analyze "${ids[$model]}"
  echo "== $model: streaming every level (points mode)"
  mps stream "${ids[$model]}" --out "$out/$model/original"
  echo "== $model: streaming every level (details mode, synthesized here)"
  mps stream "${ids[$model]}" --out "$out/$model/details" --mode details
  n=$(mps --json info "${ids[$model]}" | grep -o '"level":' | wc -l)
  strip_levels[$model]=$(seq -s, 0 $((n - 1)))
  mps render "${ids[$model]}" --level "${strip_levels[$model]}" --width 256 --height 256 \
    --out "$out/$model/original/strip.png"
done

# A twist of the bumpy surface's level-0 region around (0.5, 0, 0) with fall-off, and a band
# scaling of the blob that doubles its finest details and flattens the middle band.
c=$(awk 'BEGIN{printf "%.12g", cos(0.5)}'); s=$(awk 'BEGIN{printf "%.12g", sin(0.5)}')
echo "== bumps: region deform of level 0"
mps deform "${ids[bumps]}" --level 0 --transform "$c,-$s,0,0,$s,$c,0,0,0,0,1,0.25" \
  --center 0.5,0,0 --radius 0.6 --expect-version 1
mps stream "${ids[bumps]}" --out "$out/bumps/deformed"
echo "== bumps: undo (version 3 = version 1); the deformed version 2 stays readable"
mps revert "${ids[bumps]}" --to-version 1 --expect-version 2
echo "== blob: band scaling"
levels=$(mps --json info "${ids[blob]}" | grep -o '"level":' | wc -l)
factors=$(awk -v n=$((levels - 1)) 'BEGIN{for(i=0;i<n;i++){f=(i==n-1)?2:(i==n-2?0.5:1); printf "%s%s", (i?",":""), f}}')
mps scale "${ids[blob]}" --factors "$factors" --expect-version 1
mps stream "${ids[blob]}" --out "$out/blob/scaled"

# Colours (issue 26): a coloured bumpy surface, its levels streamed with their colours in details
# mode (the colours rebuilt here bit for bit from the residuals), drawn in colour.
"$mps_bin" generate --shape bumps --points 40000 --colors --out "$out/bumps-rgb.ply" >/dev/null
ids[bumps-rgb]=$(mps upload "$out/bumps-rgb.ply" --name bumps-rgb 2>/dev/null)
echo "== bumps-rgb: uploaded as ${ids[bumps-rgb]}; analysing"
mps analyze "${ids[bumps-rgb]}"
echo "== bumps-rgb: streaming every level with its colours (details mode)"
mps stream "${ids[bumps-rgb]}" --out "$out/bumps-rgb/colours" --mode details --attributes all
n=$(mps --json info "${ids[bumps-rgb]}" | grep -o '"level":' | wc -l)
strip_levels[bumps-rgb]=$(seq -s, 0 $((n - 1)))
mps render "${ids[bumps-rgb]}" --level "${strip_levels[bumps-rgb]}" --width 256 --height 256 \
  --out "$out/bumps-rgb/colours/strip.png"

# A picture beside every PLY file, and a strip of the levels of every result: the levels of both
# models (the paper's Figures 6-7), the deformed bumps and the band-scaled blob (Figures 8-9).
echo "== drawing every level (PNG beside each PLY)"
for ply in "$out"/*/*/level_*.ply; do
  mps render "$ply" --out "${ply%.ply}.png" --width 384 --height 384 >/dev/null
done
mps render "${ids[bumps]}" --version 2 --level "${strip_levels[bumps]}" --width 256 --height 256 \
  --out "$out/bumps/deformed/strip.png"
mps render "${ids[blob]}" --level "${strip_levels[blob]}" --width 256 --height 256 \
  --out "$out/blob/scaled/strip.png"

echo "== summary"
mps list
for model in bumps blob bumps-rgb; do
  for d in "$out/$model"/*/; do
    printf '%-28s %s\n' "$d" "$(ls "$d" | tr '\n' ' ')"
  done
done
echo "== PLY and PNG files are in $out/"

viewer_port=${MPS_VIEWER_PORT:-8080}
if command -v node >/dev/null && (($(node -p 'process.versions.node.split(".")[0]') >= 20)) &&
  bash clients/web/scripts/npm-install.sh >"$out/viewer-install.log" 2>&1; then
  node clients/web/bridge/bridge.mjs --server "$address" --listen "127.0.0.1:$viewer_port" \
    >"$out/viewer.log" 2>&1 &
  viewer_pid=$!
  for _ in $(seq 100); do
    grep -q '^listening on ' "$out/viewer.log" 2>/dev/null && break
    sleep 0.05
  done
  viewer=$(sed -n 's/^listening on //p' "$out/viewer.log" | head -1)
  if [[ -n $viewer ]]; then
    for model in bumps blob; do echo "== viewer ($model): $viewer/?id=${ids[$model]}"; done
    if [[ -t 0 ]]; then read -rp "== server and viewer up; press Enter to stop " _; fi
  else
    echo "== viewer did not start (see $out/viewer.log)"
  fi
else
  echo "== viewer: needs node >= 20 and npm (scripts/viewer.sh, clients/web); see $out/viewer-install.log"
fi
