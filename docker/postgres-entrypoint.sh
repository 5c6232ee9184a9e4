#!/bin/sh
# First start: a cluster with user mps and database mps. Every client on the compose network is
# trusted (the replicas; nothing else is on it): no password travels. Then PostgreSQL itself.
set -eu
if [ ! -s "$PGDATA/PG_VERSION" ]; then
  initdb -D "$PGDATA" -U mps --auth=trust -E UTF8 --no-locale >/dev/null
  echo "host all all all trust" >>"$PGDATA/pg_hba.conf"
  echo "CREATE DATABASE mps" | postgres --single -D "$PGDATA" postgres >/dev/null
fi
exec postgres -D "$PGDATA" -c listen_addresses='*' -c synchronous_commit=on
