#!/usr/bin/env bash
# Builds the images with podman, brings a compose topology up, runs the e2e path through its front
# and tears it down: the scale-out one (docker/compose.yaml: PostgreSQL, three replicas, nginx)
# and the single server (docker/compose.single.yaml). Not part of CI: it needs podman and
# podman-compose (as root, once: bash ../shared/tools/container-setup.sh) and builds the images
# from scratch the first time (minutes). Ends with one line per topology, PASS or FAIL.
#
#   scripts/compose-test.sh [cluster|single|both]      (default both)
#   MPS_TAG   the images' tag (default compose-test): mps:TAG, mps-postgres:TAG, mps-nginx:TAG
set -euo pipefail
cd "$(dirname "$0")/.."

which=${1:-both}
tag=${MPS_TAG:-compose-test}
export MPS_IMAGE=mps:$tag MPS_POSTGRES_IMAGE=mps-postgres:$tag MPS_NGINX_IMAGE=mps-nginx:$tag
if ! command -v podman >/dev/null || ! command -v podman-compose >/dev/null; then
  echo "compose-test: needs podman and podman-compose (bash ../shared/tools/container-setup.sh as root)" >&2
  exit 3
fi

say() { echo "compose-test: $*" >&2; }

build() {
  say "podman build $*"
  podman build -q "$@" >/dev/null
}

free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

# The e2e path, run by the client in the mps image on the topology's network: $1 the front,
# then the replicas every change must be visible on.
read -r -d '' e2e_script <<'EOF' || true
set -eu
front=$1
shift
export MPS_SERVER=$front
for i in $(seq 90); do mps --timeout 2 health >/dev/null 2>&1 && break; sleep 1; done
mps health
cd /tmp
mps generate --shape blob --points 6000 --out m.ply
id=$(mps upload m.ply)
mps analyze "$id" --levels 3
mps info "$id"
mps stream "$id" --out levels | tail -1
mps deform "$id" --level 0 --transform 1,0,0,0.1,0,1,0,0,0,0,1,0 --expect-version 1
mps scale "$id" --factors 1,1.5
mps revert "$id" --to-version 2
mps fetch "$id" --version 2 --out v2.drc --lossless
mps fetch "$id" --out v4.drc --lossless
cmp v2.drc v4.drc
mps export "$id" --version 1 --out v1.ply
for replica in "$@"; do
  # Every replica serves the hierarchy, at the version the front committed.
  mps --server "$replica" --json info "$id" | grep -q '"version":4'
  mps --server "$replica" fetch "$id" --out "$replica.drc" --lossless
  cmp v4.drc "$replica.drc"
  echo "$replica serves $id version 4"
done
mps list
mps delete "$id"
if mps info "$id" 2>/dev/null; then echo "deleted, yet still there" >&2; exit 1; fi
echo "e2e path through $front: ok"
EOF

# Brings FILE up as project NAME, runs the e2e path against FRONT (and REPLICAS), tears it down.
run_topology() {  # NAME FILE FRONT [REPLICAS...]
  local name=$1 file=$2 front=$3
  shift 3
  local project="mps-$name-test-$$" port
  port=$(free_port)
  export MPS_FRONT="127.0.0.1:$port"
  say "$name: podman-compose up ($file, front published on $MPS_FRONT)"
  # shellcheck disable=SC2064  # the project is fixed now
  trap "podman-compose -p $project -f $file down -v >/dev/null 2>&1 || true" EXIT
  podman-compose -p "$project" -f "$file" up -d >"/tmp/$project.up.log" 2>&1 ||
    { cat "/tmp/$project.up.log" >&2; return 1; }
  local network
  network=$(podman network ls --format '{{.Name}}' | grep -m1 "^${project}") ||
    { say "no network for $project"; return 1; }
  local status=0
  podman run --rm --network "$network" --entrypoint /bin/sh "$MPS_IMAGE" -c "$e2e_script" \
    sh "$front" "$@" || status=$?
  if ((status == 0)); then
    # And from the host, through the published port.
    podman run --rm --network host --entrypoint mps "$MPS_IMAGE" --server "$MPS_FRONT" health ||
      status=$?
  fi
  if ((status != 0)); then
    say "$name: logs"
    podman-compose -p "$project" -f "$file" logs 2>&1 | tail -40 >&2 || true
  fi
  podman-compose -p "$project" -f "$file" down -v >/dev/null 2>&1 || true
  podman network rm "$network" >/dev/null 2>&1 || true  # podman-compose 1.0 leaves it
  trap - EXIT
  return "$status"
}

build --ignorefile docker/Dockerfile.dockerignore -f docker/Dockerfile -t "$MPS_IMAGE" .
results=()
if [[ $which == cluster || $which == both ]]; then
  build -f docker/Dockerfile.postgres -t "$MPS_POSTGRES_IMAGE" docker
  build -f docker/Dockerfile.nginx -t "$MPS_NGINX_IMAGE" docker
  if run_topology cluster docker/compose.yaml nginx:8080 mps1:50051 mps2:50051 mps3:50051; then
    results+=("PASS cluster (docker/compose.yaml: postgres, 3 replicas, nginx)")
  else
    results+=("FAIL cluster (docker/compose.yaml)")
  fi
fi
if [[ $which == single || $which == both ]]; then
  if run_topology single docker/compose.single.yaml mps-server:50051; then
    results+=("PASS single (docker/compose.single.yaml)")
  else
    results+=("FAIL single (docker/compose.single.yaml)")
  fi
fi
printf 'compose-test: %s\n' "${results[@]}"
[[ ${results[*]} != *FAIL* ]]
