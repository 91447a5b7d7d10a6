# CPU-based autoscaling. The service is CPU bound (ONNX Runtime), so CPU tracks load well; to
# scale on the request queue instead, use optional/hpa-queue-depth.yaml (Prometheus adapter).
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
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      # Long-lived streams: scale down slowly (each removed pod drains for up to 20 s).
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
