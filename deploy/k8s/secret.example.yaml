# EXAMPLE ONLY, not part of kustomization.yaml. Create the real Secret out of band:
#   kubectl create secret generic modiff-api-key --from-literal=api-key="$(openssl rand -hex 32)"
# Without the Secret the service runs without authentication (the Deployment's reference is
# optional). Never commit a real key.
apiVersion: v1
kind: Secret
metadata:
  name: modiff-api-key
  labels:
    app.kubernetes.io/name: modiff
type: Opaque
stringData:
  api-key: "replace-me"
