#!/bin/sh
# mps-server's entry point in the image: serves TLS with a mounted certificate, or with a
# self-signed one made at the first start, and passes its arguments on (CMD: --listen, --tokens,
# --store ...).
#
#   certificate: $MPS_TLS_CERT and $MPS_TLS_KEY (default /run/secrets/mps_tls_cert and
#                /run/secrets/mps_tls_key, compose secrets); when either is absent, the
#                self-signed pair in $MPS_TLS_DIR (default /var/lib/mps/tls, the data volume) is
#                used, made with openssl if absent, for $MPS_TLS_NAME (default localhost) and
#                127.0.0.1. Clients then verify with that certificate:
#                  docker compose cp mps-server:/var/lib/mps/tls/server.pem .
#                  mps --server localhost:50051 --ca server.pem --token T list
#   MPS_NO_TLS=1 serves plaintext (mps-server still refuses a non-loopback address without
#                --tokens).
#   MPS_SERVER_DATA_DIR: the data directory of the default store (default /var/lib/mps, the data
#                volume: its mps.db), used when the arguments give no --store or --data-dir.
set -eu
export MPS_SERVER_DATA_DIR="${MPS_SERVER_DATA_DIR:-/var/lib/mps}"
if [ "${MPS_NO_TLS:-}" = 1 ]; then exec mps-server "$@"; fi
cert=${MPS_TLS_CERT:-/run/secrets/mps_tls_cert}
key=${MPS_TLS_KEY:-/run/secrets/mps_tls_key}
if [ ! -r "$cert" ] || [ ! -r "$key" ]; then
  dir=${MPS_TLS_DIR:-/var/lib/mps/tls}
  name=${MPS_TLS_NAME:-localhost}
  cert=$dir/server.pem
  key=$dir/server.key
  if [ ! -r "$cert" ] || [ ! -r "$key" ]; then
    mkdir -p "$dir"
    (umask 077 && openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
      -keyout "$key" -out "$cert" -days 825 -subj "/CN=$name" \
      -addext "subjectAltName=DNS:$name,DNS:localhost,IP:127.0.0.1" 2>/dev/null)
    chmod 644 "$cert"
    echo "entrypoint: no certificate mounted; made a self-signed one for $name: $cert" >&2
  fi
fi
exec mps-server --tls-cert "$cert" --tls-key "$key" "$@"
