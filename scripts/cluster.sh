#!/usr/bin/env bash
# The scale-out topology on loopback, without containers: a throwaway PostgreSQL cluster, N
# mps-server replicas sharing it as their store, and nginx in front routing by hierarchy
# (hash $http_mps_hierarchy consistent). Every process runs from a temporary folder and is gone
# with it.
#
#   scripts/cluster.sh up [--dir DIR] [--replicas N] [--build BUILD_DIR | --server-bin PATH]
#                         [-- MPS_SERVER_FLAGS...]
#   scripts/cluster.sh down [DIR]         # stops everything, removes DIR
#   scripts/cluster.sh stop [DIR]         # stops everything, keeps the data
#   scripts/cluster.sh start [DIR]        # starts it again on the same data and ports
#   scripts/cluster.sh kill-replica I [DIR]    # SIGKILL replica I (1..N)
#   scripts/cluster.sh start-replica I [DIR]   # starts replica I again
#   scripts/cluster.sh restart-store [DIR]     # restarts PostgreSQL alone (replicas keep running)
#
# `up` and `start` print key=value lines on stdout (front=HOST:PORT, the nginx address clients
# use; store=postgresql://...; replicaI=HOST:PORT; dir=DIR), also kept in DIR/cluster.env. DIR
# defaults to the one the last `up` made (recorded in ${TMPDIR:-/tmp}/mps-cluster.last).
# PostgreSQL and nginx run as an unprivileged user: as root, $MPS_CLUSTER_USER (default nobody).
# Needs /usr/lib/postgresql/15/bin (Debian postgresql) and nginx (Debian nginx-light); exits 3
# when either is missing.
set -euo pipefail

here=$(cd "$(dirname "$0")/.." && pwd)
pg_bin=${MPS_PG_BIN:-/usr/lib/postgresql/15/bin}
nginx_bin=${MPS_NGINX_BIN:-$(command -v nginx || echo /usr/sbin/nginx)}
last_file="${TMPDIR:-/tmp}/mps-cluster.last"

die() {
  echo "cluster: $*" >&2
  exit 1
}

need_binaries() {
  local missing=()
  [[ -x $pg_bin/initdb && -x $pg_bin/postgres && -x $pg_bin/pg_ctl ]] || missing+=("$pg_bin/{initdb,postgres,pg_ctl} (apt-get install postgresql)")
  [[ -x $nginx_bin ]] || missing+=("nginx (apt-get install nginx-light)")
  if ((${#missing[@]})); then
    echo "cluster: missing ${missing[*]}" >&2
    exit 3
  fi
}

# The prefix that runs a command as the unprivileged user when we are root (PostgreSQL refuses
# root); setpriv execs it, so a process started in the background keeps the pid $! names.
as_user=()
if [[ $(id -u) -eq 0 ]]; then
  as_user=(setpriv --reuid="${MPS_CLUSTER_USER:-nobody}"
           --regid="$(id -g "${MPS_CLUSTER_USER:-nobody}")" --clear-groups --)
fi
as_user() { "${as_user[@]}" "$@"; }

own() {  # gives a path to the unprivileged user
  if [[ $(id -u) -eq 0 ]]; then chown -R "${MPS_CLUSTER_USER:-nobody}:" "$@"; fi
}

free_ports() {  # N free loopback ports
  python3 - "$1" <<'EOF'
import socket, sys
held = []
for _ in range(int(sys.argv[1])):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    held.append(s)
print(" ".join(str(s.getsockname()[1]) for s in held))
EOF
}

resolve_dir() {
  local dir=${1:-}
  if [[ -z $dir && -f $last_file ]]; then dir=$(cat "$last_file"); fi
  [[ -n $dir && -f $dir/cluster.env ]] || die "no cluster folder (give DIR, or run up first)"
  echo "$dir"
}

load_env() {  # DIR: reads cluster.env into variables
  # shellcheck disable=SC1091
  source "$1/cluster.env"
}

write_env() {
  {
    echo "dir=$dir"
    echo "front=127.0.0.1:$front_port"
    echo "store=$store"
    echo "replicas=$replicas"
    for ((i = 1; i <= replicas; i++)); do echo "replica$i=127.0.0.1:${ports[$((i - 1))]}"; done
    echo "pg_port=$pg_port"
    echo "front_port=$front_port"
    echo "replica_ports=\"${ports[*]}\""
    echo "server_bin=$server_bin"
    if ((${#server_flags[@]})); then
      printf 'server_flags=(%s)\n' "$(printf '%q ' "${server_flags[@]}")"
    else
      echo 'server_flags=()'
    fi
  } >"$dir/cluster.env"
}

print_env() {
  grep -E '^(front|store|replica[0-9]+|dir)=' "$dir/cluster.env"
}

start_pg() {
  as_user "$pg_bin/pg_ctl" -D "$dir/pg/data" -l "$dir/pg/log" -w -t 60 -s \
    -o "-p $pg_port -k $dir/pg -c listen_addresses=127.0.0.1 -c shared_buffers=32MB -c max_connections=100" \
    start >/dev/null || die "PostgreSQL did not start: $(tail -5 "$dir/pg/log")"
}

stop_pg() {
  if [[ -f $dir/pg/data/postmaster.pid ]]; then
    as_user "$pg_bin/pg_ctl" -D "$dir/pg/data" -m fast -w -s stop >/dev/null 2>&1 || true
  fi
}

# Starts replica I (1-based) on its port and waits for its "listening on" line.
start_replica() {
  local i=$1 port=${ports[$(($1 - 1))]}
  local out="$dir/replica$i.out"
  : >"$out"
  "$server_bin" --listen "127.0.0.1:$port" --store "$store" "${server_flags[@]}" \
    </dev/null >"$out" 2>>"$dir/replica$i.err" &
  echo $! >"$dir/replica$i.pid"
  local pid=$!
  for ((t = 0; t < 300; t++)); do
    if grep -q '^listening on' "$out" 2>/dev/null; then return 0; fi
    kill -0 "$pid" 2>/dev/null || die "replica $i exited: $(tail -5 "$dir/replica$i.err")"
    sleep 0.1
  done
  die "replica $i did not report its port"
}

stop_replica() {  # I [SIGNAL]
  local pidfile="$dir/replica$1.pid"
  [[ -f $pidfile ]] || return 0
  local pid
  pid=$(cat "$pidfile")
  rm -f "$pidfile"
  kill -"${2:-TERM}" "$pid" 2>/dev/null || return 0
  for ((t = 0; t < 100; t++)); do
    kill -0 "$pid" 2>/dev/null || return 0
    sleep 0.05
  done
  kill -KILL "$pid" 2>/dev/null || true
}

write_nginx_conf() {
  local servers=""
  for p in "${ports[@]}"; do
    # One failure takes a replica out of the ring for 2 s: a client's retry after a replica died
    # goes to the next one at once, and a restarted replica gets its share back soon.
    servers+="    server 127.0.0.1:$p max_fails=1 fail_timeout=2s;"$'\n'
  done
  sed -e "s|@DIR@|$dir/nginx|g" -e "s|@FRONT@|127.0.0.1:$front_port|g" -e "s|@LISTEN@|http2|" \
    -e "/^@TLS@$/d" -e "s|@UPSTREAM@|grpc|" \
    "$here/docker/nginx.conf.in" | awk -v servers="$servers" '{ if ($0 == "@SERVERS@") printf "%s", servers; else print }' \
    >"$dir/nginx/nginx.conf"
}

start_nginx() {
  "${as_user[@]}" "$nginx_bin" -p "$dir/nginx" -c "$dir/nginx/nginx.conf" \
    -e "$dir/nginx/error.log" -g "daemon off; pid $dir/nginx/nginx.pid;" \
    </dev/null >>"$dir/nginx/stdout.log" 2>&1 &
  echo $! >"$dir/nginx.pid"
  local pid=$!
  for ((t = 0; t < 100; t++)); do
    if (echo >"/dev/tcp/127.0.0.1/$front_port") 2>/dev/null; then return 0; fi
    kill -0 "$pid" 2>/dev/null || die "nginx exited: $(tail -5 "$dir/nginx/error.log")"
    sleep 0.05
  done
  die "nginx did not open 127.0.0.1:$front_port"
}

stop_nginx() {
  [[ -f $dir/nginx.pid ]] || return 0
  local pid
  pid=$(cat "$dir/nginx.pid")
  rm -f "$dir/nginx.pid"
  kill -TERM "$pid" 2>/dev/null || return 0
  for ((t = 0; t < 100; t++)); do
    kill -0 "$pid" 2>/dev/null || return 0
    sleep 0.05
  done
  kill -KILL "$pid" 2>/dev/null || true
}

start_all() {
  start_pg
  local i
  for ((i = 1; i <= replicas; i++)); do start_replica "$i"; done
  if ((replicas > 0)); then start_nginx; fi
  print_env
}

stop_all() {
  stop_nginx
  local i
  # SIGTERM to every replica first, so that their graces run at the same time.
  for ((i = 1; i <= replicas; i++)); do stop_replica "$i" & done
  wait
  stop_pg
}

cmd=${1:-}
shift || true
case $cmd in
  up)
    need_binaries
    dir="" replicas=3 server_bin="$here/build/server/mps-server"
    server_flags=()
    while (($#)); do
      case $1 in
        --dir) dir=$2; shift 2 ;;
        --replicas) replicas=$2; shift 2 ;;
        --build) server_bin=$2/server/mps-server; shift 2 ;;
        --server-bin) server_bin=$2; shift 2 ;;
        --) shift; server_flags=("$@"); break ;;
        *) die "unknown argument $1" ;;
      esac
    done
    ((replicas == 0)) || [[ -x $server_bin ]] || die "no $server_bin (build it first)"
    if [[ -z $dir ]]; then dir=$(mktemp -d "${TMPDIR:-/tmp}/mps-cluster.XXXXXX"); fi
    dir=$(cd "$dir" && pwd)
    chmod 0755 "$dir"
    mkdir -p "$dir/pg" "$dir/nginx/tmp"
    own "$dir/pg" "$dir/nginx"
    read -r -a all_ports <<<"$(free_ports $((replicas + 2)))"
    pg_port=${all_ports[0]} front_port=${all_ports[1]}
    ports=("${all_ports[@]:2}")
    store="postgresql://mps@127.0.0.1:$pg_port/mps"
    as_user "$pg_bin/initdb" -D "$dir/pg/data" -U mps --auth=trust -E UTF8 --no-locale --no-sync \
      >"$dir/pg/initdb.log" 2>&1 || die "initdb failed: $(tail -5 "$dir/pg/initdb.log")"
    start_pg
    PGCONNECT_TIMEOUT=10 "$pg_bin/psql" -q -h 127.0.0.1 -p "$pg_port" -U mps -d postgres \
      -c "CREATE DATABASE mps" >/dev/null || die "cannot create the database"
    write_nginx_conf
    write_env
    echo "$dir" >"$last_file"
    # A start that fails leaves nothing running (the folder stays, with the logs).
    trap 'if (($? != 0)); then stop_all; fi' EXIT
    for ((i = 1; i <= replicas; i++)); do start_replica "$i"; done
    if ((replicas > 0)); then start_nginx; fi
    trap - EXIT
    print_env
    echo "cluster: up; clients use --server 127.0.0.1:$front_port (nginx); 'scripts/cluster.sh down $dir' removes it" >&2
    ;;
  down)
    dir=$(resolve_dir "${1:-}")
    load_env "$dir"
    read -r -a ports <<<"$replica_ports"
    stop_all
    rm -rf "$dir"
    if [[ -f $last_file && $(cat "$last_file") == "$dir" ]]; then rm -f "$last_file"; fi
    ;;
  stop)
    dir=$(resolve_dir "${1:-}")
    load_env "$dir"
    read -r -a ports <<<"$replica_ports"
    stop_all
    ;;
  start)
    need_binaries
    dir=$(resolve_dir "${1:-}")
    load_env "$dir"
    read -r -a ports <<<"$replica_ports"
    start_all
    ;;
  restart-store)
    dir=$(resolve_dir "${1:-}")
    load_env "$dir"
    stop_pg
    start_pg
    ;;
  kill-replica | start-replica)
    i=${1:?replica number}
    dir=$(resolve_dir "${2:-}")
    load_env "$dir"
    read -r -a ports <<<"$replica_ports"
    ((i >= 1 && i <= replicas)) || die "no replica $i (1..$replicas)"
    if [[ $cmd == kill-replica ]]; then stop_replica "$i" KILL; else start_replica "$i"; fi
    ;;
  *)
    sed -n '2,21p' "$0" >&2
    exit 2
    ;;
esac
