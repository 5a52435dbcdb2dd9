"""``selfsup3d serve``: start the labeling service (uvicorn) with the embedded store.

Bad settings, a missing model or a port that cannot be bound exit 2 with one line.
"""

from __future__ import annotations

import argparse
import errno
import os
import socket

from pydantic import ValidationError

from selfsup3d.command import ArgumentParser, CommandError, command
from service.config import Settings

__all__ = ["main"]

_FLAGS = {  # flag → Settings field
    "host": "host",
    "port": "port",
    "data_dir": "data_dir",
    "model": "model_path",
    "log_level": "log_level",
}


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="selfsup3d serve",
        description="Start the labeling service. Every setting is also an environment variable "
        "SELFSUP3D_<NAME> (see service/README.md); flags override them. API keys come only "
        "from SELFSUP3D_API_KEYS='key1:tenantA,key2:tenantB' (never from the command line).",
    )
    p.add_argument("--host", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default 8000)")
    p.add_argument("--data-dir", help="store folder: SQLite + blobs (default ./selfsup3d-data)")
    p.add_argument("--model", help="default ONNX model (default: service/assets/model.onnx)")
    p.add_argument("--log-level", help="critical|error|warning|info|debug")
    p.add_argument(
        "--workers", type=int, default=1, help="uvicorn worker processes sharing the store"
    )
    return p


def check_port(host: str, port: int) -> None:
    """Raises CommandError (one line) when ``host:port`` cannot be bound (busy, no such
    address), so that uvicorn never starts only to print its own six lines and exit 3."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise CommandError(f"--host {host}: {exc.strerror}") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        # As uvicorn binds: SO_REUSEADDR, so a port in TIME_WAIT is free, a listening one not.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as exc:
            reason = "already in use" if exc.errno == errno.EADDRINUSE else exc.strerror
            raise CommandError(
                f"cannot listen on {host}:{port}: {reason} (pick another --port)"
            ) from None


@command("selfsup3d serve")
def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    overrides = {f: getattr(args, a) for a, f in _FLAGS.items() if getattr(args, a) is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(map(str, first["loc"]))
        raise CommandError(f"setting {where}: {first['msg']}") from None
    if not settings.tenants_by_key:
        raise CommandError("no API keys configured; set SELFSUP3D_API_KEYS='key1:tenantA,...'")
    model = settings.resolved_model_path()
    if model is None:
        raise CommandError(
            "no model: service/assets/model.onnx is not there and SELFSUP3D_MODEL_PATH / "
            "--model is not set (export one with 'selfsup3d export')"
        )
    if not model.is_file():
        raise CommandError(f"model file not found: {model}")

    import uvicorn

    from service.inference import ModelInvalid
    from service.main import build_services, create_app

    if args.workers < 1:
        raise CommandError(f"--workers: expected ≥ 1, got {args.workers}")
    check_port(settings.host, settings.port)
    if args.workers > 1:
        for field, value in overrides.items():  # the worker processes read the environment
            os.environ[f"SELFSUP3D_{field.upper()}"] = str(value)
        uvicorn.run(
            "service.main:create_app",
            factory=True,
            host=settings.host,
            port=settings.port,
            workers=args.workers,
            log_level=settings.log_level,
        )
        return 0
    try:
        services = build_services(settings)
    except (ModelInvalid, OSError) as exc:
        raise CommandError(f"cannot start: {exc}") from None
    app = create_app(services=services)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level)
    return 0
