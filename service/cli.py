"""``modiff serve``: the HTTP and gRPC servers in one process (flags override ``MODIFF_*``)."""

from __future__ import annotations

import argparse
import asyncio
import logging

from pydantic import ValidationError

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``serve`` flags; every other setting comes from its ``MODIFF_*`` variable."""
    parser.add_argument("--bundle", metavar="NAME_OR_DIR", action="append",
                        help="a bundle to serve: a shipped bundle's name (default, default-int8, styles, ...) or a "
                        "directory; repeat it to serve several (env MODIFF_BUNDLES=a,b; default: every shipped "
                        "bundle that loads on this machine)")
    parser.add_argument("--default-model", metavar="NAME", help="the model requests naming none go to (env "
                        "MODIFF_DEFAULT_MODEL; default: the one called default, else the first)")
    parser.add_argument("--host", help="bind address of both servers (env MODIFF_HOST; default 127.0.0.1)")
    parser.add_argument("--port", type=int, metavar="HTTP_PORT", help="HTTP port (env MODIFF_HTTP_PORT; default 8000)")
    parser.add_argument("--grpc-port", type=int, metavar="GRPC_PORT", help="gRPC port (env MODIFF_GRPC_PORT; default 50051)")


def run(args: argparse.Namespace) -> int:
    """Build the settings (flags over environment) and serve until SIGTERM / SIGINT.

    Returns:
        0 after a graceful stop; 2 for bad settings or a bundle that cannot be loaded; 1 when a
        server cannot start.
    """
    from service.server import serve_forever
    from service.settings import Settings

    overrides = {k: v for k, v in {
        "bundles": args.bundle, "default_model": getattr(args, "default_model", None), "host": args.host, "http_port": args.port,
        "grpc_port": args.grpc_port,
    }.items() if v is not None}
    flag_level = getattr(args, "log_level", None)
    if flag_level and flag_level.upper() != "INFO":  # the dispatcher's default: MODIFF_LOG_LEVEL may set it
        overrides["log_level"] = flag_level
    try:
        settings = Settings(**overrides)
    except ValidationError as e:
        for err in e.errors(include_url=False):
            log.error("setting %s: %s", ".".join(str(p) for p in err["loc"]), err["msg"])
        return 2
    logging.getLogger().setLevel(settings.log_level.upper())
    return asyncio.run(serve_forever(settings))
