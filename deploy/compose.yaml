# dexopt on one machine: a coordinator (SQLite on a named volume, gRPC on 50051, Prometheus
# metrics on 9090) and two workers, the shared token as a secret.
#
#   deploy/docker/build-local.sh                 # or: docker build -f deploy/docker/Dockerfile -t dexopt:local .
#   mkdir -p deploy/secrets && head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > deploy/secrets/token
#   docker-compose -f deploy/compose.yaml up -d
#   docker-compose -f deploy/compose.yaml logs -f coordinator
#
# Every run setting is an environment variable (DEXOPT_RUN, DEXOPT_ITERATIONS, ...; see
# docs/DEPLOY.md). Postgres instead of SQLite: add -f deploy/compose.postgres.yaml.

x-worker: &worker
  image: ${DEXOPT_IMAGE:-dexopt:local}
  command:
    - worker
    - --coordinator
    - http://coordinator:50051
    - --token-file
    - /run/secrets/dexopt_token
    - --alive-file
    - /tmp/alive
  environment:
    DEXOPT_THREADS: ${DEXOPT_WORKER_THREADS:-1}
    DEXOPT_JOBS: ${DEXOPT_WORKER_JOBS:-1}
  secrets:
    - dexopt_token
  depends_on:
    coordinator:
      condition: service_healthy
  healthcheck:
    test: ["CMD", "/usr/local/bin/dexopt", "health", "--file", "/tmp/alive", "--max-age-s", "60"]
    interval: 10s
    timeout: 5s
    retries: 3
    start_period: 30s
  # A worker exits 0 when the run is over; restart it only if it crashed.
  restart: on-failure

services:
  coordinator:
    image: ${DEXOPT_IMAGE:-dexopt:local}
    command:
      - coordinator
      - --listen
      - 0.0.0.0:50051
      - --metrics-listen
      - 0.0.0.0:9090
      - --token-file
      - /run/secrets/dexopt_token
    environment:
      DEXOPT_DB: ${DEXOPT_DB:-sqlite:///data/dexopt.db}
      DEXOPT_RUN: ${DEXOPT_RUN:-study}
      DEXOPT_ANATOMIES: ${DEXOPT_ANATOMIES:-synthetic-0,synthetic-1,synthetic-2,synthetic-3,synthetic-4}
      DEXOPT_ITERATIONS: ${DEXOPT_ITERATIONS:-110}
      DEXOPT_SEED: ${DEXOPT_SEED:-1}
      DEXOPT_INITIAL_BUDGET: ${DEXOPT_INITIAL_BUDGET:-20000}
      DEXOPT_BUDGET_STEP: ${DEXOPT_BUDGET_STEP:-150}
      DEXOPT_STRATEGY: ${DEXOPT_STRATEGY:-combined}
      DEXOPT_OBJECTIVE: ${DEXOPT_OBJECTIVE:-rvdsa}
      DEXOPT_BATCH_SIZE: ${DEXOPT_BATCH_SIZE:-256}
      DEXOPT_ANNEAL_ITERATIONS: ${DEXOPT_ANNEAL_ITERATIONS:-4000}
    volumes:
      - dexopt-data:/data
    secrets:
      - dexopt_token
    ports:
      - "${DEXOPT_METRICS_PORT:-9090}:9090"
    healthcheck:
      test: ["CMD", "/usr/local/bin/dexopt", "health", "--url", "http://127.0.0.1:50051"]
      interval: 3s
      timeout: 5s
      retries: 20
      start_period: 60s
    # The coordinator exits 0 when the run is over; after a crash it restarts and resumes.
    restart: on-failure

  worker-1: *worker
  worker-2: *worker

secrets:
  dexopt_token:
    file: ${DEXOPT_TOKEN_FILE:-./secrets/token}

volumes:
  dexopt-data:
