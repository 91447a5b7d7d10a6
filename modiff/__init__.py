"""modiff: the console command, the generated gRPC stubs (``modiff.v1``) and the default bundle."""
