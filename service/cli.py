"""``selfsup3d serve``: start the labeling service (uvicorn) with the embedded store."""

from __future__ import annotations

import argparse
import os
import sys

from pydantic import ValidationError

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
    p = argparse.ArgumentParser(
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


def _fail(message: str) -> int:
    print(f"selfsup3d serve: {message}", file=sys.stderr)
    return 2


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    overrides = {f: getattr(args, a) for a, f in _FLAGS.items() if getattr(args, a) is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        first = exc.errors()[0]
        return _fail(f"setting {'.'.join(map(str, first['loc']))}: {first['msg']}")
    if not settings.tenants_by_key:
        return _fail("no API keys configured; set SELFSUP3D_API_KEYS='key1:tenantA,...'")
    model = settings.resolved_model_path()
    if model is None:
        return _fail(
            "no model: service/assets/model.onnx is not there and SELFSUP3D_MODEL_PATH / "
            "--model is not set (export one with 'selfsup3d export')"
        )
    if not model.is_file():
        return _fail(f"model file not found: {model}")

    import uvicorn

    from service.inference import ModelInvalid
    from service.main import build_services, create_app

    if args.workers < 1:
        return _fail(f"--workers: expected ≥ 1, got {args.workers}")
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
        return _fail(f"cannot start: {exc}")
    app = create_app(services=services)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level)
    return 0
