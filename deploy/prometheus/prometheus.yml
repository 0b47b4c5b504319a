# Prometheus scrape config of the compose federation (docker-compose.yml): the aggregation
# server's metrics endpoint is plain HTTP on port 9100 of the service "server". Kubernetes
# deployments use the prometheus.io/* annotations of deploy/k8s/server.yaml instead.
global:
  # Rounds of a small fleet take seconds: a slower scrape would skip whole rounds.
  scrape_interval: 5s
  evaluation_interval: 15s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: fedvru-server
    metrics_path: /metrics
    static_configs:
      - targets: ["server:9100"]
        labels:
          federation: compose
