# OPTIONAL: the prometheus-adapter rules that expose modiff_queue_depth and modiff_stream_load as
# per-pod custom metrics (for optional/hpa-queue-depth.yaml and optional/hpa-stream-load.yaml). This is the adapter's own config file in a ConfigMap; with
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
      - seriesQuery: 'modiff_stream_load{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: "namespace"}
            pod: {resource: "pod"}
        name:
          matches: "^modiff_stream_load$"
          as: "modiff_stream_load"
        metricsQuery: 'max(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)'
