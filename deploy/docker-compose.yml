# modiff + Prometheus + Grafana on one host.
#
#   docker compose -f deploy/docker-compose.yml up --build -d
#   HTTP  http://localhost:8000   gRPC localhost:50051
#   Prometheus http://localhost:9090   Grafana http://localhost:3000 (dashboard "MoDiff service")
#
# API key: `MODIFF_API_KEY=... docker compose ... up` passes it through; left unset, the service
# runs without authentication. Prometheus scrapes /metrics, which stays open (see deploy/README.md).
name: modiff

services:
  modiff:
    build:
      context: ..
      dockerfile: Dockerfile
    image: modiff:0.1.0
    init: true                      # tini as PID 1: forwards SIGTERM to the service, reaps children
    user: "10001:10001"
    read_only: true
    tmpfs:
      - /tmp:rw,noexec,nosuid,size=64m
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    environment:
      MODIFF_HOST: 0.0.0.0
      MODIFF_HTTP_PORT: "8000"
      MODIFF_GRPC_PORT: "50051"
      MODIFF_LOG_LEVEL: INFO
      MODIFF_SHUTDOWN_GRACE_S: "20"
      MODIFF_INTRA_OP_THREADS: "1"
      # No value: taken from the shell that runs compose, and left unset when the shell has none.
      MODIFF_API_KEY:
      # Every shipped bundle serves (styles is CC BY-NC: commercial use sets MODIFF_BUNDLES: default).
      # Another bundle: mount it read-only and list it in MODIFF_BUNDLES, e.g.
      #   volumes: ["./bundle:/bundle:ro"]   and   MODIFF_BUNDLES: default,/bundle
    ports:
      - "8000:8000"
      - "50051:50051"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 60s
    stop_signal: SIGTERM
    # Longer than MODIFF_SHUTDOWN_GRACE_S (20 s), so the drain finishes before SIGKILL.
    stop_grace_period: 30s
    restart: unless-stopped
    # The size the Kubernetes pods get too (deploy/README.md: sizing). One onnxruntime thread
    # (MODIFF_INTRA_OP_THREADS) leaves the other CPU to the event loop and gRPC: 32 real-time
    # joystick streams at p99 64 ms on 2 CPUs (docs/BENCHMARKS.md, "Real-time streams").
    deploy:
      resources:
        limits:
          cpus: "2"
          memory: 1g

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
    user: "65534:65534"
    read_only: true
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    depends_on:
      modiff:
        condition: service_started
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 10s
      timeout: 3s
      retries: 5
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.0
    user: "472:0"
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/modiff.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      prometheus:
        condition: service_healthy
    restart: unless-stopped

volumes:
  prometheus-data: {}
  grafana-data: {}
