# Prometheus of docker/compose.yaml: both rndf replicas' /metrics (RNDF_METRICS_PORT) and the proxy's.
global:
  scrape_interval: 2s
  evaluation_interval: 2s
scrape_configs:
  - job_name: rndf
    static_configs:
      - targets: ["rndf-a:9464", "rndf-b:9464"]
  - job_name: proxy
    static_configs:
      - targets: ["proxy:8404"]
