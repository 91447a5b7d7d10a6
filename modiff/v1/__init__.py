"""Generated gRPC stubs for ``proto/modiff/v1/modiff.proto`` (package ``modiff.v1``).

Regenerate from the repository root with
``python -m grpc_tools.protoc -Iproto --python_out=. --grpc_python_out=. --pyi_out=. proto/modiff/v1/modiff.proto``;
never edit ``modiff_pb2*.py`` by hand (``tests/service/test_proto_drift.py`` checks them).
"""
