# syntax=docker/dockerfile:1
#
# modiff serving image: HTTP (8000) + gRPC (50051), ONNX Runtime on CPU, no torch.
#
#   docker build -t modiff:0.1.0 .
#   docker run --rm --read-only --tmpfs /tmp --stop-timeout 30 -p 8000:8000 -p 50051:50051 modiff:0.1.0
#
# Shutdown: on SIGTERM the service turns /readyz to 503 and drains in-flight requests and streams
# for up to MODIFF_SHUTDOWN_GRACE_S (20 s). Whatever stops the container must wait longer than
# that before it sends SIGKILL: `docker run --stop-timeout 30`, compose `stop_grace_period: 30s`,
# Kubernetes `terminationGracePeriodSeconds: 30` (5 s preStop sleep + 20 s drain + 5 s margin).
# The base images are pinned by tag; pin by digest as well in a release pipeline.

# ---- builder: build the modiff wheel (pure Python; the shipped default bundle is package data)
FROM python:3.11-slim-bookworm AS builder
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
# .dockerignore lets through only pyproject.toml, README/LICENSE and the packages.
COPY . .
RUN pip wheel --no-deps --wheel-dir /wheels .

# ---- runtime: the serving wheel and its runtime dependencies only (no torch, no compilers)
FROM python:3.11-slim-bookworm AS runtime
ARG MODIFF_UID=10001
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    HOME=/tmp \
    TMPDIR=/tmp \
    MODIFF_HOST=0.0.0.0 \
    MODIFF_HTTP_PORT=8000 \
    MODIFF_GRPC_PORT=50051 \
    MODIFF_LOG_LEVEL=INFO \
    MODIFF_SHUTDOWN_GRACE_S=20
COPY --from=builder /wheels /wheels
# Bytecode is compiled at install time (as root) so a read-only root filesystem costs nothing.
RUN pip install --compile /wheels/*.whl \
    && rm -rf /wheels \
    && groupadd --system --gid "${MODIFF_UID}" modiff \
    && useradd --system --uid "${MODIFF_UID}" --gid "${MODIFF_UID}" --no-create-home \
       --home-dir /tmp --shell /usr/sbin/nologin modiff
# Numeric UID:GID so Kubernetes runAsNonRoot can verify it without /etc/passwd.
USER 10001:10001
WORKDIR /tmp
# The only writable path the service needs is /tmp (mount a tmpfs / emptyDir there).
VOLUME ["/tmp"]
EXPOSE 8000/tcp 50051/tcp
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('MODIFF_HTTP_PORT', '8000'), timeout=2)"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["modiff"]
CMD ["serve"]
