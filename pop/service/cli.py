"""``pop serve``: the HTTP and gRPC servers, in one process over one request core.

The umbrella ``pop`` command (``pop.cli``) adds it beside the model's commands;
``python -m pop.service.cli`` runs the same thing.

Flags override the environment variables of :mod:`pop.service.ops.settings` (README, Settings).
Heavy imports (FastAPI, uvicorn, torch) wait until the command runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_serve_command(subparsers: argparse._SubParsersAction) -> None:
    serve = subparsers.add_parser(
        "serve", help="serve hivt and pop over HTTP and gRPC (settings: README, Settings)"
    )
    add_arguments(serve)
    serve.set_defaults(handler=serve_main)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default=None, help="bind address (POP_HOST, 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None, help="HTTP port (POP_PORT, 8000)")
    parser.add_argument(
        "--grpc-port", type=int, default=None, help="gRPC port (POP_GRPC_PORT, 50051)"
    )
    parser.add_argument(
        "--checkpoint-dir",
        type=Path,
        default=None,
        help="folder with hivt.pt and pop.pt (POP_CHECKPOINT_DIR; default the shipped ones)",
    )
    parser.add_argument(
        "--redis-url", default=None, help="track cache in Redis (REDIS_URL; default in-process)"
    )
    parser.add_argument(
        "--default-model", default=None, help="hivt, pop or ab (POP_DEFAULT_MODEL, pop)"
    )
    parser.add_argument("--torch-threads", type=int, default=None, help="POP_TORCH_THREADS")
    parser.add_argument("--log-level", default="info", help="uvicorn log level")


def serve_main(args: argparse.Namespace) -> int:
    from pop.service.assembly import assemble
    from pop.service.ops import logs
    from pop.service.ops.settings import Settings, SettingsError
    from pop.service.ops.tls import TlsFiles
    from pop.service.process import Server

    try:
        settings = Settings.from_env(
            host=args.host,
            port=args.port,
            grpc_port=args.grpc_port,
            checkpoint_dir=args.checkpoint_dir,
            redis_url=args.redis_url,
            default_model=args.default_model,
            torch_threads=args.torch_threads,
        )
        # the certificate, key and client CA load, match and have not expired, or a setting
        # error of one line, before either server starts
        tls = TlsFiles.of(settings)
        service = assemble(settings)  # reads the API keys (POP_API_KEYS...), checks REDIS_URL
    except SettingsError as e:
        print(f"pop serve: {e}", file=sys.stderr)
        return 2
    # uvicorn configures its own loggers only; this shows the service's (models loaded, ...),
    # each line with the id of the request it was written for ("-" outside one)
    log_config = logs.configure(args.log_level, settings.log_format)
    if tls is not None:
        tls.warn_if_expiring()  # in the configured logs (JSON lines too), hence only now
    server = Server(
        service,
        host=settings.host,
        port=settings.port,
        grpc_port=settings.grpc_port,
        probe_port=settings.probe_port,
        log_level=args.log_level,
        log_config=log_config,
    )
    server.run()
    if server.failure:
        print(f"pop serve: {server.failure}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pop.service.cli", description=__doc__)
    add_arguments(parser)
    return serve_main(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
