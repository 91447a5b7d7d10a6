# OPTIONAL: scale on the service's own queue instead of CPU. Apply it in place of ../hpa.yaml
# (both target the same Deployment; keep one) once the Prometheus adapter serves the custom
# metric, configured by prometheus-adapter-rules.yaml beside this file:
#   kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/<ns>/pods/*/modiff_queue_depth"
# modiff_queue_depth = generation jobs waiting for a batch slot (gauge, per pod). Any sustained
# queue means the pod is saturated, so the target is a small average.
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
          name: modiff_queue_depth
        target:
          type: AverageValue
          averageValue: "2"
    # Keep CPU as a second signal: the HPA takes the larger of the two recommendations.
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
