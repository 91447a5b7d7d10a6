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
  # 2 CPUs: 32 real-time joystick streams at p99 64 ms (two threads: 79 ms); MODIFF_ROW_SPLIT: "2"
  # raises that to 41 streams (docs/BENCHMARKS.md, "Real-time streams").
  MODIFF_INTRA_OP_THREADS: "1"
  MODIFF_INTER_OP_THREADS: "1"
  MODIFF_WARMUP: "true"
  # Streams admitted at once: 0 = measured by the pod itself at start-up (logged, GET /model
  # limits.stream_capacity); beyond it a stream is refused with RESOURCE_EXHAUSTED + retry-after.
  MODIFF_STREAM_CAPACITY: "0"
