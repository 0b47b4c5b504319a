# A whole federation on one machine: `docker compose up` (Compose v2) or `docker-compose up`
# (v1 1.29) runs it to completion with TLS and per-vehicle tokens; README.md walks through it.
#
#   pki          one-shot: a development CA, server certificate and vehicle tokens (named volume)
#   server       FedProx aggregation over gRPC (TLS), state on a named volume, metrics on :9100
#   vehicle-0..4 five vehicles, one synthetic domain each, different CPU limits and dropout
#   vehicle      extra vehicles for `--profile scale up --scale vehicle=N` (slots taken automatically)
#   prometheus   scrapes the server (http://localhost:9090); built here (deploy/prometheus/Dockerfile)
#   grafana      the dashboard on http://localhost:3000, with `--profile grafana up`
#
# Only grafana needs an image registry (Docker Hub): everything `docker compose up` starts is
# built from this repository on FEDVRU_BASE_IMAGE, so with the local base image and wheel folder
# of deploy/ci-docker.sh it runs without one (README.md, "Without registry access").
#
# Knobs (environment or an .env file): FEDVRU_NUM_ROUNDS, FEDVRU_ROUND_TIMEOUT_S,
# FEDVRU_MIN_AVAILABLE_CLIENTS, FEDVRU_MODEL_HPARAMS_JSON; FEDVRU_DATASET=ethucy with
# FEDVRU_DATA_DIR=/path/to/ethucy trains on real ETH/UCY files; FEDVRU_FLEET_SIZE (shards and
# vehicle slots, default 5); host ports FEDVRU_GRPC_HOST_PORT, FEDVRU_METRICS_HOST_PORT,
# FEDVRU_PROMETHEUS_HOST_PORT, FEDVRU_GRAFANA_HOST_PORT; FEDVRU_PUBLIC_NAME (name of this host
# in the server certificate, for vehicles outside compose). Build: FEDVRU_BASE_IMAGE,
# FEDVRU_WHEELS_DIR, FEDVRU_OFFLINE, FEDVRU_CA_DIR, PIP_INDEX_URL, PIP_EXTRA_INDEX_URL (see
# deploy/Dockerfile); FEDVRU_PROMETHEUS_IMAGE=prom/prometheus:v2.53.0 builds Prometheus from the
# official image instead of Debian's package (see deploy/prometheus/Dockerfile).

x-fedvru: &fedvru
  image: fedvru:${FEDVRU_TAG:-dev}
  # Every service of the image can build it, so that no Compose version tries to pull it.
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      - BASE_IMAGE=${FEDVRU_BASE_IMAGE:-python:3.11-slim-bookworm}
      - WHEELS_DIR=${FEDVRU_WHEELS_DIR:-deploy/wheels}
      - OFFLINE=${FEDVRU_OFFLINE:-0}
      - CA_DIR=${FEDVRU_CA_DIR:-deploy/ca}
      - PIP_INDEX_URL=${PIP_INDEX_URL:-https://pypi.org/simple}
      - PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL:-https://download.pytorch.org/whl/cpu}

x-vehicle-environment: &vehicle-environment
  FEDVRU_SERVER_ADDRESS: server:50051
  FEDVRU_TLS_CA_FILE: /var/lib/fedvru/pki/ca.pem
  FEDVRU_NUM_SHARDS: ${FEDVRU_FLEET_SIZE:-5}
  FEDVRU_DATASET: ${FEDVRU_DATASET:-synthetic}
  FEDVRU_DATA_PATH: /data/ethucy
  FEDVRU_LONG_POLL_S: "10"
  FEDVRU_MAX_BACKOFF_S: "5"

x-vehicle: &vehicle
  <<: *fedvru
  command: ["client"]
  volumes:
    - pki:/var/lib/fedvru/pki:ro
    - ${FEDVRU_DATA_DIR:-./deploy/data}:/data/ethucy:ro
  depends_on:
    server:
      condition: service_healthy
  healthcheck:
    disable: true
  labels:
    fedvru.role: vehicle
  restart: on-failure

services:
  pki:
    <<: *fedvru
    entrypoint: ["/bin/sh", "-c"]
    # Tokens for 32 vehicles (FEDVRU_FLEET_SIZE <= 32). Kept across runs: a new CA would lock
    # out running vehicles; `down -v` starts afresh.
    command:
      - >-
        test -f /var/lib/fedvru/pki/ca.pem ||
        python -m fedvru.server.devcerts /var/lib/fedvru/pki --vehicles 32
        --server-name server --server-name ${FEDVRU_PUBLIC_NAME:-localhost}
    volumes:
      - pki:/var/lib/fedvru/pki
    healthcheck:
      disable: true

  server:
    <<: *fedvru
    command: ["server"]
    environment:
      FEDVRU_TLS_CERT_FILE: /var/lib/fedvru/pki/server.pem
      FEDVRU_TLS_KEY_FILE: /var/lib/fedvru/pki/server.key
      FEDVRU_TOKENS_FILE: /var/lib/fedvru/pki/vehicle-tokens
      FEDVRU_NUM_ROUNDS: ${FEDVRU_NUM_ROUNDS:-20}
      FEDVRU_MIN_AVAILABLE_CLIENTS: ${FEDVRU_MIN_AVAILABLE_CLIENTS:-3}
      FEDVRU_MIN_FIT_CLIENTS: "2"
      FEDVRU_MIN_FIT_RESULTS: "2"
      FEDVRU_ROUND_TIMEOUT_S: ${FEDVRU_ROUND_TIMEOUT_S:-30}
      FEDVRU_EVAL_TIMEOUT_S: "20"
      FEDVRU_HEARTBEAT_INTERVAL_S: "5"
      FEDVRU_MAX_LONG_POLL_S: "10"
      FEDVRU_MODEL_HPARAMS_JSON: # passed on from the environment when set
    volumes:
      - state:/var/lib/fedvru/state
      - pki:/var/lib/fedvru/pki:ro
    ports:
      - "${FEDVRU_GRPC_BIND:-0.0.0.0}:${FEDVRU_GRPC_HOST_PORT:-50051}:50051"
      - "127.0.0.1:${FEDVRU_METRICS_HOST_PORT:-9100}:9100"
    depends_on:
      pki:
        condition: service_completed_successfully
    healthcheck:
      test: ["CMD", "python", "/opt/fedvru/deploy/healthcheck.py"]
      interval: 5s
      timeout: 5s
      retries: 5
      start_period: 60s
    labels:
      fedvru.role: server
    restart: on-failure

  # Vehicle i holds shard i (synthetic domain DOMAINS[i % 4]) and token vehicle-i. The first
  # three never drop a task; 3 and 4 leave coverage now and then and 4 is the straggler.
  vehicle-0:
    <<: *vehicle
    environment:
      <<: *vehicle-environment
      FEDVRU_SHARD_INDEX: "0"
      FEDVRU_TOKEN_FILE: /var/lib/fedvru/pki/vehicles/vehicle-0/token
    cpus: 1.0
  vehicle-1:
    <<: *vehicle
    environment:
      <<: *vehicle-environment
      FEDVRU_SHARD_INDEX: "1"
      FEDVRU_TOKEN_FILE: /var/lib/fedvru/pki/vehicles/vehicle-1/token
      FEDVRU_SLOWDOWN: "1.5"
    cpus: 0.75
  vehicle-2:
    <<: *vehicle
    environment:
      <<: *vehicle-environment
      FEDVRU_SHARD_INDEX: "2"
      FEDVRU_TOKEN_FILE: /var/lib/fedvru/pki/vehicles/vehicle-2/token
      FEDVRU_SLOWDOWN: "2"
    cpus: 0.5
  vehicle-3:
    <<: *vehicle
    environment:
      <<: *vehicle-environment
      FEDVRU_SHARD_INDEX: "3"
      FEDVRU_TOKEN_FILE: /var/lib/fedvru/pki/vehicles/vehicle-3/token
      FEDVRU_SLOWDOWN: "2"
      FEDVRU_DROPOUT_PROBABILITY: "0.2"
    cpus: 0.5
  vehicle-4:
    <<: *vehicle
    environment:
      <<: *vehicle-environment
      FEDVRU_SHARD_INDEX: "4"
      FEDVRU_TOKEN_FILE: /var/lib/fedvru/pki/vehicles/vehicle-4/token
      FEDVRU_SLOWDOWN: "4"
      FEDVRU_DROPOUT_PROBABILITY: "0.4"
    cpus: 0.25

  # Extra vehicles: FEDVRU_FLEET_SIZE=9 docker compose --profile scale up --scale vehicle=4
  # Each replica takes the lowest free slot from 5 up (deploy/vehicle-slot.sh): shard, token
  # and state folder of that slot.
  vehicle:
    <<: *vehicle
    entrypoint: ["/opt/fedvru/deploy/vehicle-slot.sh"]
    command: []
    environment:
      <<: *vehicle-environment
      FEDVRU_SLOT_FIRST: "5"
      FEDVRU_VEHICLE_PKI_DIR: /var/lib/fedvru/pki/vehicles
      FEDVRU_SLOWDOWN: "1.5"
      FEDVRU_DROPOUT_PROBABILITY: "0.1"
    volumes:
      - pki:/var/lib/fedvru/pki:ro
      - fleet:/var/lib/fedvru/fleet
      - ${FEDVRU_DATA_DIR:-./deploy/data}:/data/ethucy:ro
    cpus: 0.5
    profiles: ["scale"]

  prometheus:
    image: fedvru-prometheus:${FEDVRU_TAG:-dev}
    build:
      context: deploy/prometheus
      args:
        - BASE_IMAGE=${FEDVRU_BASE_IMAGE:-python:3.11-slim-bookworm}
        - PROMETHEUS_IMAGE=${FEDVRU_PROMETHEUS_IMAGE:-}
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
    volumes:
      - ./deploy/prometheus:/etc/prometheus:ro
      - prometheus:/prometheus
    ports:
      - "127.0.0.1:${FEDVRU_PROMETHEUS_HOST_PORT:-9090}:9090"
    depends_on:
      - server

  # Pulled from Docker Hub (Grafana has no Debian package), hence not started by a plain `up`.
  grafana:
    image: grafana/grafana:11.1.0
    profiles: ["grafana"]
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/fedvru.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana:/var/lib/grafana
    ports:
      - "127.0.0.1:${FEDVRU_GRAFANA_HOST_PORT:-3000}:3000"
    depends_on:
      - prometheus

volumes:
  state:
  pki:
  fleet:
  prometheus:
  grafana:
