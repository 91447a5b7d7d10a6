# OPTIONAL: scale a stream-serving deployment on the share of its live stream limit that is taken.
# Apply it in place of ../hpa.yaml (both target the same Deployment; keep one) once the Prometheus
# adapter serves the custom metric (prometheus-adapter-rules.yaml beside this file):
#   kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/<ns>/pods/*/modiff_stream_load"
# modiff_stream_load = the open streams of all models as a share of what the pod admits now (each
# stream counts 1 / its model's live limit; 1 = the pod refuses the next stream). The limit follows
# the pod's measured speed (service.admission), so on a noisy node the share rises without a single
# new stream and the HPA adds pods before refusals: target 0.7, CPU as the second signal.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: modiff
  labels:
    app.kubernetes.io/name: modiff
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: modiff
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric:
          name: modiff_stream_load
        target:
          type: AverageValue
          averageValue: "700m"
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 80
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
