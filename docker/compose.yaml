# Two rndf-server replicas behind HAProxy (gRPC, balanced per request, health-checked through
# grpc.health.v1) and a Prometheus scraping both. Images: make compose-images (docker/README.md).
#   docker-compose -f docker/compose.yaml up -d     # or: docker compose -f docker/compose.yaml up -d
#   python docker/compose_test.py                   # 10,000 requests while a replica is killed
# Host ports (loopback only): proxy 50061, replicas 50062 / 50063 (direct), their metrics
# 19464 / 19465, Prometheus 19090; RNDF_COMPOSE_*_PORT override them.

x-rndf-server: &rndf-server
  image: ${RNDF_SERVER_IMAGE:-rndf-server:dev}
  environment:
    RNDF_ADDRESS: 0.0.0.0:50051
    RNDF_METRICS_PORT: "9464"
    RNDF_METRICS_HOST: 0.0.0.0
    # one compute thread each: the replicas share the machine
    RNDF_TORCH_THREADS: "1"
    RNDF_COMPUTE_WORKERS: "1"
    # the proxy checks health every second: two periods of NOT_SERVING before calls are refused
    RNDF_DRAIN_NOTICE_S: "2"
    RNDF_GRACE_S: "10"
    RNDF_LOG_FORMAT: json
  stop_grace_period: 20s
  restart: "no"

services:
  rndf-a:
    <<: *rndf-server
    ports:
      - "127.0.0.1:${RNDF_COMPOSE_A_PORT:-50062}:50051"
      - "127.0.0.1:${RNDF_COMPOSE_A_METRICS_PORT:-19464}:9464"
  rndf-b:
    <<: *rndf-server
    ports:
      - "127.0.0.1:${RNDF_COMPOSE_B_PORT:-50063}:50051"
      - "127.0.0.1:${RNDF_COMPOSE_B_METRICS_PORT:-19465}:9464"
  proxy:
    image: ${RNDF_PROXY_IMAGE:-rndf-proxy:dev}
    build:
      context: proxy
    depends_on:
      rndf-a:
        condition: service_healthy
      rndf-b:
        condition: service_healthy
    ports:
      - "127.0.0.1:${RNDF_COMPOSE_PROXY_PORT:-50061}:50051"
  prometheus:
    image: ${RNDF_PROMETHEUS_IMAGE:-rndf-prometheus:dev}
    build:
      context: prometheus
    depends_on:
      - rndf-a
      - rndf-b
      - proxy
    ports:
      - "127.0.0.1:${RNDF_COMPOSE_PROMETHEUS_PORT:-19090}:9090"
