#!/bin/sh
# nginx's entry point in the compose topology: the front's certificate from the mps_front_cert
# and mps_front_key secrets, or a self-signed one made at the first start for $MPS_TLS_NAME
# (default localhost), nginx and 127.0.0.1; clients verify with /var/lib/mps-nginx/tls/server.pem.
set -eu
dir=/var/lib/mps-nginx/tls
mkdir -p "$dir"
if [ -r /run/secrets/mps_front_cert ] && [ -r /run/secrets/mps_front_key ]; then
  cp /run/secrets/mps_front_cert "$dir/server.pem"
  (umask 077 && cp /run/secrets/mps_front_key "$dir/server.key")
elif [ ! -r "$dir/server.pem" ] || [ ! -r "$dir/server.key" ]; then
  name=${MPS_TLS_NAME:-localhost}
  (umask 077 && openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
    -keyout "$dir/server.key" -out "$dir/server.pem" -days 825 -subj "/CN=$name" \
    -addext "subjectAltName=DNS:$name,DNS:nginx,DNS:localhost,IP:127.0.0.1" 2>/dev/null)
  chmod 644 "$dir/server.pem"
  echo "nginx-entrypoint: no certificate mounted; made a self-signed one: $dir/server.pem" >&2
fi
exec "$@"
