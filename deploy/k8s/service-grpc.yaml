# gRPC: a headless Service. gRPC multiplexes every call over one long-lived HTTP/2 connection, so
# a ClusterIP (L4, per-connection) would pin each client to one pod. Headless DNS returns every
# ready pod's IP, and the client balances per call:
#   grpc.insecure_channel("dns:///modiff-grpc.<namespace>.svc.cluster.local:50051",
#       options=[("grpc.lb_policy_name", "round_robin")])
# A service mesh (Linkerd, Istio) balancing HTTP/2 per request is the alternative; then a normal
# ClusterIP works. Either way one StreamGenerate call is one HTTP/2 stream and stays on one pod.
apiVersion: v1
kind: Service
metadata:
  name: modiff-grpc
  labels:
    app.kubernetes.io/name: modiff
    app.kubernetes.io/component: server
spec:
  clusterIP: None
  # Only ready pods in DNS: a draining pod (readiness 503) drops out before SIGTERM.
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: modiff
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
