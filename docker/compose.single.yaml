# One mps-server on port 50051, hierarchies in memory:
#   podman-compose -f docker/compose.single.yaml up -d --build     (docker compose alike)
#   build/client/mps --server 127.0.0.1:50051 list
# The scale-out topology (PostgreSQL, three replicas, nginx) is docker/compose.yaml.
services:
  mps-server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ${MPS_IMAGE:-mps:latest}
    command: ["--listen", "0.0.0.0:50051", "--memory-budget-mb", "4096", "--max-streams", "64"]
    ports:
      - "${MPS_FRONT:-127.0.0.1:50051}:50051"
    stop_signal: SIGTERM
    stop_grace_period: 10s
    restart: unless-stopped
