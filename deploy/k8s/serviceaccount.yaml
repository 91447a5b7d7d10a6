apiVersion: v1
kind: ServiceAccount
metadata:
  name: modiff
  labels:
    app.kubernetes.io/name: modiff
automountServiceAccountToken: false
