apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: modiff
  labels:
    app.kubernetes.io/name: modiff
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: modiff
      app.kubernetes.io/component: server
