# Runs mps-server on port 50051:  docker compose -f docker/compose.yaml up --build
# Then, from the host:             build/client/mps --server 127.0.0.1:50051 list
services:
  mps-server:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: mps:latest
    command: ["--listen", "0.0.0.0:50051", "--memory-budget-mb", "4096", "--max-streams", "64"]
    ports:
      - "50051:50051"
    stop_signal: SIGTERM
    stop_grace_period: 10s
    restart: unless-stopped
