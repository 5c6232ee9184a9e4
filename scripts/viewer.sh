#!/usr/bin/env bash
# The browser viewer: installs what it needs (chromium, node and npm from Debian when absent, the
# npm packages pinned by clients/web/package-lock.json), builds the page, starts the bridge and
# serves it until interrupted.
#
#   scripts/viewer.sh --server HOST:PORT [--listen 127.0.0.1:8080] [--token TOKEN] [--ca FILE]
#                     [--cert FILE --key FILE]
#
# http://LISTEN/?id=ID opens hierarchy ID and streams it; &encoding=draco asks for Draco payloads.
# --token sends "authorization: Bearer TOKEN" upstream on calls without their own authorization
# header (mps-server --tokens), --ca makes the upstream connection TLS, --cert/--key mutual TLS.
set -euo pipefail
cd "$(dirname "$0")/.."

server=${MPS_SERVER:-127.0.0.1:50051}
listen=127.0.0.1:8080
bridge_args=()
while (($#)); do
  case $1 in
    --server) server=$2; shift 2 ;;
    --listen) listen=$2; shift 2 ;;
    --token|--ca|--cert|--key) bridge_args+=("$1" "$2"); shift 2 ;;
    -h|--help) sed -n '2,12s/^# \{0,1\}//p' "$0"; exit 0 ;;
    *) echo "viewer: unknown argument $1 (--help)" >&2; exit 2 ;;
  esac
done

bash scripts/install-deps.sh --web
major=$(node -p 'process.versions.node.split(".")[0]')
if ((major < 20)); then
  echo "viewer: node $(node --version) is too old; @connectrpc/connect-node 2.1.2 needs node >= 20" >&2
  exit 1
fi
bash clients/web/scripts/npm-install.sh
echo "viewer: serving for $server; open http://$listen/?id=ID"
exec node clients/web/bridge/bridge.mjs --server "$server" --listen "$listen" "${bridge_args[@]}"
