# Prometheus for the compose stack: scrapes the modiff service's /metrics.
# (On Kubernetes, scrape the pods instead: the Deployment carries prometheus.io/* annotations.)
global:
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 15s

scrape_configs:
  - job_name: modiff
    metrics_path: /metrics
    scheme: http
    static_configs:
      - targets: ["modiff:8000"]
        labels:
          service: modiff
