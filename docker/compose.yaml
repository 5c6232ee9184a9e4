# The scale-out topology: PostgreSQL, three mps-server replicas sharing it as their store, and
# nginx in front routing by the mps-hierarchy header (a model's calls go to one replica; calls
# without it go round robin). Every image builds from debian:12 locally. TLS and tokens as in the
# single server (docker/compose.single.yaml): nginx terminates TLS for clients on 8443 (its
# self-signed certificate, made at its first start, or the mps_front_cert/mps_front_key secrets)
# and passes each call, its authorization header included, to a replica over TLS; every replica
# reads the same tokens (the mps_tokens secret).
#
#   cp docker/tokens.example docker/tokens   # then write real tokens in it (git ignores it)
#   podman-compose -f docker/compose.yaml up -d --build     (docker compose alike)
#   podman cp "$(podman ps -qf name=nginx)":/var/lib/mps-nginx/tls/server.pem front.pem
#   build/client/mps --server localhost:8443 --ca front.pem --token "$TOKEN" list
#
# Inside the compose network nginx does not verify the replicas' self-signed certificates, and
# PostgreSQL trusts its clients: nothing but the replicas is on that network.
x-replica: &replica
  image: ${MPS_IMAGE:-mps:latest}
  command: ["--listen", "0.0.0.0:50051", "--tokens", "/run/secrets/mps_tokens",
            "--store", "postgresql://mps@postgres:5432/mps"]
  secrets:
    - mps_tokens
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
    environment:
      MPS_TLS_NAME: mps1
    volumes:
      - mps1-data:/var/lib/mps  # its certificate
  mps2:
    <<: *replica
    environment:
      MPS_TLS_NAME: mps2
    volumes:
      - mps2-data:/var/lib/mps  # its certificate
  mps3:
    <<: *replica
    environment:
      MPS_TLS_NAME: mps3
    volumes:
      - mps3-data:/var/lib/mps  # its certificate
  nginx:
    build:
      context: .
      dockerfile: Dockerfile.nginx
    image: ${MPS_NGINX_IMAGE:-mps-nginx:latest}
    depends_on: [mps1, mps2, mps3]
    ports:
      - "${MPS_FRONT:-8443}:8443"
    # secrets:
    #   - mps_front_cert
    #   - mps_front_key
    restart: on-failure

secrets:
  mps_tokens:
    file: ${MPS_TOKENS_FILE:-./tokens}
  # mps_front_cert:
  #   file: ./tls/front.pem
  # mps_front_key:
  #   file: ./tls/front.key

volumes:
  pgdata:
  mps1-data:
  mps2-data:
  mps3-data:
