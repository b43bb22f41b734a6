# docker compose -f docker/compose.yaml build
# CHARSIM_TOKEN=s3cret docker compose -f docker/compose.yaml up --build   # service on :8000 + Ray head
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
        CHARSIM_EXTRAS: ray
    # its own tag: `docker build -t charsim` (no Ray) must not stand in for this image
    image: charsim:ray
    # The service, its sessions as Ray actors on the cluster of the `ray-head` service. This
    # container is no Ray node, so it connects as a Ray Client (ray://, the head's client
    # server on 10001): a GCS address (ray-head:6379) needs a raylet on the driver's node.
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--runs-dir", "/app/runs/service",
              "--backend", "ray", "--address", "ray://ray-head:10001"]
    environment:
      # required: the service refuses a non-loopback bind without a token
      CHARSIM_TOKEN: ${CHARSIM_TOKEN:?set CHARSIM_TOKEN to the service's bearer token}
    ports:
      - "8000:8000"
      # - "8813:8813"  # external TraCI clients (sim.traci_port: 8813)
    volumes:
      - ../runs:/app/runs
    depends_on:
      ray-head:
        condition: service_healthy

  # A Ray head node running charsim's own image (same Python, Ray and charsim as the
  # service, as Ray requires); add workers with `ray start --address ray-head:6379`.
  # Ray is an optional extra: the build above adds it (build arg CHARSIM_EXTRAS: ray).
  ray-head:
    image: charsim:ray
    entrypoint: ["ray"]
    command: ["start", "--head", "--port", "6379", "--ray-client-server-port", "10001",
              "--dashboard-host", "0.0.0.0", "--block"]
    shm_size: "2gb"
    volumes:
      - ../runs:/app/runs
    healthcheck:
      test: ["CMD", "ray", "status", "--address", "127.0.0.1:6379"]
      interval: 10s
      timeout: 10s
      retries: 12
