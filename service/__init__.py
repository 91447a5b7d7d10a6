"""The modiff service: FastAPI and grpcio asyncio over one engine (onnxruntime; never torch).

Module map: ``settings`` (MODIFF_* configuration), ``schemas`` (request/response models and
validation), ``engine`` (the data plane both transports call), ``batcher`` (the worker thread
that ticks every active job), ``metrics`` (Prometheus), ``app`` and ``routers`` (HTTP),
``grpc_servicer``, ``grpc_interceptors`` and ``grpc_server`` (gRPC), ``auth``, ``errors``,
``middleware``, ``server`` (both servers on one loop) and ``cli`` (``modiff serve``).
"""
