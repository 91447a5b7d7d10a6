# HTTP: an ordinary ClusterIP Service. Every request is independent (HTTP/1.1 keep-alive
# connections are spread by kube-proxy per connection; put an L7 ingress in front for
# per-request balancing from a few heavy clients).
apiVersion: v1
kind: Service
metadata:
  name: modiff
  labels:
    app.kubernetes.io/name: modiff
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: modiff
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
      appProtocol: http
