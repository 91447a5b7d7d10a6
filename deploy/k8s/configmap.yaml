# Service settings, loaded into the container with envFrom. Every key is a MODIFF_* setting of
# service/settings.py. The API key is not here: it comes from the Secret modiff-api-key.
apiVersion: v1
kind: ConfigMap
metadata:
  name: modiff-config
  labels:
    app.kubernetes.io/name: modiff
data:
  MODIFF_HOST: "0.0.0.0"
  MODIFF_HTTP_PORT: "8000"
  MODIFF_GRPC_PORT: "50051"
  MODIFF_LOG_LEVEL: "INFO"
  # The drain on SIGTERM; terminationGracePeriodSeconds (30) = preStop sleep (5) + this (20) + 5.
  MODIFF_SHUTDOWN_GRACE_S: "20"
  # One onnxruntime thread: the pod's other CPU serves the event loop, gRPC and TLS. Measured on
  # 2 CPUs, it carries twice the real-time streams of two threads (docs/BENCHMARKS.md, section 5).
  # For batch throughput (REST at high concurrency) add MODIFF_ROW_SPLIT: "2".
  MODIFF_INTRA_OP_THREADS: "1"
  MODIFF_INTER_OP_THREADS: "1"
  MODIFF_WARMUP: "true"
