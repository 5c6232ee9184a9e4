#!/usr/bin/env bash
# Builds the images with podman, brings a compose topology up, runs the e2e path through its front
# and tears it down: the scale-out one (docker/compose.yaml: PostgreSQL, three replicas, nginx)
# and the single server (docker/compose.single.yaml), both with TLS and a throwaway token. Not
# part of CI: it needs podman and podman-compose (as root, once:
# bash ../shared/tools/container-setup.sh) and builds the images from scratch the first time
# (minutes). Ends with one line per topology, PASS or FAIL.
#
#   scripts/compose-test.sh [cluster|single|both]      (default both)
#   MPS_TAG   the images' tag (default compose-test): mps:TAG, mps-postgres:TAG, mps-nginx:TAG
#   MPS_SKIP_BUILD=1   use the images already built with that tag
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
  if [[ ${MPS_SKIP_BUILD:-} == 1 ]]; then return 0; fi
  say "podman build $*"
  podman build -q "$@" >/dev/null
}

free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

# The e2e path, run by the client in the mps image on the topology's network, with the token in
# $MPS_TOKEN and the certificates under /certs: $1 the front (its certificate /certs/front.pem),
# then the replicas every change must be visible on (each NAME:PORT's /certs/NAME.pem).
read -r -d '' e2e_script <<'EOF' || true
set -eu
front=$1
shift
m() { mps --server "$front" --ca /certs/front.pem "$@"; }
# Everything up first: the front, and each replica (one may still wait for PostgreSQL).
started=$(date +%s)
for i in $(seq 90); do m --timeout 2 --retries 0 health >/dev/null 2>&1 && break; sleep 1; done
m health
for replica in "$@"; do
  for i in $(seq 90); do
    mps --server "$replica" --ca "/certs/${replica%%:*}.pem" --timeout 2 --retries 0 health \
      >/dev/null 2>&1 && break
    sleep 1
  done
done
echo "front and replicas serving after $(($(date +%s) - started)) s"
cd /tmp
mps generate --shape blob --points 6000 --out m.ply
id=$(m upload m.ply)
m analyze "$id" --levels 3
m info "$id"
m stream "$id" --out levels | tail -1
m deform "$id" --level 0 --transform 1,0,0,0.1,0,1,0,0,0,0,1,0 --expect-version 1
m scale "$id" --factors 1,1.5
m revert "$id" --to-version 2
m fetch "$id" --version 2 --out v2.drc --lossless
m fetch "$id" --out v4.drc --lossless
cmp v2.drc v4.drc
m export "$id" --version 1 --out v1.ply
if MPS_TOKEN= m list 2>/dev/null; then echo "a call without the token was answered" >&2; exit 1; fi
for replica in "$@"; do
  # Every replica serves the hierarchy, at the version the front committed.
  r() { mps --server "$replica" --ca "/certs/${replica%%:*}.pem" "$@"; }
  r --json info "$id" | grep -q '"version":4'
  r fetch "$id" --out "$replica.drc" --lossless
  cmp v4.drc "$replica.drc"
  echo "$replica serves $id version 4"
done
m list
m delete "$id"
if m info "$id" 2>/dev/null; then echo "deleted, yet still there" >&2; exit 1; fi
echo "e2e path through $front: ok"
EOF

# The running container of SERVICE in PROJECT (podman-compose names them PROJECT_SERVICE_N).
container() { podman ps --format '{{.Names}}' | grep -m1 "^$1_$2_"; }

# Copies PATH out of SERVICE's container into OUT once it is there (an entry point makes it).
fetch_cert() {  # PROJECT SERVICE PATH OUT
  local i c
  for ((i = 0; i < 90; i++)); do
    if c=$(container "$1" "$2") && podman exec "$c" cat "$3" >"$4" 2>/dev/null && [[ -s $4 ]]; then
      return 0
    fi
    sleep 1
  done
  say "no certificate $3 in $2"
  return 1
}

# Brings FILE up as project NAME with a throwaway editor token, runs the e2e path against FRONT
# (its certificate from FRONT_SERVICE:FRONT_CERT) and REPLICAS, tears it down.
run_topology() {  # NAME FILE FRONT FRONT_SERVICE FRONT_CERT [REPLICAS...]
  local name=$1 file=$2 front=$3 front_service=$4 front_cert=$5
  shift 5
  local project="mps-$name-test-$$" port work
  port=$(free_port)
  work=$(mktemp -d)
  chmod 755 "$work"  # the image's user reads the certificates, its secrets the tokens
  export MPS_FRONT="127.0.0.1:$port" MPS_TOKENS_FILE="$work/tokens"
  MPS_TOKEN=$(python3 -c 'import secrets; print(secrets.token_hex(32))')
  echo "$MPS_TOKEN compose-test editor" >"$MPS_TOKENS_FILE"
  chmod 644 "$MPS_TOKENS_FILE"
  say "$name: podman-compose up ($file, front published on $MPS_FRONT)"
  # shellcheck disable=SC2064  # the project is fixed now
  trap "podman-compose -p $project -f $file down -v >/dev/null 2>&1 || true; rm -rf $work" EXIT
  podman-compose -p "$project" -f "$file" up -d >"$work/up.log" 2>&1 ||
    { cat "$work/up.log" >&2; return 1; }
  local network status=0
  # Listed first, matched after: a grep -m1 in the pipe could end it early, and pipefail would
  # read podman's broken pipe as no network.
  local networks
  networks=$(podman network ls --format '{{.Name}}')
  network=$(grep -m1 "^${project}" <<<"$networks") || { say "no network for $project"; return 1; }
  fetch_cert "$project" "$front_service" "$front_cert" "$work/front.pem" || status=1
  for replica in "$@"; do
    ((status == 0)) || break
    fetch_cert "$project" "${replica%%:*}" /var/lib/mps/tls/server.pem \
      "$work/${replica%%:*}.pem" || status=1
  done
  if ((status == 0)); then
    podman run --rm --network "$network" -e MPS_TOKEN="$MPS_TOKEN" -v "$work:/certs:ro" \
      --entrypoint /bin/sh "$MPS_IMAGE" -c "$e2e_script" sh "$front" "$@" || status=$?
  fi
  if ((status == 0)); then
    # And from the host, through the published port.
    podman run --rm --network host -v "$work:/certs:ro" --entrypoint mps "$MPS_IMAGE" \
      --server "$MPS_FRONT" --ca /certs/front.pem health || status=$?
  fi
  if ((status != 0)); then
    say "$name: logs"
    podman-compose -p "$project" -f "$file" logs 2>&1 | tail -40 >&2 || true
  fi
  podman-compose -p "$project" -f "$file" down -v >/dev/null 2>&1 || true
  podman network rm "$network" >/dev/null 2>&1 || true  # podman-compose 1.0 leaves it
  rm -rf "$work"
  trap - EXIT
  return "$status"
}

build --ignorefile docker/Dockerfile.dockerignore -f docker/Dockerfile -t "$MPS_IMAGE" .
results=()
if [[ $which == cluster || $which == both ]]; then
  build -f docker/Dockerfile.postgres -t "$MPS_POSTGRES_IMAGE" docker
  build -f docker/Dockerfile.nginx -t "$MPS_NGINX_IMAGE" docker
  if run_topology cluster docker/compose.yaml nginx:8443 nginx /var/lib/mps-nginx/tls/server.pem \
    mps1:50051 mps2:50051 mps3:50051; then
    results+=("PASS cluster (docker/compose.yaml: postgres, 3 replicas, nginx)")
  else
    results+=("FAIL cluster (docker/compose.yaml)")
  fi
fi
if [[ $which == single || $which == both ]]; then
  if run_topology single docker/compose.single.yaml mps-server:50051 mps-server \
    /var/lib/mps/tls/server.pem; then
    results+=("PASS single (docker/compose.single.yaml)")
  else
    results+=("FAIL single (docker/compose.single.yaml)")
  fi
fi
printf 'compose-test: %s\n' "${results[@]}"
[[ ${results[*]} != *FAIL* ]]
