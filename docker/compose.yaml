# docker compose -f docker/compose.yaml build
# docker compose -f docker/compose.yaml run --rm charsim            # the image's CMD: demo run
# docker compose -f docker/compose.yaml run --rm charsim run --steps 600 --out /app/runs/long
#
# Relative paths here resolve against this file's folder (docker/), hence the `..`.
# Create ./runs first (`mkdir -p runs`): a bind-mount folder Docker creates is owned by root
# and the container's non-root user could not write to it.
services:
  charsim:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        # Match the container user to yours so files in ./runs belong to you:
        #   CHARSIM_UID=$(id -u) CHARSIM_GID=$(id -g) docker compose -f docker/compose.yaml build
        CHARSIM_UID: ${CHARSIM_UID:-1000}
        CHARSIM_GID: ${CHARSIM_GID:-1000}
    image: charsim:latest
    volumes:
      - ../runs:/app/runs
    # For the HTTP service (later issue) and external TraCI clients (sim.traci_port: 8813):
    # ports:
    #   - "8000:8000"
    #   - "8813:8813"
