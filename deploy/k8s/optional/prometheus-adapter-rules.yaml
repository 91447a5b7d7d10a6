# OPTIONAL: the prometheus-adapter rule that exposes modiff_queue_depth as a per-pod custom metric
# (for optional/hpa-queue-depth.yaml). This is the adapter's own config file in a ConfigMap; with
# the prometheus-community/prometheus-adapter Helm chart, put the same rule under rules.custom.
# Prometheus must scrape the pods with `namespace` and `pod` labels (kubernetes_sd_configs
# role: pod, honouring the prometheus.io/* annotations on the Deployment's pods).
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus-adapter
  namespace: monitoring
  labels:
    app.kubernetes.io/name: prometheus-adapter
data:
  config.yaml: |
    rules:
      - seriesQuery: 'modiff_queue_depth{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: "namespace"}
            pod: {resource: "pod"}
        name:
          matches: "^modiff_queue_depth$"
          as: "modiff_queue_depth"
        metricsQuery: 'max(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)'
