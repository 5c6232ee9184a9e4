# The scale-out topology: PostgreSQL, three mps-server replicas sharing it as their store, and
# nginx in front (gRPC on 8080, routed by the mps-hierarchy header so that a model's calls go to
# one replica; calls without it go round robin). Every image builds from debian:12 locally.
#
#   podman-compose -f docker/compose.yaml up -d --build     (docker compose alike)
#   build/client/mps --server 127.0.0.1:8080 list
#
# The single server: docker/compose.single.yaml. scripts/compose-test.sh builds, starts and
# tests both. (TLS and tokens come with the security work; this topology has neither yet, and
# PostgreSQL trusts the compose network.)
x-replica: &replica
  image: ${MPS_IMAGE:-mps:latest}
  command: ["--listen", "0.0.0.0:50051", "--store", "postgresql://mps@postgres:5432/mps"]
  depends_on: [postgres]
  # A replica waits up to 30 s for its store at start; past that it exits and comes back.
  restart: on-failure
  stop_signal: SIGTERM
  stop_grace_period: 10s

services:
  postgres:
    build:
      context: .
      dockerfile: Dockerfile.postgres
    image: ${MPS_POSTGRES_IMAGE:-mps-postgres:latest}
    volumes:
      - pgdata:/var/lib/mps-postgres
    stop_grace_period: 30s
    restart: unless-stopped
  mps1:
    <<: *replica
    build:
      context: ..
      dockerfile: docker/Dockerfile
  mps2: *replica
  mps3: *replica
  nginx:
    build:
      context: .
      dockerfile: Dockerfile.nginx
    image: ${MPS_NGINX_IMAGE:-mps-nginx:latest}
    depends_on: [mps1, mps2, mps3]
    ports:
      - "${MPS_FRONT:-127.0.0.1:8080}:8080"
    restart: on-failure

volumes:
  pgdata:
