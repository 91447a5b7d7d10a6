# kubectl apply -k deploy/k8s   (or: kubectl kustomize deploy/k8s | kubectl apply -f -)
# Set the namespace and the image here or in an overlay that uses this directory as a base.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
# namespace: modiff
labels:
  - pairs:
      app.kubernetes.io/part-of: modiff
    includeSelectors: false
resources:
  - serviceaccount.yaml
  - configmap.yaml
  - deployment.yaml
  - service.yaml
  - service-grpc.yaml
  - hpa.yaml
  - pdb.yaml
# Not listed on purpose: secret.example.yaml (create the real Secret yourself, see README) and
# optional/ (the queue-depth HPA replaces hpa.yaml when the Prometheus adapter is installed).
images:
  - name: modiff
    newName: modiff
    newTag: 0.1.0
