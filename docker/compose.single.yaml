# One mps-server on port 50051, with TLS, tokens and a durable store (the scale-out topology,
# PostgreSQL with three replicas behind nginx, is docker/compose.yaml):
#   cp docker/tokens.example docker/tokens   # then write real tokens in it (git ignores it)
#   docker compose -f docker/compose.single.yaml up --build     (podman-compose alike)
# At the first start the entry point makes a self-signed certificate in the data volume (unless
# the mps_tls_cert and mps_tls_key secrets below are uncommented and point to files of yours).
# Then, from the host:
#   docker compose -f docker/compose.single.yaml cp mps-server:/var/lib/mps/tls/server.pem .
#   (podman-compose has no cp: podman cp "$(podman ps -qf name=mps-server)":/var/lib/mps/tls/server.pem .)
#   build/client/mps --server localhost:50051 --ca server.pem --token "$TOKEN" list
# The server keeps its store in the volume (--data-dir /var/lib/mps: mps.db, beside tls/):
# `down` and `up` again serve the same hierarchies with the same certificate; `down -v` drops both.
# The image runs as a system user: the files behind the secrets must be readable by it (compose
# mounts them with the host file's permissions).
services:
  mps-server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ${MPS_IMAGE:-mps:latest}
    environment:
      # The self-signed certificate's name (a client on the compose network dials mps-server).
      MPS_TLS_NAME: mps-server
    command: ["--listen", "0.0.0.0:50051", "--tokens", "/run/secrets/mps_tokens",
              "--data-dir", "/var/lib/mps",
              "--memory-budget-mb", "4096", "--max-streams", "64"]
    secrets:
      - mps_tokens
      # - mps_tls_cert
      # - mps_tls_key
    volumes:
      - mps-data:/var/lib/mps
    ports:
      - "${MPS_FRONT:-50051}:50051"
    stop_signal: SIGTERM
    stop_grace_period: 10s
    restart: unless-stopped
secrets:
  mps_tokens:
    file: ${MPS_TOKENS_FILE:-./tokens}
  # mps_tls_cert:
  #   file: ./tls/server.pem
  # mps_tls_key:
  #   file: ./tls/server.key
volumes:
  mps-data:
