#!/usr/bin/env bash
# The browser viewer: installs what it needs (chromium, node and npm from Debian when absent, the
# npm packages pinned by clients/web/package-lock.json), builds the page, starts the bridge and
# serves it until interrupted. It writes nothing into the checkout (which may be read-only): it
# builds in $MPS_WEB_STAGE, default ~/.cache/mps-web, and prints the URL it serves (the real port
# when --listen asks for port 0).
#
#   scripts/viewer.sh --server HOST:PORT [--listen 127.0.0.1:8080] [--token TOKEN] [--ca FILE]
#                     [--cert FILE --key FILE]
#
# http://LISTEN/?id=ID opens hierarchy ID (without it the page lists them to pick from) and
# streams it with Draco payloads; &encoding=raw32 asks for raw float32 instead.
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
    -h|--help) sed -n '2,15s/^# \{0,1\}//p' "$0"; exit 0 ;;
    *) echo "viewer: unknown argument $1 (--help)" >&2; exit 2 ;;
  esac
done

bash scripts/install-deps.sh --web
major=$(node -p 'process.versions.node.split(".")[0]')
if ((major < 20)); then
  echo "viewer: node $(node --version) is too old; @connectrpc/connect-node 2.1.2 needs node >= 20" >&2
  exit 1
fi
stage=${MPS_WEB_STAGE:-${XDG_CACHE_HOME:-$HOME/.cache}/mps-web}
bash clients/web/scripts/npm-install.sh "$stage"
# The bridge's first line, "listening on http://HOST:PORT", has the port it got; the URL to open
# follows it.
exec node "$stage/bridge/bridge.mjs" --server "$server" --listen "$listen" "${bridge_args[@]}" \
  > >(while IFS= read -r line; do
        echo "$line"
        if [[ $line == "listening on "* ]]; then
          echo "viewer: serving for $server; open ${line#listening on }/ (or ${line#listening on }/?id=ID)"
        fi
      done)
